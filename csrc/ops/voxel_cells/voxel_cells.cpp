// SPDX-License-Identifier: Apache-2.0
// voxel_cells: schema and C++ entry. Kernels: cpu/voxel_cells_kernel.cpp and cuda/.
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include "ops/ops.h"

namespace priormotion::ops {

at::Tensor voxel_cells(at::TensorList points, const std::optional<at::Tensor>& sweep_index,
                       int64_t num_sweeps, const std::optional<at::Tensor>& transforms,
                       at::ArrayRef<double> voxel_size, at::ArrayRef<double> extents,
                       at::ScalarType dtype, c10::string_view layout) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::voxel_cells", "")
                       .typed<decltype(voxel_cells)>();
  return op.call(points, sweep_index, num_sweeps, transforms, voxel_size, extents, dtype, layout);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def(
      "voxel_cells(Tensor[] points, Tensor? sweep_index, int num_sweeps, Tensor? transforms, "
      "float[] voxel_size, float[] extents, ScalarType dtype, str layout) -> Tensor");
}

}  // namespace priormotion::ops
