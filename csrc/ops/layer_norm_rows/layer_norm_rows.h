// SPDX-License-Identifier: Apache-2.0
// layer_norm_rows: argument checks shared by every backend. Messages name the argument.
#pragma once

#include <cmath>
#include <utility>

#include "common/check.h"

namespace priormotion::layer_norm_rows_detail {

// x (..., C) float32/bfloat16/float16 with C >= 1; weight, bias (C,) float32 or x's dtype, on x's
// device; eps finite and >= 0.
inline void check_inputs(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
                         double eps) {
  TORCH_CHECK(x.dim() >= 1 && x.size(-1) >= 1, "x must be (..., C) with C >= 1, got ", describe(x));
  TORCH_CHECK(is_float_type(x.scalar_type()), "x must be float32, bfloat16 or float16, got ",
              describe(x));
  const int64_t C = x.size(-1);
  for (auto [name, t] : {std::pair<const char*, const at::Tensor*>{"weight", &weight},
                         {"bias", &bias}}) {
    TORCH_CHECK(t->dim() == 1 && t->size(0) == C, name, " must be (C,) = (", C, ",), got ",
                describe(*t));
    TORCH_CHECK((t->scalar_type() == at::kFloat || t->scalar_type() == x.scalar_type()) &&
                    t->device() == x.device(),
                name, " must be float32 or x's dtype, on x's device (", x.device(), "), got ",
                describe(*t));
  }
  TORCH_CHECK(std::isfinite(eps) && eps >= 0, "eps must be finite and >= 0, got ", eps);
}

// The weight and bias a kernel reads, contiguous: as given when both are in x's dtype, else both
// float32 (one weight type per kernel instantiation).
inline std::pair<at::Tensor, at::Tensor> kernel_weights(const at::Tensor& x, const at::Tensor& weight,
                                                        const at::Tensor& bias) {
  if (weight.scalar_type() == x.scalar_type() && bias.scalar_type() == x.scalar_type())
    return {weight.contiguous(), bias.contiguous()};
  return {weight.to(at::kFloat).contiguous(), bias.to(at::kFloat).contiguous()};
}

}  // namespace priormotion::layer_norm_rows_detail
