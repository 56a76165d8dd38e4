// SPDX-License-Identifier: Apache-2.0
// fsd_corner_decode: argument checks, the hidden-map layout and the composite shared by every
// backend. Messages name the argument.
#pragma once

#include <ATen/core/Tensor.h>

#include "common/check.h"
#include "ops/fsd_decode/fsd_decode.h"

namespace priormotion::fsd_corner_decode_detail {

// hidden (B, Cin, h, w) for one step or (B, T, Cin, h, w) for T steps over the same base;
// corner_weight (s*s*C, Cin, 2, 2) (fsd_corner_weight of the 3x3 conv's hidden half); base
// (B, C, h*s, w*s); weight (K, C), bias (K,). hidden, corner_weight and base share one float dtype
// and device; weight/bias float32 or that dtype.
inline void check_inputs(const at::Tensor& hidden, const at::Tensor& corner_weight,
                         const at::Tensor& base, const at::Tensor& weight, const at::Tensor& bias,
                         int64_t scale) {
  const auto [B, C, h, w] = fsd_decode_detail::check_base(base, scale);
  const bool steps = hidden.dim() == 5;
  const int64_t o = steps ? 1 : 0;
  TORCH_CHECK((hidden.dim() == 4 || steps) && hidden.size(0) == B && hidden.size(1 + o) >= 1 &&
                  hidden.size(2 + o) == h && hidden.size(3 + o) == w,
              "hidden must be (B, Cin, h, w) = (", B, ", Cin, ", h, ", ", w,
              ") or (B, T, Cin, h, w) for T steps, got ", describe(hidden));
  const int64_t cin = hidden.size(1 + o);
  TORCH_CHECK(corner_weight.dim() == 4 && corner_weight.size(0) == scale * scale * C &&
                  corner_weight.size(1) == cin && corner_weight.size(2) == 2 &&
                  corner_weight.size(3) == 2,
              "corner_weight must be (scale*scale*C, Cin, 2, 2) = (", scale * scale * C, ", ", cin,
              ", 2, 2), got ", describe(corner_weight));
  for (auto [name, t] : {std::pair<const char*, const at::Tensor*>{"hidden", &hidden},
                         {"corner_weight", &corner_weight}}) {
    TORCH_CHECK(t->scalar_type() == base.scalar_type() && t->device() == base.device(), name,
                " must have base's dtype and device (", base.scalar_type(), " on ", base.device(),
                "), got ", describe(*t));
  }
  fsd_decode_detail::check_output_conv(weight, bias, base);
}

// The op's definition on any device (the CPU kernel, and the CUDA kernel's fallback for shapes its
// tensor-core path does not take): the corner convolution of every map with float32 corners
// (CPU: float32 sums; CUDA: float64 sums rounded to float32, out of TF32's reach), then
// fsd_decode's float32 kernel, the output rounded once to base's dtype.
// cpu/fsd_corner_decode_kernel.cpp.
at::Tensor composite(const at::Tensor& hidden, const at::Tensor& corner_weight, const at::Tensor& base,
                     const at::Tensor& weight, const at::Tensor& bias, int64_t scale);

}  // namespace priormotion::fsd_corner_decode_detail
