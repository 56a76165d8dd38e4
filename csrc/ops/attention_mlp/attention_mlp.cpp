// SPDX-License-Identifier: Apache-2.0
// attention_mlp: schema, C++ entry and the composite. Kernels: cpu/ (the composite), cuda/ (one
// fused launch for PriorMotion's shapes).
// The tail of a pre-norm transformer block, y = x + proj(attn), out = y + fc2(GELU(fc1(LN(y)))):
// what PriorMotion's TSA (81,920 rows of 64, hidden 128) and its two Swin blocks (4,096 rows,
// hidden 256) run after their attention cores. As separate ATen ops that is 7 launches and 6
// round trips of the (N, C) or (N, H) maps through memory; on CUDA the fused kernel reads x and
// attn once and writes out once.
#include <ATen/TensorOperators.h>
#include <ATen/ops/gelu.h>
#include <ATen/ops/layer_norm.h>
#include <ATen/ops/linear.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include "ops/attention_mlp/attention_mlp.h"
#include "ops/ops.h"

namespace priormotion {
namespace attention_mlp_detail {

at::Tensor composite(const at::Tensor& x, const at::Tensor& attn, const at::Tensor& proj_weight,
                     const at::Tensor& proj_bias, const at::Tensor& norm_weight,
                     const at::Tensor& norm_bias, const at::Tensor& fc1_weight,
                     const at::Tensor& fc1_bias, const at::Tensor& fc2_weight,
                     const at::Tensor& fc2_bias, double eps) {
  const at::Tensor y = x + at::linear(attn, proj_weight, proj_bias);
  const int64_t C = x.size(1);
  const at::Tensor n = at::layer_norm(y.to(at::kFloat), {C}, norm_weight.to(at::kFloat),
                                      norm_bias.to(at::kFloat), eps)
                           .to(x.scalar_type());
  const at::Tensor h = at::gelu(at::linear(n, fc1_weight, fc1_bias));  // exact (erf) GELU
  return (y + at::linear(h, fc2_weight, fc2_bias)).contiguous();
}

}  // namespace attention_mlp_detail

namespace ops {

at::Tensor attention_mlp(const at::Tensor& x, const at::Tensor& attn, const at::Tensor& proj_weight,
                         const at::Tensor& proj_bias, const at::Tensor& norm_weight,
                         const at::Tensor& norm_bias, const at::Tensor& fc1_weight,
                         const at::Tensor& fc1_bias, const at::Tensor& fc2_weight,
                         const at::Tensor& fc2_bias, double eps) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::attention_mlp", "")
                       .typed<decltype(attention_mlp)>();
  return op.call(x, attn, proj_weight, proj_bias, norm_weight, norm_bias, fc1_weight, fc1_bias,
                 fc2_weight, fc2_bias, eps);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def("attention_mlp(Tensor x, Tensor attn, Tensor proj_weight, Tensor proj_bias, "
        "Tensor norm_weight, Tensor norm_bias, Tensor fc1_weight, Tensor fc1_bias, "
        "Tensor fc2_weight, Tensor fc2_bias, float eps) -> Tensor");
}

}  // namespace ops
}  // namespace priormotion
