// SPDX-License-Identifier: Apache-2.0
// voxel_cells: the argument checks shared by the CPU and CUDA entries, and the two pieces the CUDA
// engine's point staging calls directly (engine/point_staging.cpp): the CPU binning into a caller's
// buffer (page-locked memory) and, on the GPU, marking those cells in a grid.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/ArrayRef.h>
#include <c10/util/string_view.h>

#include <cstdint>
#include <limits>
#include <optional>

#include "ops/voxel_scatter/voxel_scatter.h"

namespace priormotion::voxel_cells_detail {

// voxel_scatter's checks (the grid is voxel_scatter's for the same arguments), plus the index
// dtype: int32 or int64, and int32 only when every offset, up to num_sweeps * cells - 1, fits it.
inline voxel_scatter_detail::Grid check_inputs(at::TensorList points,
                                               const std::optional<at::Tensor>& sweep_index,
                                               int64_t num_sweeps,
                                               const std::optional<at::Tensor>& transforms,
                                               at::ArrayRef<double> voxel_size,
                                               at::ArrayRef<double> extents, at::ScalarType dtype,
                                               c10::string_view layout) {
  TORCH_CHECK(dtype == at::kInt || dtype == at::kLong, "dtype must be int32 or int64, got ", dtype);
  const auto g = voxel_scatter_detail::check_inputs(points, sweep_index, num_sweeps, transforms,
                                                    voxel_size, extents, at::kByte, layout);
  // cells <= 2^31 (checked above), so the product cannot overflow int64 before num_sweeps ~ 2^32.
  TORCH_CHECK(dtype == at::kLong || (num_sweeps <= (int64_t{1} << 31) &&
                                     num_sweeps * g.cells - 1 <= std::numeric_limits<int32_t>::max()),
              "dtype int32 cannot hold the cell offsets of ", num_sweeps, " sweeps of ", g.cells,
              " cells (up to ", num_sweeps, " * ", g.cells, " - 1 > 2^31 - 1); use int64");
  return g;
}

// The CPU kernel into `out` (g.num_points elements of dtype int32 or int64, any host memory):
// arguments as checked by check_inputs, CPU tensors.
void cells_cpu(const voxel_scatter_detail::Grid& g, at::TensorList points,
               const std::optional<at::Tensor>& sweep_index,
               const std::optional<at::Tensor>& transforms, at::ScalarType dtype, void* out);

// CUDA: grid (contiguous, 1-byte elements, on cells' device) = 0, then 1 at every offset >= 0 of
// cells ((N,) int32, each < grid.numel() or -1), on the current stream. Not an op: the inverse of
// voxel_cells for the engine's uint8 grid, defined as `grid.view(-1)[cells[cells >= 0]] = 1`.
void mark_cells_cuda(const at::Tensor& cells, const at::Tensor& grid);

}  // namespace priormotion::voxel_cells_detail
