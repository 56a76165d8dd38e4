// SPDX-License-Identifier: Apache-2.0
// CPU kernel of attention_mlp: the composite (ATen's linears, LayerNorm and GELU), so the op
// equals ops/attention_mlp.py's reference bit for bit here. The CPU engine does not call the op:
// it runs the same block as oneDNN-prepacked linears with GELU and the residual adds as post-ops.
#include <torch/library.h>

#include "ops/attention_mlp/attention_mlp.h"

namespace priormotion {
namespace {

at::Tensor attention_mlp_cpu(const at::Tensor& x, const at::Tensor& attn, const at::Tensor& proj_weight,
                             const at::Tensor& proj_bias, const at::Tensor& norm_weight,
                             const at::Tensor& norm_bias, const at::Tensor& fc1_weight,
                             const at::Tensor& fc1_bias, const at::Tensor& fc2_weight,
                             const at::Tensor& fc2_bias, double eps) {
  attention_mlp_detail::check_inputs(x, attn, proj_weight, proj_bias, norm_weight, norm_bias,
                                     fc1_weight, fc1_bias, fc2_weight, fc2_bias, eps);
  TORCH_CHECK(x.device().is_cpu(), "x must be a CPU tensor here, got ", describe(x));
  return attention_mlp_detail::composite(x, attn, proj_weight, proj_bias, norm_weight, norm_bias,
                                         fc1_weight, fc1_bias, fc2_weight, fc2_bias, eps);
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("attention_mlp", &attention_mlp_cpu); }

}  // namespace priormotion
