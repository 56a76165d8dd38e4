// SPDX-License-Identifier: Apache-2.0
// CPU kernel of fsd_corner_decode: the composite (fsd_corner_decode.h), which is also the CUDA
// kernel's fallback. The CPU engine keeps its corner conv in the engine dtype + fsd_decode per step
// (priormotion_dspg.cpp): there the corners of one step stay in cache, so fusing gains little.
#include <ATen/ops/conv2d.h>
#include <torch/library.h>

#include "ops/fsd_corner_decode/fsd_corner_decode.h"
#include "ops/ops.h"

namespace priormotion {
namespace fsd_corner_decode_detail {

at::Tensor composite(const at::Tensor& hidden, const at::Tensor& corner_weight, const at::Tensor& base,
                     const at::Tensor& weight, const at::Tensor& bias, int64_t scale) {
  check_inputs(hidden, corner_weight, base, weight, bias, scale);
  const bool steps = hidden.dim() == 5;
  const int64_t B = hidden.size(0), T = steps ? hidden.size(1) : 1;
  const at::Tensor maps = steps ? hidden.reshape({B * T, hidden.size(2), hidden.size(3), hidden.size(4)})
                                : hidden;
  // CUDA: the sums in float64, rounded to float32 (a float32 cuDNN conv may run in TF32, which is
  // the caller's global setting, not this op's contract). CPU: float32 (oneDNN has no TF32).
  const at::ScalarType acc = base.is_cuda() ? at::kDouble : at::kFloat;
  at::Tensor corners =
      at::conv2d(maps.to(acc), corner_weight.to(acc), {}, {1, 1}, {1, 1}).to(at::kFloat);
  if (steps) corners = corners.view({B, T, corners.size(1), corners.size(2), corners.size(3)});
  return ops::fsd_decode(corners, base.to(at::kFloat), weight.to(at::kFloat), bias.to(at::kFloat), scale)
      .to(base.scalar_type());
}

}  // namespace fsd_corner_decode_detail

namespace {

at::Tensor fsd_corner_decode_cpu(const at::Tensor& hidden, const at::Tensor& corner_weight,
                                 const at::Tensor& base, const at::Tensor& weight,
                                 const at::Tensor& bias, int64_t scale) {
  fsd_corner_decode_detail::check_inputs(hidden, corner_weight, base, weight, bias, scale);
  TORCH_CHECK(base.device().is_cpu(), "base must be a CPU tensor here, got ", describe(base));
  return fsd_corner_decode_detail::composite(hidden, corner_weight, base, weight, bias, scale);
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("fsd_corner_decode", &fsd_corner_decode_cpu); }

}  // namespace priormotion
