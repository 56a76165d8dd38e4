// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of voxel_scatter: an async memset of the fresh grid, then voxel_binning.cuh's one
// grid-stride pass over all points (bit-exact with the CPU kernel), each kept point storing 1.
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <type_traits>

#include "ops/voxel_scatter/cuda/voxel_binning.cuh"

namespace priormotion {
namespace {

using voxel_scatter_detail::Grid;

using voxel_binning_cuda::Params;

// voxel_binning_cuda's sink for a dense grid of U (the output dtype's bit pattern).
template <typename U>
struct GridSink {
  U* out;
  int64_t out_st;
  U one;
  // NB: several points may mark one cell; they all store the same value, so the order is moot.
  __device__ void put(int64_t, int64_t t, int64_t c) const {
    if (c >= 0) out[t * out_st + c] = one;
  }
  __device__ void drop(int64_t) const {}
};

template <typename U>
void launch(Params& P, at::TensorList points, at::ScalarType si_type, void* out, U one,
            cudaStream_t stream, int sms) {
  voxel_binning_cuda::launch_bins(P, points, si_type, GridSink<U>{static_cast<U*>(out), P.out_st, one},
                                  stream, sms);
}

at::Tensor voxel_scatter_cuda(at::TensorList points, const std::optional<at::Tensor>& sweep_index,
                              int64_t num_sweeps, const std::optional<at::Tensor>& transforms,
                              at::ArrayRef<double> voxel_size, at::ArrayRef<double> extents,
                              at::ScalarType dtype, c10::string_view layout) {
  const Grid g = voxel_scatter_detail::check_inputs(points, sweep_index, num_sweeps, transforms,
                                                    voxel_size, extents, dtype, layout);
  TORCH_CHECK(points[0].is_cuda(), "points must be CUDA tensors here, got ", describe(points[0]));
  const c10::cuda::CUDAGuard guard(points[0].device());
  auto stream = c10::cuda::getCurrentCUDAStream();
  auto out = at::empty(voxel_scatter_detail::output_shape(g), points[0].options().dtype(dtype));
  C10_CUDA_CHECK(cudaMemsetAsync(out.mutable_data_ptr(), 0, out.nbytes(), stream));
  if (g.num_points == 0) return out;

  at::Tensor tf;  // a device-side contiguous copy if needed (async, on this stream)
  if (transforms.has_value()) tf = transforms->contiguous();
  const at::ScalarType si_type = sweep_index.has_value() ? sweep_index->scalar_type() : at::kLong;
  Params P = voxel_binning_cuda::params_of(g, tf, sweep_index);
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, points[0].device().index()));
  void* o = out.mutable_data_ptr();
  switch (dtype) {
    case at::kByte:
    case at::kBool:
      launch<uint8_t>(P, points, si_type, o, 1, stream, sms);
      break;
    case at::kHalf:
      launch<uint16_t>(P, points, si_type, o, 0x3C00, stream, sms);
      break;
    case at::kBFloat16:
      launch<uint16_t>(P, points, si_type, o, 0x3F80, stream, sms);
      break;
    case at::kFloat:
      launch<uint32_t>(P, points, si_type, o, 0x3F800000u, stream, sms);
      break;
    default:
      TORCH_CHECK(false, "dtype ", dtype, " is not supported");  // check_inputs refused it
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) {
  m.impl("voxel_scatter", &voxel_scatter_cuda);
}

}  // namespace priormotion
