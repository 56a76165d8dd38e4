// SPDX-License-Identifier: Apache-2.0
// layer_norm_rows: schema and C++ entry. Kernels: cpu/layer_norm_rows_kernel.cpp, cuda/.
// LayerNorm over the last dimension, computed in float32 and rounded once to x's dtype: what
// PriorMotion's token blocks run on (N * T, C = 64) rows. ATen's CUDA LayerNorm gives each such
// short row a block of its own (27 us a call in the H200 profile); the CUDA kernel here gives it
// a warp.
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include "ops/ops.h"

namespace priormotion::ops {

at::Tensor layer_norm_rows(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
                           double eps) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::layer_norm_rows", "")
                       .typed<decltype(layer_norm_rows)>();
  return op.call(x, weight, bias, eps);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def("layer_norm_rows(Tensor x, Tensor weight, Tensor bias, float eps) -> Tensor");
}

}  // namespace priormotion::ops
