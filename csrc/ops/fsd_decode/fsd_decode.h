// SPDX-License-Identifier: Apache-2.0
// fsd_decode: argument checks and the corner-map layout shared by every backend. Messages name the
// argument.
#pragma once

#include <ATen/core/Tensor.h>

#include "common/check.h"

namespace priormotion::fsd_decode_detail {

// The scale and the (B, C, h*s, w*s) base of FSD's decode (fsd_decode, fsd_corner_decode):
// returns {B, C, h, w}. scale 1 would need 3 taps per axis: a 2x2 corner covers the 2 low rows
// only for s >= 2.
struct BaseDims {
  int64_t B, C, h, w;
};
inline BaseDims check_base(const at::Tensor& base, int64_t scale) {
  TORCH_CHECK(scale >= 2, "scale must be >= 2, got ", scale);
  TORCH_CHECK(base.dim() == 4 && base.size(1) >= 1 && base.size(2) % scale == 0 &&
                  base.size(3) % scale == 0,
              "base must be (B, C, h*scale, w*scale) with scale=", scale, ", got ", describe(base));
  TORCH_CHECK(is_float_type(base.scalar_type()),
              "base must be float32, bfloat16 or float16, got ", describe(base));
  return {base.size(0), base.size(1), base.size(2) / scale, base.size(3) / scale};
}

// The 1x1 output convolution: weight (K, C = base.size(1)), bias (K,), float32 or base's dtype, on
// base's device (fsd_decode and fsd_corner_decode).
inline void check_output_conv(const at::Tensor& weight, const at::Tensor& bias, const at::Tensor& base) {
  const int64_t C = base.size(1);
  TORCH_CHECK(weight.dim() == 2 && weight.size(1) == C && weight.size(0) >= 1,
              "weight must be (K, C=", C, "), got ", describe(weight));
  TORCH_CHECK(bias.dim() == 1 && bias.size(0) == weight.size(0),
              "bias must be (K=", weight.size(0), ",), got ", describe(bias));
  for (auto [name, t] : {std::pair<const char*, const at::Tensor*>{"weight", &weight},
                         {"bias", &bias}}) {
    TORCH_CHECK((t->scalar_type() == at::kFloat || t->scalar_type() == base.scalar_type()) &&
                    t->device() == base.device(),
                name, " must be float32 or base's dtype, on base's device (", base.device(),
                "), got ", describe(*t));
  }
}

// corners (B, s*s*C, h+1, w+1) for one step, or (B, T, s*s*C, h+1, w+1) for T steps over the same
// base; base (B, C, h*s, w*s); weight (K, C); bias (K,). One float dtype for corners and base;
// weight/bias float32 or that dtype; one device.
inline void check_inputs(const at::Tensor& corners, const at::Tensor& base,
                         const at::Tensor& weight, const at::Tensor& bias, int64_t scale) {
  const auto [B, C, h, w] = check_base(base, scale);
  const bool steps = corners.dim() == 5;
  const int64_t o = steps ? 1 : 0;  // the map dims start after (B) or (B, T)
  TORCH_CHECK((corners.dim() == 4 || steps) && corners.size(0) == B &&
                  corners.size(1 + o) == scale * scale * C && corners.size(2 + o) == h + 1 &&
                  corners.size(3 + o) == w + 1,
              "corners must be (B, scale*scale*C, h+1, w+1) = (", B, ", ", scale * scale * C, ", ",
              h + 1, ", ", w + 1, ") or (B, T, ", scale * scale * C, ", ", h + 1, ", ", w + 1,
              ") for T steps, got ", describe(corners));
  TORCH_CHECK(corners.scalar_type() == base.scalar_type() && corners.device() == base.device(),
              "corners must have base's dtype and device (", base.scalar_type(), " on ",
              base.device(), "), got ", describe(corners));
  check_output_conv(weight, bias, base);
}

// The corners as (B, T, s*s*C, h+1, w+1) whose every (b, t) map is channels-last dense (a pixel's
// s*s*C values one contiguous run, pixels row-major), in any order of the maps: the kernels index a
// map by (b * stride_b + t * stride_t). So (T, B, ...) buffers viewed as (B, T, ...) (the engine's
// batched corner conv over the rollout steps) and channels-last 4-D maps need no copy; anything
// else is copied once into that layout.
struct CornerMaps {
  at::Tensor maps;            // (B, T, SC, h1, w1), each map channels-last dense
  int64_t stride_b, stride_t;  // element strides of the two leading dims
};

inline CornerMaps corner_maps(const at::Tensor& corners) {
  at::Tensor c = corners.dim() == 4 ? corners.unsqueeze(1) : corners;
  const int64_t SC = c.size(2), h1 = c.size(3), w1 = c.size(4);
  const auto dense = [&](const at::Tensor& t) {
    // size-1 dims may carry any stride; compare only where it matters
    return (SC == 1 || t.stride(2) == 1) && (w1 == 1 || t.stride(4) == SC) &&
           (h1 == 1 || t.stride(3) == SC * w1);
  };
  if (!dense(c))  // (B, T, h1, w1, SC) contiguous, viewed back: each map channels-last dense
    c = c.permute({0, 1, 3, 4, 2}).contiguous().permute({0, 1, 4, 2, 3});
  const int64_t map = SC * h1 * w1;
  return {c, c.size(0) == 1 ? c.size(1) * map : c.stride(0), c.size(1) == 1 ? map : c.stride(1)};
}

}  // namespace priormotion::fsd_decode_detail
