// SPDX-License-Identifier: Apache-2.0
// PackedConv's Hopper route for 3x3, stride-1, padding-1 fp16/bf16 convolutions of the shapes that
// DSpG runs at 64 x 64 (engine/conv3x3_wgmma_kernel.cuh: wgmma implicit GEMM, 8 x 8-pixel tiles,
// bias / residual add / ReLU fused, float32 sums rounded once). The C++ engine packs the weight at
// load and calls run() per frame; run() launches nothing and returns false where the call does not
// fit, and PackedConv then runs cuDNN as before.
// $PRIORMOTION_CONV_WGMMA (read when a PackedConv is built): "1" takes the route where it applies;
// unset or anything else keeps cuDNN (the default until the route has been measured in frames).
#pragma once

#include <ATen/core/Tensor.h>

#include <optional>

namespace priormotion::engine::conv3x3_wgmma_route {

// Whether a kernel is instantiated for (C_in, C_out) in `dtype` (fp16/bf16): C_in in {32, 96, 128,
// 192} with C_out 192, 96 or 64 (the combinations of PriorMotion's DSpG and SGRU terms), in a
// build with an sm_90a target (setup.py's PRIORMOTION_CUDA_ARCHS has 90a, the default).
bool applies(int64_t cin, int64_t cout, at::ScalarType dtype);

// weight (C_out, C_in, 3, 3) -> the kernel's (C_out / NT, 9, C_in / 8, NT, 8), contiguous, same
// dtype and device.
at::Tensor pack_weight(const at::Tensor& weight);

// act(conv3x3(x) + bias (+ add)) into a new channels-last tensor, or nullopt (nothing launched)
// where the call does not fit: not a CUDA build or not an sm_90 device, x not (B, C_in, H, W)
// channels-last contiguous with H and W multiples of 8, add not of the output's shape and layout,
// pointers not 16-byte aligned. bias: (C_out,) float32 or undefined.
std::optional<at::Tensor> run(const at::Tensor& x, const at::Tensor& packed, int64_t cout,
                              const std::optional<at::Tensor>& bias_f32,
                              const std::optional<at::Tensor>& add, bool relu);

}  // namespace priormotion::engine::conv3x3_wgmma_route
