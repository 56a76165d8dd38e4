// SPDX-License-Identifier: Apache-2.0
// Test hooks: the PriorMotion engine's TSA passes (engine/tsa_tokens.h), its CUDA rollout from
// precomputed terms (ops/sgru_step/cuda/sgru_rollout_terms.h) and other CUDA passes callable on their own, so
// tests/test_engine_tsa_tokens.py can check them against a float64 reference and bad inputs at
// the op level, and compute-sanitizer's racecheck can run over one pass in seconds instead of
// over whole frames (session 22: no frame case finished in 330 s). Private (underscore) names:
// these are not ops and not part of the runtime's interface.
#include <torch/extension.h>

#include "common/check.h"
#include "engine/conv3x3_wgmma.h"
#include "engine/cumulative_motion.h"
#include "engine/instance_inputs.h"
#include "engine/tsa_tokens.h"
#include "ops/fsd_corner_decode/cuda/fsd_corner_decode_pipelined.h"
#include "ops/sgru_step/cuda/sgru_rollout_terms.h"
#include "ops/voxel_cells/voxel_cells.h"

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
  m.def("_engine_motion_tokens_ln_pooled_cuda", &motion_tokens_ln_pooled_cuda, pybind11::arg("m0"),
        pybind11::arg("down"), pybind11::arg("weight_t"), pybind11::arg("bias"),
        pybind11::arg("norm_weight"), pybind11::arg("norm_bias"), pybind11::arg("eps"),
        "engine/tsa_tokens.h: motion_tokens_ln_pooled_cuda in m0's dtype (a test hook).");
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
  m.def("_sgru_rollout_from_terms_cuda",
        [](const at::Tensor& h0, const at::Tensor& gz, const at::Tensor& cz, const at::Tensor& wg,
           const at::Tensor& wc, int64_t steps, c10::string_view candidate) {
          return priormotion::sgru_cuda::sgru_rollout_from_terms_cuda(h0, gz, cz, wg, wc, steps, candidate);
        },
        pybind11::arg("h0"), pybind11::arg("gate_z"), pybind11::arg("cand_z"),
        pybind11::arg("gate_weight_h"), pybind11::arg("cand_weight_h"), pybind11::arg("steps"),
        pybind11::arg("candidate"),
        "ops/sgru_step/cuda/sgru_rollout_terms.h: the CUDA rollout from its step-invariant terms, "
        "as the PriorMotion engine runs it (a test hook).");
  // The engine's $PRIORMOTION_FSD_PIPELINED=1 tail on its own: the rollout, then the FSD kernel
  // launched beside it, consuming its steps as they finish.
  m.def("_sgru_rollout_then_fsd_pipelined_cuda",
        [](const at::Tensor& h0, const at::Tensor& gz, const at::Tensor& cz, const at::Tensor& wg,
           const at::Tensor& wc, int64_t steps, c10::string_view candidate, const at::Tensor& corner_weight,
           const at::Tensor& base, const at::Tensor& weight, const at::Tensor& bias, int64_t scale) {
          priormotion::StepProgress progress;
          at::Tensor hs = priormotion::sgru_cuda::sgru_rollout_from_terms_cuda(h0, gz, cz, wg, wc, steps,
                                                                                candidate, &progress);
          at::Tensor delta = priormotion::fsd_cuda::fsd_corner_decode_pipelined(
              hs, corner_weight, base, weight, bias, scale, progress);
          return std::make_tuple(hs, delta, static_cast<bool>(progress));
        },
        pybind11::arg("h0"), pybind11::arg("gate_z"), pybind11::arg("cand_z"),
        pybind11::arg("gate_weight_h"), pybind11::arg("cand_weight_h"), pybind11::arg("steps"),
        pybind11::arg("candidate"), pybind11::arg("corner_weight"), pybind11::arg("base"),
        pybind11::arg("weight"), pybind11::arg("bias"), pybind11::arg("scale"),
        "The rollout from its terms, then fsd_cuda::fsd_corner_decode_pipelined beside it "
        "(ops/fsd_corner_decode/cuda/fsd_corner_decode_pipelined.h) -> (hs, delta, whether the "
        "FSD waited on the rollout's step counter) (a test hook).");
  // PackedConv's wgmma route on its own (engine/conv3x3_wgmma.h): weight (C_out, C_in, 3, 3) in
  // x's dtype, packed here; None where the route does not take the call (PackedConv then runs cuDNN).
  m.def("_conv3x3_wgmma_cuda",
        [](const at::Tensor& x, const at::Tensor& weight, const std::optional<at::Tensor>& bias,
           const std::optional<at::Tensor>& add, bool relu) -> std::optional<at::Tensor> {
          TORCH_CHECK(weight.dim() == 4 && weight.size(2) == 3 && weight.size(3) == 3,
                      "weight must be (C_out, C_in, 3, 3), got ", priormotion::describe(weight));
          TORCH_CHECK(weight.device() == x.device() && weight.scalar_type() == x.scalar_type(),
                      "weight must match x's device and dtype, got ", priormotion::describe(weight));
          if (!conv3x3_wgmma_route::applies(weight.size(1), weight.size(0), weight.scalar_type()))
            return std::nullopt;
          std::optional<at::Tensor> b;
          if (bias) b = bias->to(at::kFloat).contiguous();
          return conv3x3_wgmma_route::run(x, conv3x3_wgmma_route::pack_weight(weight), weight.size(0), b,
                                          add, relu);
        },
        pybind11::arg("x"), pybind11::arg("weight"), pybind11::arg("bias"), pybind11::arg("add"),
        pybind11::arg("relu"),
        "engine/conv3x3_wgmma.h: act(conv3x3(x) + bias (+ add)) by the wgmma kernel, or None where "
        "the route does not apply (a test hook).");
  // The raw-points graph's prologue kernel over device memory: the engine hands it mapped
  // page-locked host memory, which compute-sanitizer's racecheck cannot follow (session 28: the
  // tool faults, "1 hazard" that is its own failure), so this checks the same kernel code.
  m.def("_mark_mapped_cells_cuda",
        [](const at::Tensor& staged, const at::Tensor& grid, const std::optional<at::Tensor>& table,
           const at::Tensor& done_blocks, const at::Tensor& consumed) {
          using Header = priormotion::voxel_cells_detail::MappedCellsHeader;
          TORCH_CHECK(staged.is_cuda() && staged.scalar_type() == at::kByte && staged.dim() == 1 &&
                          staged.is_contiguous() &&
                          staged.numel() >= static_cast<int64_t>(sizeof(Header)) &&
                          reinterpret_cast<uintptr_t>(staged.data_ptr()) % 16 == 0,
                      "staged must be a 16-byte aligned contiguous uint8 CUDA tensor holding a "
                      "64-byte header and its cells, got ", priormotion::describe(staged));
          TORCH_CHECK(grid.device() == staged.device(), "grid must be on staged's device, got ",
                      priormotion::describe(grid));
          TORCH_CHECK(!table || (table->device() == staged.device() &&
                                 table->scalar_type() == at::kLong && table->numel() >= 5 &&
                                 table->is_contiguous()),
                      "table must be None or a contiguous int64 tensor of >= 5 on staged's device");
          TORCH_CHECK(done_blocks.device() == staged.device() &&
                          done_blocks.scalar_type() == at::kInt && done_blocks.numel() == 1,
                      "done_blocks must be one int32 on staged's device, got ", priormotion::describe(done_blocks));
          TORCH_CHECK(consumed.device() == staged.device() && consumed.scalar_type() == at::kLong &&
                          consumed.numel() == 1,
                      "consumed must be one int64 on staged's device, got ", priormotion::describe(consumed));
          // (The header's count is read by the kernel: the hook checks it fits the tensor.)
          const int64_t count = staged.narrow(0, 0, 8).view(at::kLong).cpu().item<int64_t>();
          TORCH_CHECK(count >= 0 && static_cast<int64_t>(sizeof(Header)) + 4 * count <= staged.numel(),
                      "staged's header counts ", count, " cells, more than its ", staged.numel(),
                      " bytes hold");
          priormotion::voxel_cells_detail::mark_mapped_cells_cuda(
              static_cast<const Header*>(staged.const_data_ptr()), grid,
              table ? table->mutable_data_ptr() : nullptr,
              reinterpret_cast<unsigned int*>(done_blocks.mutable_data_ptr<int32_t>()),
              reinterpret_cast<uint64_t*>(consumed.mutable_data_ptr<int64_t>()));
        },
        pybind11::arg("staged"), pybind11::arg("grid"), pybind11::arg("table"),
        pybind11::arg("done_blocks"), pybind11::arg("consumed"),
        "ops/voxel_cells: mark_mapped_cells_cuda, the raw-points graph's prologue, over a device "
        "copy of the staging (a test hook for compute-sanitizer).");
#endif
}
