// SPDX-License-Identifier: Apache-2.0
// DSpG's dynamic / static split of the prior on CUDA (dspg_split_cuda.cu, CUDA builds only): the
// two bodies' inputs prior * P and prior * (1 - P) in one pass.
#pragma once

#include <ATen/core/Tensor.h>

#include <utility>

namespace priormotion::engine {

// prior (B, C, h, w) dense channels-last, p (B, 1, h, w) contiguous, both CUDA in one dtype
// (float32, float16 or bfloat16), C a multiple of 8 and both 16-byte aligned: what
// dspg_split_cuda takes. Anything else takes ATen's ops (the caller's fallback).
bool dspg_split_cuda_applies(const at::Tensor& prior, const at::Tensor& p);

// -> (prior * p, prior * (1 - p)), channels-last like prior, with ATen's bits: each product and
// 1 - p computed in float32 and rounded to the dtype once, as ATen's CUDA mul and rsub do
// (1 - p is itself rounded before the second product). ATen broadcasts p over the channels of a
// channels-last map with its strided elementwise kernel: 12.6 + 6.7 us (three launches) at
// (1, 128, 64, 64) fp16 on an H100 (session 32's trace), for 3 MB of traffic.
std::pair<at::Tensor, at::Tensor> dspg_split_cuda(const at::Tensor& prior, const at::Tensor& p);

}  // namespace priormotion::engine
