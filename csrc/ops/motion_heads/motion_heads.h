// SPDX-License-Identifier: Apache-2.0
// motion_heads: argument checks shared by every backend, and the composite (the CPU kernel and the
// CUDA fallback). Messages name the argument.
#pragma once

#include <ATen/ops/relu.h>

#include <cmath>
#include <optional>
#include <tuple>

#include "common/check.h"
#include "common/exact_conv.h"
#include "ops/ops.h"

namespace priormotion::motion_heads_detail {

using Outputs = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

// features (B, F, H, W) float in dtype; w1 (M, F, 3, 3), w2 (C + 2T + 2, M, 1, 1) float32 or the
// features' dtype; b1 (M,), b2 (C + 2T + 2,) float32; all on the features' device; C >= 2, T >= 1.
inline int64_t check_inputs(const at::Tensor& feats, const at::Tensor& w1,
                            const std::optional<at::Tensor>& b1, const at::Tensor& w2,
                            const std::optional<at::Tensor>& b2, int64_t num_classes,
                            double threshold) {
  TORCH_CHECK(feats.dim() == 4 && is_float_type(feats.scalar_type()),
              "features must be (B, F, H, W) float32, bfloat16 or float16, got ", describe(feats));
  const auto f32_here = [&](const at::Tensor& t) {
    return t.scalar_type() == at::kFloat && t.device() == feats.device();
  };
  const auto weight_here = [&](const at::Tensor& t) {
    return f32_here(t) || (t.scalar_type() == feats.scalar_type() && t.device() == feats.device());
  };
  TORCH_CHECK(w1.dim() == 4 && w1.size(1) == feats.size(1) && w1.size(2) == 3 && w1.size(3) == 3 &&
                  w1.size(0) >= 1 && weight_here(w1),
              "w1 must be (M, F=", feats.size(1), ", 3, 3) float32 or the features' dtype on the "
              "features' device, got ", describe(w1));
  TORCH_CHECK(num_classes >= 2, "num_classes must be >= 2, got ", num_classes);
  const int64_t cout = num_classes + 4;  // at least one step
  TORCH_CHECK(w2.dim() == 4 && w2.size(1) == w1.size(0) && w2.size(2) == 1 && w2.size(3) == 1 &&
                  w2.size(0) >= cout && (w2.size(0) - num_classes - 2) % 2 == 0 && weight_here(w2),
              "w2 must be (num_classes + 2 T + 2, M=", w1.size(0), ", 1, 1) float32 or the "
              "features' dtype on the features' device with num_classes = ", num_classes,
              ", T >= 1, got ", describe(w2));
  TORCH_CHECK(!b1.has_value() || (b1->dim() == 1 && b1->size(0) == w1.size(0) && f32_here(*b1)),
              "b1 must be (M=", w1.size(0), ",) float32 on the features' device or None, got ",
              b1.has_value() ? describe(*b1) : std::string());
  TORCH_CHECK(!b2.has_value() || (b2->dim() == 1 && b2->size(0) == w2.size(0) && f32_here(*b2)),
              "b2 must be (", w2.size(0), ",) float32 on the features' device or None, got ",
              b2.has_value() ? describe(*b2) : std::string());
  TORCH_CHECK(std::isfinite(threshold) && threshold >= 0, "threshold must be finite and >= 0, got ",
              threshold);
  return (w2.size(0) - num_classes - 2) / 2;
}

// The layers one after the other: conv3x3 + ReLU and the 1x1 in the features' dtype (weights
// rounded to it; the library's convolutions, no TF32), the logits widened to float32,
// motion_postprocess.
inline Outputs composite(const at::Tensor& feats, const at::Tensor& w1,
                         const std::optional<at::Tensor>& b1, const at::Tensor& w2,
                         const std::optional<at::Tensor>& b2, int64_t num_classes,
                         double threshold) {
  const int64_t steps = (w2.size(0) - num_classes - 2) / 2;
  const at::Tensor h = at::relu(exact_conv2d(feats, w1, b1, 1));
  const at::Tensor y = exact_conv2d(h, w2, b2, 0).to(at::kFloat);
  const int64_t B = y.size(0), H = y.size(2), W = y.size(3);
  at::Tensor cls = y.slice(1, 0, num_classes).contiguous();
  at::Tensor inc = y.slice(1, num_classes, num_classes + 2 * steps).contiguous().view(
      {B, steps, 2, H, W});
  at::Tensor state = y.slice(1, num_classes + 2 * steps).contiguous();
  auto [disp, keep] = ops::motion_postprocess(inc, cls, state, threshold);
  return {inc, cls, state, disp, keep};
}

}  // namespace priormotion::motion_heads_detail
