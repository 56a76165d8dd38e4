// SPDX-License-Identifier: Apache-2.0
// M0 of the PriorMotion engine on the CPU and on CUDA: the cumulative displacement over time, in
// float32 and in the engine dtype, in one pass over the increments.
#pragma once

#include <ATen/core/Tensor.h>

#include <tuple>
#include <utility>

namespace priormotion::engine {

// inc (B, T, C, H, W) float32/bfloat16/float16, any strides (the engine's is a channels-last view
// of the heads' output). Returns (m0f, m0): contiguous (B, T, C, H, W) float32 and `dtype`, the
// same bits as at::cumsum(inc, 1, at::kFloat) and its .to(dtype): per cell a float64 running sum
// of the float32-widened increments in time order, each step's sum rounded to float32 (ATen's CPU
// cumsum accumulates in float64), then rounded to nearest even into `dtype`.
//
// Why: ATen converts the strided view to a contiguous float32 copy, then sums along a dim of stride
// H*W, one cell at a time, and .to(dtype) is a third pass: 5-6 ms of a bf16 frame on 2 cores.
// The pass runs with AVX-512 (2 x 8 float64 lanes) or AVX2 (4 x 4); without either (or for T * C >
// 64) it is exactly that ATen path.
std::pair<at::Tensor, at::Tensor> cumulative_motion_cpu(const at::Tensor& inc, at::ScalarType dtype);

// Whether cumulative_motion_cpu runs its one pass on this CPU (for T * C <= 64), not ATen's path.
bool cumulative_motion_cpu_pass();

// The same on CUDA (cumulative_motion_cuda.cu, CUDA builds only): the bits of at::cumsum(inc, 1,
// at::kFloat) on CUDA, a float32 running sum in time order (ATen's CUDA cumsum accumulates in
// float32), and its .to(dtype), in one pass. For dtype float32 both paths return m0f as m0 (as
// .to() does).
// m0_cells_last: m0 (B, T, C, H, W) has strides with each cell's T * C values contiguous, so that
// m0.reshape(B, T * C, H, W) is a channels-last view (what the CUDA local-motion convs read), and
// is never m0f (also for dtype float32).
std::pair<at::Tensor, at::Tensor> cumulative_motion_cuda(const at::Tensor& inc, at::ScalarType dtype,
                                                         bool m0_cells_last = false);

// cumulative_motion_cuda, and where cls_logits (B, 5, H, W) and state_logits (B, 2, H, W) are
// the class and state channels of the same CUDA heads map as inc (channels 0..4 and 45..46 of its
// 48-channel cells) their softmaxes in float32 in the same pass: (probs, m0f, m0) with probs
// (B, 7, H, W) float32 contiguous = cat(softmax(cls_logits, 1), softmax(state_logits, 1)), the
// bits of ATen's softmax(x, 1, float32) (its kernel for these sizes, in channel order). probs is
// undefined where the views are not that layout (the caller runs ATen's softmaxes then).
std::tuple<at::Tensor, at::Tensor, at::Tensor> heads_front_cuda(const at::Tensor& inc,
                                                                const at::Tensor& cls_logits,
                                                                const at::Tensor& state_logits,
                                                                at::ScalarType dtype,
                                                                bool m0_cells_last);

}  // namespace priormotion::engine
