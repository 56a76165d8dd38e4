// SPDX-License-Identifier: Apache-2.0
// conv3x3_fused: argument checks and the composite, shared by every backend. Messages name the
// argument.
#pragma once

#include <ATen/core/Tensor.h>

#include <optional>

#include "common/check.h"

namespace priormotion::conv3x3_fused_detail {

// x (B, Cin, H, W) float32/bfloat16/float16; weight (Cout, Cin, 3, 3) x's dtype and device; bias
// (Cout,) any float dtype on x's device, or none; add (B, Cout, H, W) x's dtype and device, or none.
inline void check_inputs(const at::Tensor& x, const at::Tensor& weight,
                         const std::optional<at::Tensor>& bias, const std::optional<at::Tensor>& add) {
  TORCH_CHECK(x.dim() == 4, "x must be (B, C_in, H, W), got ", describe(x));
  TORCH_CHECK(is_float_type(x.scalar_type()), "x must be float32, bfloat16 or float16, got ",
              describe(x));
  TORCH_CHECK(weight.dim() == 4 && weight.size(1) == x.size(1) && weight.size(2) == 3 &&
                  weight.size(3) == 3,
              "weight must be (C_out, C_in, 3, 3) with C_in = x.size(1) = ", x.size(1), ", got ",
              describe(weight));
  TORCH_CHECK(weight.scalar_type() == x.scalar_type() && weight.device() == x.device(),
              "weight must have x's dtype and device (", x.scalar_type(), " on ", x.device(),
              "), got ", describe(weight));
  const int64_t cout = weight.size(0);
  if (bias.has_value())
    TORCH_CHECK(bias->dim() == 1 && bias->size(0) == cout && is_float_type(bias->scalar_type()) &&
                    bias->device() == x.device(),
                "bias must be a float (C_out,) = (", cout, ",) tensor on x's device, got ",
                describe(*bias));
  if (add.has_value())
    TORCH_CHECK(add->dim() == 4 && add->size(0) == x.size(0) && add->size(1) == cout &&
                    add->size(2) == x.size(2) && add->size(3) == x.size(3) &&
                    add->scalar_type() == x.scalar_type() && add->device() == x.device(),
                "add must be (B, C_out, H, W) = (", x.size(0), ", ", cout, ", ", x.size(2), ", ",
                x.size(3), ") with x's dtype and device, got ", describe(*add));
}

// Whether the CUDA kernel takes these operands (otherwise the CUDA op runs the composite): fp16 or
// bf16, C_in and C_out multiples of 32 (the K chunk and the warp's N tile), sizes within its int32
// tile indexing. The engine routes a convolution to the op only where this holds.
inline bool kernel_applies(const at::Tensor& x, const at::Tensor& weight) {
  const at::ScalarType t = x.scalar_type();
  const int64_t tiles = x.size(0) * ((x.size(2) + 3) / 4) * ((x.size(3) + 31) / 32);
  return (t == at::kHalf || t == at::kBFloat16) && x.dim() == 4 && weight.dim() == 4 &&
         weight.size(2) == 3 && weight.size(3) == 3 && x.size(1) % 32 == 0 && x.size(1) > 0 &&
         weight.size(0) % 32 == 0 && weight.size(0) > 0 && x.size(2) < (1 << 24) &&
         x.size(3) < (1 << 24) && tiles * 2 < (int64_t{1} << 31) && weight.size(0) / 32 < 65536;
}

// The op's definition in library calls: float32 sums of the (exact) products of x and weight
// (TF32 off), + bias + add in float32, ReLU (NaN kept), one rounding to x's dtype; channels-last.
at::Tensor composite(const at::Tensor& x, const at::Tensor& weight,
                     const std::optional<at::Tensor>& bias, const std::optional<at::Tensor>& add,
                     bool relu);

}  // namespace priormotion::conv3x3_fused_detail
