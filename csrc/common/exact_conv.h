// SPDX-License-Identifier: Apache-2.0
// A library 2-D convolution (stride 1) in x's dtype whose float32 sums stay float32: TF32 off
// whatever the process-wide flags say (torch's cuDNN default is on, which the ops' float32
// contract does not allow). The weight and bias are rounded to x's dtype first, the weight laid
// out channels-last. Used by the composite paths of the fused ops.
#pragma once

#include <ATen/Context.h>
#include <ATen/ops/_convolution.h>

#include <optional>

namespace priormotion {

inline at::Tensor exact_conv2d(const at::Tensor& x, const at::Tensor& weight,
                               const std::optional<at::Tensor>& bias, int64_t padding) {
  const auto& ctx = at::globalContext();
  const at::ScalarType t = x.scalar_type();
  const at::Tensor w = weight.to(t).contiguous(at::MemoryFormat::ChannelsLast);
  const std::optional<at::Tensor> b =
      bias.has_value() ? std::optional<at::Tensor>(bias->to(t)) : std::nullopt;
  return at::_convolution(x, w, b, {1, 1}, {padding, padding}, {1, 1}, /*transposed=*/false,
                          {0, 0}, /*groups=*/1, ctx.benchmarkCuDNN(), ctx.deterministicCuDNN(),
                          ctx.userEnabledCuDNN(), /*allow_tf32=*/false);
}

}  // namespace priormotion
