// SPDX-License-Identifier: Apache-2.0
// fsd_tapsum_decode: schema and C++ entry. Kernels: cpu/fsd_tapsum_decode_kernel.cpp,
// cuda/fsd_tapsum_decode_kernel.cu.
// The tail of FSD steps from 9 "tap-sum" maps of the low-resolution state (one 1x1 convolution of
// it, fsd_tapsum_weight): each output pixel of the 3x3 convolution of the nearest x s upsampled
// map is a signed sum of 1, 3 or 9 of their values; the op forms it, adds the step-invariant base,
// applies ReLU and the 1x1 output convolution, in one pass.
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include "ops/ops.h"

namespace priormotion::ops {

at::Tensor fsd_tapsum_decode(const at::Tensor& sums, const at::Tensor& base, const at::Tensor& weight,
                             const at::Tensor& bias, int64_t scale) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::fsd_tapsum_decode", "")
                       .typed<decltype(fsd_tapsum_decode)>();
  return op.call(sums, base, weight, bias, scale);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def("fsd_tapsum_decode(Tensor sums, Tensor base, Tensor weight, Tensor bias, int scale) -> Tensor");
}

}  // namespace priormotion::ops
