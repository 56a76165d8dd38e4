// SPDX-License-Identifier: Apache-2.0
// The PriorMotion engine's instance inputs on CUDA (instance_inputs_cuda.cu, CUDA builds only):
// what RVpE::instances computes between the instances' top-k and their LSTM, in one launch.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>

namespace priormotion::engine {

// m0f (B, T, 2, H, W) float32 metres, probs (B, ncls, H, W) float32 (any strides), index (B, N)
// int64: each instance's cell on the (H / down, W / down) pattern grid (in range: the top-k's).
// For each instance the central blk x blk cells of its down x down footprint at full resolution,
// cell k = (row r0 + k / blk, column c0 + k % blk): -> (B * N, T, 2 * blk^2 + ncls + 2) float32,
// per step [the cells' positions (centre + displacement) / scale as (x, y) pairs, the cells' mean
// class probabilities, their mean displacement]: RVpE::instances' ATen route, with its bits for
// blk <= 2 (the design's 2: the means add the cells in ATen's reduction order); for larger blocks
// the same order is followed as far as it is known, so at worst float32 round-off of ATen's.
at::Tensor instance_inputs_cuda(const at::Tensor& m0f, const at::Tensor& probs,
                                const at::Tensor& index, int64_t down, int64_t blk, double cell,
                                double scale);

}  // namespace priormotion::engine
