// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of voxel_cells: voxel_scatter's binning pass (voxel_binning.cuh, bit-exact with the
// CPU kernels) writing each point's cell offset, or -1; and mark_cells_cuda, the engine's way back
// from those offsets to a uint8 grid.
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>

#include "common/check.h"
#include "ops/voxel_cells/voxel_cells.h"
#include "ops/voxel_scatter/cuda/voxel_binning.cuh"

namespace priormotion {
namespace {

// voxel_binning_cuda's sink for per-point offsets of type I (int32_t or int64_t).
template <typename I>
struct CellSink {
  I* out;
  int64_t out_st;
  __device__ void put(int64_t row, int64_t t, int64_t c) const {
    out[row] = c >= 0 ? static_cast<I>(t * out_st + c) : I{-1};
  }
  __device__ void drop(int64_t row) const { out[row] = I{-1}; }
};

int sm_count(c10::Device device) {
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, device.index()));
  return sms;
}

at::Tensor voxel_cells_cuda(at::TensorList points, const std::optional<at::Tensor>& sweep_index,
                            int64_t num_sweeps, const std::optional<at::Tensor>& transforms,
                            at::ArrayRef<double> voxel_size, at::ArrayRef<double> extents,
                            at::ScalarType dtype, c10::string_view layout) {
  const auto g = voxel_cells_detail::check_inputs(points, sweep_index, num_sweeps, transforms,
                                                  voxel_size, extents, dtype, layout);
  TORCH_CHECK(points[0].is_cuda(), "points must be CUDA tensors here, got ", describe(points[0]));
  const c10::cuda::CUDAGuard guard(points[0].device());
  auto out = at::empty({g.num_points}, points[0].options().dtype(dtype));
  if (g.num_points == 0) return out;
  at::Tensor tf;  // a device-side contiguous copy if needed (async, on this stream)
  if (transforms.has_value()) tf = transforms->contiguous();
  const at::ScalarType si_type = sweep_index.has_value() ? sweep_index->scalar_type() : at::kLong;
  auto P = voxel_binning_cuda::params_of(g, tf, sweep_index);
  const auto stream = c10::cuda::getCurrentCUDAStream();
  const int sms = sm_count(points[0].device());
  if (dtype == at::kInt)
    voxel_binning_cuda::launch_bins(P, points, si_type,
                                    CellSink<int32_t>{out.mutable_data_ptr<int32_t>(), P.out_st},
                                    stream, sms);
  else
    voxel_binning_cuda::launch_bins(P, points, si_type,
                                    CellSink<int64_t>{out.mutable_data_ptr<int64_t>(), P.out_st},
                                    stream, sms);
  return out;
}

// NB: several points may mark one cell; they all store 1, so the order is moot.
__global__ void mark_cells_kernel(const int32_t* __restrict__ cells, int64_t n,
                                  uint8_t* __restrict__ grid) {
  for (int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; i < n;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int32_t c = cells[i];
    if (c >= 0) grid[c] = 1;
  }
}

// mark_mapped_cells_cuda's kernel: the cells four at a time (one 16-byte load each over the bus),
// then the tail. Offsets outside the grid are skipped (the host binning never writes one).
__global__ void mark_mapped_cells_kernel(const voxel_cells_detail::MappedCellsHeader* header,
                                         uint8_t* __restrict__ grid, int64_t numel,
                                         uint64_t* __restrict__ table,
                                         unsigned int* done_blocks, uint64_t* consumed) {
  __shared__ int64_t s_count;
  __shared__ uint64_t s_seq;
  if (threadIdx.x == 0) {
    s_count = header->count;
    s_seq = header->seq;
  }
  if (table != nullptr && blockIdx.x == 0 && threadIdx.x < 5) table[threadIdx.x] = header->table[threadIdx.x];
  __syncthreads();
  const int64_t n = s_count;
  const int32_t* cells = reinterpret_cast<const int32_t*>(header + 1);
  const auto mark = [&](int32_t c) {
    if (c >= 0 && c < numel) grid[c] = 1;
  };
  const int64_t first = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  const int64_t stride = static_cast<int64_t>(gridDim.x) * blockDim.x;
  const int4* quads = reinterpret_cast<const int4*>(cells);
  for (int64_t i = first; i < n / 4; i += stride) {
    const int4 q = quads[i];
    mark(q.x);
    mark(q.y);
    mark(q.z);
    mark(q.w);
  }
  for (int64_t i = n / 4 * 4 + first; i < n; i += stride) mark(cells[i]);
  // Every load of this block has returned (its values were stored above) before the barrier; the
  // last block to arrive tells the host that the buffer may be rewritten.
  __syncthreads();
  if (threadIdx.x == 0) {
    __threadfence();
    if (atomicAdd(done_blocks, 1u) == gridDim.x - 1) {
      *done_blocks = 0;  // for the next launch (stream-ordered after this one)
      __threadfence_system();
      *reinterpret_cast<volatile uint64_t*>(consumed) = s_seq;
    }
  }
}

}  // namespace

void voxel_cells_detail::mark_mapped_cells_cuda(const MappedCellsHeader* header, const at::Tensor& grid,
                                                void* table, unsigned int* done_blocks,
                                                uint64_t* consumed) {
  TORCH_CHECK(grid.is_cuda() && grid.element_size() == 1 && grid.is_contiguous() &&
                  grid.numel() <= std::numeric_limits<int32_t>::max(),
              "grid must be a contiguous 1-byte CUDA tensor of < 2^31 elements, got ", describe(grid));
  const c10::cuda::CUDAGuard guard(grid.device());
  const auto stream = c10::cuda::getCurrentCUDAStream();
  C10_CUDA_CHECK(cudaMemsetAsync(grid.mutable_data_ptr(), 0, grid.nbytes(), stream));
  // A fixed grid (the count is known only when the kernel runs): 2 blocks an SM, 16 bytes a
  // thread a step, so a 140k-point frame's cells are one step of loads in flight at once.
  constexpr int kThreads = 256;
  const int blocks = 2 * sm_count(grid.device());
  mark_mapped_cells_kernel<<<blocks, kThreads, 0, stream>>>(
      header, static_cast<uint8_t*>(grid.mutable_data_ptr()), grid.numel(),
      static_cast<uint64_t*>(table), done_blocks, consumed);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

void voxel_cells_detail::mark_cells_cuda(const at::Tensor& cells, const at::Tensor& grid) {
  TORCH_CHECK(cells.is_cuda() && cells.dim() == 1 && cells.scalar_type() == at::kInt &&
                  cells.is_contiguous(),
              "cells must be a contiguous (N,) int32 CUDA tensor, got ", describe(cells));
  TORCH_CHECK(grid.device() == cells.device() && grid.element_size() == 1 && grid.is_contiguous() &&
                  grid.numel() <= std::numeric_limits<int32_t>::max(),
              "grid must be a contiguous 1-byte tensor of < 2^31 elements on ", cells.device(),
              ", got ", describe(grid));
  const c10::cuda::CUDAGuard guard(cells.device());
  const auto stream = c10::cuda::getCurrentCUDAStream();
  C10_CUDA_CHECK(cudaMemsetAsync(grid.mutable_data_ptr(), 0, grid.nbytes(), stream));
  const int64_t n = cells.numel();
  if (n == 0) return;
  constexpr int kThreads = 256;
  const int blocks = static_cast<int>(
      std::min<int64_t>((n + kThreads - 1) / kThreads, static_cast<int64_t>(sm_count(cells.device())) * 8));
  mark_cells_kernel<<<blocks, kThreads, 0, stream>>>(cells.const_data_ptr<int32_t>(), n,
                                                     static_cast<uint8_t*>(grid.mutable_data_ptr()));
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) {
  m.impl("voxel_cells", &voxel_cells_cuda);
}

}  // namespace priormotion
