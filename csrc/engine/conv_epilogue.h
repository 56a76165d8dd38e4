// SPDX-License-Identifier: Apache-2.0
// PackedConv's epilogue on CUDA where cuDNN's fused conv + bias (+ add) + ReLU does not apply: a
// convolution without a following ReLU (ATen exposes cuDNN's fused form only with a ReLU), every
// float32 convolution, and shapes cuDNN's fused form refuses.
//
// Why: ATen's way is one pass per step (y += bias, y += add, relu), each a broadcast or strided
// TensorIterator kernel that is not vectorised: 11 of them took 50 us of a PriorMotion fp16 frame
// on an H200 (session 15), 2.5-12.5 us each.
#pragma once

#include <ATen/core/Tensor.h>

#include <optional>

namespace priormotion::engine {

// y = act(y + bias [+ add]) in place, with ATen's roundings: y + bias rounded to y's dtype, then
// + add rounded again, then ReLU (NaN kept) where relu. One pass on the CUDA fast path: y dense
// with its channels innermost (channels-last, 2-D or 3-D), bias (C,) and add (y's shape and
// strides) in y's dtype, float32/float16/bfloat16. Anything else takes ATen's ops, as before.
// $PRIORMOTION_CONV_EPILOGUE=aten (read at each call) takes ATen's ops always, for measurements.
void conv_epilogue(at::Tensor& y, const std::optional<at::Tensor>& bias,
                   const std::optional<at::Tensor>& add, bool relu);

// The CUDA pass (conv_epilogue_cuda.cu; CUDA builds only); false where the fast path's conditions
// above do not hold (nothing was written).
bool conv_epilogue_cuda(at::Tensor& y, const std::optional<at::Tensor>& bias,
                        const std::optional<at::Tensor>& add, bool relu);

}  // namespace priormotion::engine
