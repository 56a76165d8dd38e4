// SPDX-License-Identifier: Apache-2.0
// CPU kernel of motion_outputs: the composite (three float32 copies, and motion_postprocess's CPU
// kernel on the inputs as given). A CPU frame has no graph and no clones to save, so one pass would gain little.
#include <ATen/core/Tensor.h>
#include <torch/library.h>

#include "ops/motion_postprocess/motion_postprocess.h"
#include "ops/ops.h"

namespace priormotion {
namespace {

// A fresh contiguous float32 tensor (a copy even when x already is one: outputs never alias inputs).
at::Tensor f32_copy(const at::Tensor& x) {
  return x.to(x.options().dtype(at::kFloat).memory_format(at::MemoryFormat::Contiguous),
              /*non_blocking=*/false, /*copy=*/true);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> motion_outputs_cpu(
    const at::Tensor& inc, const at::Tensor& cls, const at::Tensor& state, double threshold) {
  motion_postprocess_detail::check_inputs(inc, cls, state, threshold);
  TORCH_CHECK(inc.device().is_cpu(), "increments must be a CPU tensor here, got ", describe(inc));
  at::Tensor inc32 = f32_copy(inc), cls32 = f32_copy(cls), st32 = f32_copy(state);
  auto [disp, keep] = ops::motion_postprocess(inc, cls, state, threshold);
  return {inc32, cls32, st32, disp, keep};
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("motion_outputs", &motion_outputs_cpu); }

}  // namespace priormotion
