// SPDX-License-Identifier: Apache-2.0
// conv3x3_winograd: argument checks, the forward shared by the op and the CPU engines, and the
// engines' route rule. The function is conv3x3_fused's (act(conv3x3(x) + bias + add), channels-last,
// x's dtype); the CPU computes it by Winograd F(4x4, 3x3) (common/winograd_f32.h), whose float32
// error is a few times a direct convolution's (the table in tests/test_conv3x3_winograd.py).
#pragma once

#include <ATen/core/Tensor.h>

#include <optional>

namespace priormotion::conv3x3_winograd_detail {

// conv3x3_fused's checks of x, weight, bias, add, then weight_t: (36, C_in, C_out) float32, dense,
// on the CPU, and equal to conv3x3_winograd_weight(weight) on a few (input, output) channel pairs
// (a transform of another layer or another shape is refused, not silently used).
void check_inputs(const at::Tensor& x, const at::Tensor& weight, const std::optional<at::Tensor>& bias,
                  const std::optional<at::Tensor>& add, const std::optional<at::Tensor>& weight_t);

// weight (C_out, C_in, 3, 3) float -> (36, C_in, C_out) float32, G w G^T in float64 rounded once;
// undefined tensor when a transformed value is not finite.
at::Tensor transform(const at::Tensor& weight);

// Whether this CPU's vector kernels take C_in -> C_out: both multiples of 16 (AVX-512) or of 8
// (AVX2); otherwise the op convolves directly.
bool kernel_applies(int64_t cin, int64_t cout);

// The op's CPU forward for checked inputs: Winograd where kernel_applies and weight_t (computed
// here if absent) is finite, widening half types exactly to float32 and rounding the result once;
// the direct composite (conv3x3_fused_detail::composite) otherwise and whenever an inf or NaN
// reached a transform (it would spread over whole 4 x 4 tiles, where the direct convolution keeps
// it to the 3 x 3 neighbourhood the reference gives).
at::Tensor forward_cpu(const at::Tensor& x, const at::Tensor& weight,
                       const std::optional<at::Tensor>& bias, const std::optional<at::Tensor>& add,
                       bool relu, const std::optional<at::Tensor>& weight_t);

// Whether the CPU engines (and the Python plans: priormotion_rt/frozen/conv.py, through the
// binding) run a 3x3 stride-1 padding-1 convolution of this dtype and channels as this op instead
// of oneDNN's direct one: where kernel_applies and C_in * C_out <= 256^2, for float32; for bf16 /
// fp16 (widened) also C_in, C_out >= 128 and a CPU without AMX-BF16.
// $PRIORMOTION_CONV3X3_WINOGRAD (read on every call): unset / "auto": that rule; "0": never; "1":
// half types at any channel count too.
bool engine_route(at::ScalarType dtype, int64_t cin, int64_t cout);

}  // namespace priormotion::conv3x3_winograd_detail
