// SPDX-License-Identifier: Apache-2.0
// The CUDA per-point binning that voxel_scatter (dense grid) and voxel_cells (per-point cell
// offsets) share: one grid-stride pass over all points with the sweep's pose applied in-kernel.
// Bit-exact with the CPU kernels (cpu/voxel_binning.h): every float64 product and sum is rounded
// (no FMA contraction, hence the __dmul_rn/__dadd_rn spelling), the division is IEEE (__ddiv_rn),
// and the crop is in float32. No host synchronisation and no host->device copies (the sweep table
// travels in the kernel's parameters), so it can be captured in a CUDA graph.
//
// A Sink is a small struct passed by value with __device__ put(row, t, c) (c: the point's offset
// within sweep t's grid, or -1 when dropped) and drop(row) (its sweep_index is out of range); row
// is the point's index in the concatenation of all points of the call.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/cuda/CUDAException.h>
#include <c10/util/ArrayRef.h>

#include <algorithm>
#include <optional>
#include <type_traits>

#include "ops/voxel_scatter/voxel_scatter.h"

namespace priormotion::voxel_binning_cuda {

// Up to kMaxSegments sweeps per launch (larger lists take several launches); 5 in practice.
constexpr int kMaxSegments = 16;

struct Segment {
  const float* base;
  int64_t n, s0, s1;  // rows, row stride, column stride (elements)
  int64_t first;      // first row's index in the launch's concatenation
  int64_t sweep;      // sweep of every row (list form)
};

struct Params {
  Segment seg[kMaxSegments];
  int num_segments;
  int64_t total;                 // rows over all segments of this launch
  int64_t row0;                  // the launch's first row in the whole call's concatenation
  float lo32[3], hi32[3];
  double v[3], off[3], dim[3];
  int64_t out_st, out_s[3];
  int64_t num_sweeps;
  const double* tf;              // (T, 4, 4) contiguous, or nullptr
  const void* sweep_index;       // (N,) int32/int64 for the indexed form, else nullptr
  int64_t si_stride;
};

template <typename SI>
__device__ __forceinline__ int64_t sweep_of(const Params& P, const Segment& s, int64_t i) {
  if constexpr (std::is_void_v<SI>) {
    return s.sweep;
  } else {
    const int64_t t = static_cast<int64_t>(static_cast<const SI*>(P.sweep_index)[i * P.si_stride]);
    return t >= 0 && t < P.num_sweeps ? t : -1;
  }
}

__device__ __forceinline__ float affine_row(const double* m, double x, double y, double z) {
  // ((m0 x + m1 y) + m2 z) + m3, each operation rounded: the CPU kernel's order.
  return __double2float_rn(
      __dadd_rn(__dadd_rn(__dadd_rn(__dmul_rn(m[0], x), __dmul_rn(m[1], y)), __dmul_rn(m[2], z)),
                m[3]));
}

// SI: void (list form), int32_t or int64_t (indexed form).
template <typename SI, typename Sink>
__global__ void bin_kernel(const Params P, Sink sink) {
  for (int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; i < P.total;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    int k = 0;
    while (k + 1 < P.num_segments && P.seg[k + 1].first <= i) ++k;  // <= 16 segments: linear scan
    const Segment& s = P.seg[k];
    const int64_t row = i - s.first;
    const int64_t t = sweep_of<SI>(P, s, row);
    if (t < 0) {
      sink.drop(P.row0 + i);
      continue;
    }
    const float* r = s.base + row * s.s0;
    float x = r[0], y = r[s.s1], z = r[2 * s.s1];
    if (P.tf != nullptr) {
      const double* m = P.tf + 16 * t;
      const double xd = x, yd = y, zd = z;
      x = affine_row(m, xd, yd, zd);
      y = affine_row(m + 4, xd, yd, zd);
      z = affine_row(m + 8, xd, yd, zd);
    }
    int64_t c = -1;
    // Strict float32 crop: NaN fails every compare, +-Inf fails against finite extents.
    if (x > P.lo32[0] && x < P.hi32[0] && y > P.lo32[1] && y < P.hi32[1] && z > P.lo32[2] &&
        z < P.hi32[2]) {
      const double ix = floor(__ddiv_rn(static_cast<double>(x), P.v[0])) - P.off[0];
      const double iy = floor(__ddiv_rn(static_cast<double>(y), P.v[1])) - P.off[1];
      const double iz = floor(__ddiv_rn(static_cast<double>(z), P.v[2])) - P.off[2];
      if (ix >= 0 && ix < P.dim[0] && iy >= 0 && iy < P.dim[1] && iz >= 0 && iz < P.dim[2])
        c = static_cast<int64_t>(ix) * P.out_s[0] + static_cast<int64_t>(iy) * P.out_s[1] +
            static_cast<int64_t>(iz) * P.out_s[2];
    }
    sink.put(P.row0 + i, t, c);
  }
}

// The Params of a checked grid, pose table (a contiguous (T, 4, 4) float64 device tensor, kept
// alive by the caller) and sweep_index; the segments are filled by launch_bins.
inline Params params_of(const voxel_scatter_detail::Grid& g, const at::Tensor& tf,
                        const std::optional<at::Tensor>& sweep_index) {
  Params P{};
  for (int i = 0; i < 3; ++i) {
    P.lo32[i] = g.lo32[i];
    P.hi32[i] = g.hi32[i];
    P.v[i] = g.v[i];
    P.off[i] = g.off[i];
    P.dim[i] = static_cast<double>(g.dim[i]);
    P.out_s[i] = g.out_stride[i];
  }
  P.out_st = g.out_stride_t;
  P.num_sweeps = g.num_sweeps;
  if (tf.defined()) P.tf = tf.const_data_ptr<double>();
  if (sweep_index.has_value()) {
    P.sweep_index = sweep_index->const_data_ptr();
    P.si_stride = sweep_index->stride(0);
  }
  return P;
}

// Bins every point of `points` into `sink`, kMaxSegments segments a launch, on `stream`.
template <typename Sink>
void launch_bins(Params& P, at::TensorList points, at::ScalarType si_type, const Sink& sink,
                 cudaStream_t stream, int sms) {
  constexpr int kThreads = 256;
  int64_t row0 = 0;
  // Segments are launched kMaxSegments at a time; the indexed form is a single segment.
  for (size_t first = 0; first < points.size(); first += kMaxSegments) {
    const size_t count = std::min<size_t>(kMaxSegments, points.size() - first);
    P.num_segments = static_cast<int>(count);
    P.total = 0;
    P.row0 = row0;
    for (size_t j = 0; j < count; ++j) {
      const auto& p = points[first + j];
      P.seg[j] = {p.const_data_ptr<float>(), p.size(0), p.stride(0), p.stride(1), P.total,
                  static_cast<int64_t>(first + j)};
      P.total += p.size(0);
    }
    row0 += P.total;
    if (P.total == 0) continue;
    const int blocks = static_cast<int>(
        std::min<int64_t>((P.total + kThreads - 1) / kThreads, static_cast<int64_t>(sms) * 16));
    if (P.sweep_index == nullptr)
      bin_kernel<void><<<blocks, kThreads, 0, stream>>>(P, sink);
    else if (si_type == at::kInt)
      bin_kernel<int32_t><<<blocks, kThreads, 0, stream>>>(P, sink);
    else
      bin_kernel<int64_t><<<blocks, kThreads, 0, stream>>>(P, sink);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
}

}  // namespace priormotion::voxel_binning_cuda
