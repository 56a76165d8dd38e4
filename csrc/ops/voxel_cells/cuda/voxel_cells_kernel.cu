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

}  // namespace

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
