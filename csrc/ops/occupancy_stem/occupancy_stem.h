// SPDX-License-Identifier: Apache-2.0
// occupancy_stem: argument checks shared by every backend, and the composite (the CPU kernel and
// the CUDA fallback). Messages name the argument.
#pragma once

#include <ATen/ops/relu.h>

#include <optional>

#include "common/check.h"
#include "common/exact_conv.h"
#include "ops/occupancy_conv/occupancy_conv.h"
#include "ops/ops.h"

namespace priormotion::occupancy_stem_detail {

// bev and w1/b1 as occupancy_conv's; w2 (C2, C1, 3, 3) float32 or in dtype, b2 (C2,) float32 or
// None.
inline void check_inputs(const at::Tensor& bev, const at::Tensor& w1,
                         const std::optional<at::Tensor>& b1, const at::Tensor& w2,
                         const std::optional<at::Tensor>& b2, at::ScalarType dtype) {
  occupancy_conv_detail::check_inputs(bev, w1, b1, dtype);
  TORCH_CHECK(w2.dim() == 4 && w2.size(1) == w1.size(0) && w2.size(2) == 3 && w2.size(3) == 3 &&
                  w2.size(0) >= 1,
              "w2 must be (C2, C1=", w1.size(0), ", 3, 3), got ", describe(w2));
  TORCH_CHECK((w2.scalar_type() == at::kFloat || w2.scalar_type() == dtype) &&
                  w2.device() == bev.device(),
              "w2 must be float32 or ", dtype, " on bev's device (", bev.device(), "), got ",
              describe(w2));
  if (b2.has_value()) {
    TORCH_CHECK(b2->dim() == 1 && b2->size(0) == w2.size(0) && b2->scalar_type() == at::kFloat &&
                    b2->device() == bev.device(),
                "b2 must be (C2=", w2.size(0), ",) float32 on bev's device or None, got ",
                describe(*b2));
  }
}

// The two layers one after the other: occupancy_conv (rounded to dtype), then the dense 3x3
// convolution of that in dtype (w2 and b2 rounded to dtype; cuDNN / oneDNN, no TF32) and the ReLU.
inline at::Tensor composite(const at::Tensor& bev, const at::Tensor& w1,
                            const std::optional<at::Tensor>& b1, const at::Tensor& w2,
                            const std::optional<at::Tensor>& b2, at::ScalarType dtype) {
  const at::Tensor x = ops::occupancy_conv(bev, w1, b1, true, dtype);
  return at::relu(exact_conv2d(x, w2, b2, 1)).contiguous(at::MemoryFormat::ChannelsLast);
}

}  // namespace priormotion::occupancy_stem_detail
