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

// The head of the engine's mapped page-locked cell buffer (engine/point_staging.h: the raw-points
// graph path), written by the host before each launch and read by the GPU in place; the int32
// cells follow it (64 bytes on, so 16-byte aligned).
struct MappedCellsHeader {
  int64_t count;        // cells that follow
  uint64_t seq;         // the staging's frame number: written to *consumed once all are read
  uint64_t table[5];    // output pointers for the frame's table-reading launch (motion_heads_graph.h)
  uint64_t reserved;
};
static_assert(sizeof(MappedCellsHeader) == 64, "the cells start 64 bytes after the header");

// CUDA, on the current stream and capturable (its arguments are fixed addresses; the count comes
// from the header when it runs): grid = 0, then 1 at each of the header's `count` cells (read
// from host memory over the bus: no copy), `table` (5 device pointers, or null) = header.table,
// and once every block has read its cells, *consumed = header.seq (host memory: the host may
// then rewrite the buffer). done_blocks: a device counter, zero between launches.
void mark_mapped_cells_cuda(const MappedCellsHeader* header, const at::Tensor& grid, void* table,
                            unsigned int* done_blocks, uint64_t* consumed);

}  // namespace priormotion::voxel_cells_detail
