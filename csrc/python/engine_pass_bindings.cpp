// SPDX-License-Identifier: Apache-2.0
// Test hooks: the PriorMotion engine's TSA passes (engine/tsa_tokens.h) and its CUDA rollout from
// precomputed terms (ops/sgru_step/cuda/sgru_rollout_terms.h) callable on their own, so
// tests/test_engine_tsa_tokens.py can check them against a float64 reference and bad inputs at
// the op level, and compute-sanitizer's racecheck can run over one pass in seconds instead of
// over whole frames (session 22: no frame case finished in 330 s). Private (underscore) names:
// these are not ops and not part of the runtime's interface.
#include <torch/extension.h>

#include "engine/cumulative_motion.h"
#include "engine/instance_inputs.h"
#include "engine/tsa_tokens.h"
#include "ops/sgru_step/cuda/sgru_rollout_terms.h"

void bind_engine_passes(pybind11::module_& m) {
  using namespace priormotion::engine;
  m.def("_engine_tsa_tokens_supported",
        [](const at::Tensor& like, int64_t d) {
#if PRIORMOTION_WITH_CUDA
          if (like.is_cuda()) return tsa_tokens_cuda_supported(like.device(), like.scalar_type(), d);
#endif
          return tsa_tokens_supported(like.device(), like.scalar_type(), d);
        },
        pybind11::arg("like"), pybind11::arg("d"),
        "Whether the engine's TSA token pass runs for like's device and dtype and width D.");
  m.def("_engine_motion_tokens_cpu", &motion_tokens_cpu, pybind11::arg("seq"), pybind11::arg("weight"),
        pybind11::arg("bias"), "engine/tsa_tokens.h: motion_tokens_cpu (a test hook).");
  m.def("_engine_time_mean_cpu", &time_mean_cpu, pybind11::arg("tokens"),
        "engine/tsa_tokens.h: time_mean_cpu (a test hook).");
#if PRIORMOTION_WITH_CUDA
  m.def("_engine_motion_tokens_ln_cuda",
        [](const at::Tensor& seq, const at::Tensor& weight_t, const at::Tensor& bias,
           const at::Tensor& norm_weight, const at::Tensor& norm_bias, double eps) {
          return motion_tokens_ln_cuda(seq, weight_t, bias, norm_weight, norm_bias, eps, seq.scalar_type());
        },
        pybind11::arg("seq"), pybind11::arg("weight_t"), pybind11::arg("bias"), pybind11::arg("norm_weight"),
        pybind11::arg("norm_bias"), pybind11::arg("eps"),
        "engine/tsa_tokens.h: motion_tokens_ln_cuda in seq's dtype (a test hook).");
  m.def("_engine_cumulative_motion_cuda",
        [](const at::Tensor& inc, const at::Tensor& dtype_like, bool m0_cells_last) {
          return cumulative_motion_cuda(inc, dtype_like.scalar_type(), m0_cells_last);
        },
        pybind11::arg("inc"), pybind11::arg("dtype_like"), pybind11::arg("m0_cells_last"),
        "engine/cumulative_motion.h: cumulative_motion_cuda, m0 in dtype_like's dtype (a test "
        "hook).");
  m.def("_engine_heads_front_cuda",
        [](const at::Tensor& inc, const at::Tensor& cls, const at::Tensor& st,
           const at::Tensor& dtype_like, bool m0_cells_last) {
          return heads_front_cuda(inc, cls, st, dtype_like.scalar_type(), m0_cells_last);
        },
        pybind11::arg("inc"), pybind11::arg("cls_logits"), pybind11::arg("state_logits"),
        pybind11::arg("dtype_like"), pybind11::arg("m0_cells_last"),
        "engine/cumulative_motion.h: heads_front_cuda (probs or None, m0f, m0) (a test hook).");
  m.def("_engine_instance_inputs_cuda", &instance_inputs_cuda, pybind11::arg("m0f"),
        pybind11::arg("probs"), pybind11::arg("index"), pybind11::arg("down"), pybind11::arg("blk"),
        pybind11::arg("cell"), pybind11::arg("scale"),
        "engine/instance_inputs.h: instance_inputs_cuda (a test hook).");
  m.def("_sgru_rollout_from_terms_cuda", &priormotion::sgru_cuda::sgru_rollout_from_terms_cuda,
        pybind11::arg("h0"), pybind11::arg("gate_z"), pybind11::arg("cand_z"),
        pybind11::arg("gate_weight_h"), pybind11::arg("cand_weight_h"), pybind11::arg("steps"),
        pybind11::arg("candidate"),
        "ops/sgru_step/cuda/sgru_rollout_terms.h: the CUDA rollout from its step-invariant terms, "
        "as the PriorMotion engine runs it (a test hook).");
#endif
}
