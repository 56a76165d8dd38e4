// SPDX-License-Identifier: Apache-2.0
// occupancy_stem: schema and C++ entry. Kernels: cpu/ (the composite), cuda/ (fused, fp16/bf16).
// MotionNet's first two convolutions: conv_pre_1 straight from the occupancy grid
// (occupancy_conv), then conv_pre_2. The CUDA kernel makes each tile's conv_pre_1 output (with its
// halo) in shared memory and feeds it to tensor cores, so that 21 MB map of a frame never goes
// through DRAM.
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include "ops/ops.h"

namespace priormotion::ops {

at::Tensor occupancy_stem(const at::Tensor& bev, const at::Tensor& w1,
                          const std::optional<at::Tensor>& b1, const at::Tensor& w2,
                          const std::optional<at::Tensor>& b2, at::ScalarType dtype) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::occupancy_stem", "")
                       .typed<decltype(occupancy_stem)>();
  return op.call(bev, w1, b1, w2, b2, dtype);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def(
      "occupancy_stem(Tensor bev, Tensor w1, Tensor? b1, Tensor w2, Tensor? b2, ScalarType dtype) "
      "-> Tensor");
}

}  // namespace priormotion::ops
