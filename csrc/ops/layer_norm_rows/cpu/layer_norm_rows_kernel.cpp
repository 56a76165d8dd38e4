// SPDX-License-Identifier: Apache-2.0
// CPU kernel of layer_norm_rows: ATen's LayerNorm on the float32 copy, rounded once to x's dtype
// (the op's definition; on the CPU the engine calls ATen's LayerNorm directly, this entry is the
// op's CPU contract and the tests' second opinion).
#include <ATen/core/Tensor.h>
#include <ATen/ops/layer_norm.h>
#include <torch/library.h>

#include "ops/layer_norm_rows/layer_norm_rows.h"

namespace priormotion {
namespace {

at::Tensor layer_norm_rows_cpu(const at::Tensor& x, const at::Tensor& weight,
                               const at::Tensor& bias, double eps) {
  layer_norm_rows_detail::check_inputs(x, weight, bias, eps);
  TORCH_CHECK(x.device().is_cpu(), "x must be a CPU tensor here, got ", describe(x));
  const at::Tensor y = at::layer_norm(x.to(at::kFloat).contiguous(), {x.size(-1)},
                                      weight.to(at::kFloat), bias.to(at::kFloat), eps);
  return y.to(x.scalar_type()).contiguous();
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("layer_norm_rows", &layer_norm_rows_cpu); }

}  // namespace priormotion
