// SPDX-License-Identifier: Apache-2.0
// The two memory passes around the PriorMotion engine's TSA on the CPU, each one loop with AVX-512
// (or AVX2 on CPUs without it: the same operations per lane, the same bits):
// the motion-token embedding before it and the mean over time after it. Both compute in float32
// and round once into the engine dtype (ATen's route rounds the bf16 product, then the bf16 sum
// with the bias; its mean first casts the whole (N, T, D) map to a float32 copy).
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/core/Device.h>

#include <utility>

namespace priormotion::engine {

// Whether the two passes below run (a CPU with AVX-512 F/BW/VL or AVX2, D a multiple of 16 up to 256,
// float32/bfloat16/float16); otherwise the engine keeps ATen's ops.
bool tsa_tokens_supported(c10::Device device, at::ScalarType dtype, int64_t d);

// x (N*T, D), contiguous in seq's dtype: x[n*T + t, :] = seq[n, t, 0] * weight[:, 0] +
// seq[n, t, 1] * weight[:, 1] + bias[t, :]. seq (N, T, 2) any strides; weight (D, 2), bias (T, D)
// in seq's dtype.
at::Tensor motion_tokens_cpu(const at::Tensor& seq, const at::Tensor& weight, const at::Tensor& bias);

// (N, T, D) contiguous -> (N, D): the float32 sum over t in order, divided by T, rounded once.
at::Tensor time_mean_cpu(const at::Tensor& tokens);

// CUDA (tsa_tokens_cuda.cu, CUDA builds only), D = 64, float32/bfloat16/float16: the token
// embedding of motion_tokens_cpu (the same float32 expression, rounded once: the same bits) and
// TSA's first LayerNorm of its rows in the same pass (float32 two-pass over the rounded tokens,
// rounded once, as layer_norm_rows). weight_t (2, D) (the Linear's weight transposed: its two
// columns), bias (T, D), norm_weight / norm_bias (D,), all float32 contiguous on seq's device ->
// (x (N*T, D), LN(x) (N*T, D)), contiguous in `dtype`.
bool tsa_tokens_cuda_supported(c10::Device device, at::ScalarType dtype, int64_t d);
std::pair<at::Tensor, at::Tensor> motion_tokens_ln_cuda(const at::Tensor& seq, const at::Tensor& weight_t,
                                                        const at::Tensor& bias, const at::Tensor& norm_weight,
                                                        const at::Tensor& norm_bias, double eps,
                                                        at::ScalarType dtype);

// The same pass with its two inputs a row pooled from M0 on the fly, as the engine's global
// branch feeds it: m0 (B, T, 2, H, W) any strides, in the engine dtype; the rows are
// avg_pool2d(m0.reshape(B, 2T, H, W), down).permute(0, 2, 3, 1).reshape(B * H/down * W/down, T, 2)'s,
// each pooled value ATen's (the float32 sum of the window in row-major order / down^2, rounded to
// the dtype), so the outputs equal motion_tokens_ln_cuda's over ATen's pooled map bit for bit
// without the map (on an H100, session 32: a copy of M0 18.7 us, the pool 6.5 and a copy of the
// permuted map 8.2 on the global branch's chain). -> (x (N*T, D), LN(x) (N*T, D)) in m0's dtype.
std::pair<at::Tensor, at::Tensor> motion_tokens_ln_pooled_cuda(const at::Tensor& m0, int64_t down,
                                                               const at::Tensor& weight_t, const at::Tensor& bias,
                                                               const at::Tensor& norm_weight,
                                                               const at::Tensor& norm_bias, double eps);

}  // namespace priormotion::engine
