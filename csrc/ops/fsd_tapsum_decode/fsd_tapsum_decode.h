// SPDX-License-Identifier: Apache-2.0
// fsd_tapsum_decode: argument checks and the rule every backend applies (priormotion_rt/ops/
// fsd_tapsum_decode.py is the definition). Messages name the argument.
#pragma once

#include <ATen/core/Tensor.h>

#include "common/check.h"
#include "ops/fsd_decode/fsd_decode.h"

namespace priormotion::fsd_tapsum_decode_detail {

// Tap types (the sums' block index along each axis) and phase classes (an output phase's rule along
// one axis) share their numbers: class 1 ("before", phase 0) corrects with type 1, class 2
// ("after", phase s-1) with type 2, class 0 (inner phases) is type 0 alone.
constexpr int kAll = 0, kBefore = 1, kAfter = 2, kTypes = 3;

// The rule of output phase q (0 <= q < s) along one axis.
inline int phase_class(int64_t q, int64_t s) { return q == 0 ? kBefore : q == s - 1 ? kAfter : kAll; }

// sums (B, 9*C, h, w) for one step or (B, T, 9*C, h, w) for T steps over the same base, float32 or
// base's dtype; base (B, C, h*s, w*s); weight (K, C), bias (K,): float32 or base's dtype; one
// device. Returns {B, C, h, w}.
inline fsd_decode_detail::BaseDims check_inputs(const at::Tensor& sums, const at::Tensor& base,
                                                const at::Tensor& weight, const at::Tensor& bias,
                                                int64_t scale) {
  const auto dims = fsd_decode_detail::check_base(base, scale);
  const auto [B, C, h, w] = dims;
  const bool steps = sums.dim() == 5;
  const int64_t o = steps ? 1 : 0;  // the map dims start after (B) or (B, T)
  TORCH_CHECK((sums.dim() == 4 || steps) && sums.size(0) == B && sums.size(1 + o) == 9 * C &&
                  sums.size(2 + o) == h && sums.size(3 + o) == w,
              "sums must be (B, 9*C, h, w) = (", B, ", ", 9 * C, ", ", h, ", ", w, ") or (B, T, ",
              9 * C, ", ", h, ", ", w, ") for T steps, got ", describe(sums));
  TORCH_CHECK((sums.scalar_type() == base.scalar_type() || sums.scalar_type() == at::kFloat) &&
                  sums.device() == base.device(),
              "sums must be float32 or base's dtype, on base's device (", base.scalar_type(), " on ",
              base.device(), "), got ", describe(sums));
  fsd_decode_detail::check_output_conv(weight, bias, base);
  return dims;
}

}  // namespace priormotion::fsd_tapsum_decode_detail
