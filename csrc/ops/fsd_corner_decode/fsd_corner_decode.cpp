// SPDX-License-Identifier: Apache-2.0
// fsd_corner_decode: schema and C++ entry. Kernels: cpu/ (the composite), cuda/ (one tensor-core
// pass). FSD's whole step after the rollout: the 2x2 corner convolution of the low-resolution
// hidden map (ops/fsd_decode.py: every sub-pixel phase of the 3x3 conv of the nearest-upsampled
// map) and fsd_decode's phase pick + base + ReLU + 1x1, without the corners ever leaving the chip:
// the engine's (20, 512, 65, 65) corners were 86 MB written by the conv and read back by the decode.
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include "ops/ops.h"

namespace priormotion::ops {

at::Tensor fsd_corner_decode(const at::Tensor& hidden, const at::Tensor& corner_weight,
                             const at::Tensor& base, const at::Tensor& weight,
                             const at::Tensor& bias, int64_t scale) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::fsd_corner_decode", "")
                       .typed<decltype(fsd_corner_decode)>();
  return op.call(hidden, corner_weight, base, weight, bias, scale);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def(
      "fsd_corner_decode(Tensor hidden, Tensor corner_weight, Tensor base, Tensor weight, "
      "Tensor bias, int scale) -> Tensor");
}

}  // namespace priormotion::ops
