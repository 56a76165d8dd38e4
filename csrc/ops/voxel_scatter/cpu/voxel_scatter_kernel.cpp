// SPDX-License-Identifier: Apache-2.0
// CPU kernel of voxel_scatter: a parallel zero-fill of the dense grid, then voxel_binning.h's one
// parallel pass over all points (optional float64 pose -> float32, float32 crop, float64
// floor(p / v)), each kept point storing 1 (a relaxed store).
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cstdint>
#include <cstring>

#include "ops/voxel_scatter/cpu/voxel_binning.h"

namespace priormotion {
namespace {

using voxel_scatter_detail::Grid;

// NB: many points may hit one cell, and all store the same constant. A relaxed atomic store makes
// that race defined, and compiles to the plain store it would have been.
template <typename U>
inline void mark(U* out, int64_t offset, U one) {
  __atomic_store_n(out + offset, one, __ATOMIC_RELAXED);
}

// voxel_binning's sink for a dense grid of U (the output dtype's bit pattern): a kept point stores
// `one` at its cell's address.
template <typename U>
struct GridSink {
  static constexpr int kShift = sizeof(U) == 1 ? 0 : sizeof(U) == 2 ? 1 : 2;  // cell -> bytes
  U* out;
  int64_t out_st;
  U one;
  // NB: the AVX2 path's dropped lanes store into `scratch` (this task's own copy of the sink, so it
  // races with nothing): four stores and a blend per step instead of data-dependent branches, ~20%
  // faster on real sweeps.
  U scratch = 0;

  int64_t base(int64_t t) const {
    return static_cast<int64_t>(reinterpret_cast<uintptr_t>(out + t * out_st));
  }
  void put(int64_t, int64_t t, int64_t c) {
    if (c >= 0) mark(out, t * out_st + c, one);
  }
  void drop(int64_t) {}
#ifdef PRIORMOTION_VB_AVX2
  __attribute__((target("avx2"), always_inline)) void put4(int64_t, __m256i at, __m256d ok) {
    const __m256i scratch_at =
        _mm256_set1_epi64x(static_cast<int64_t>(reinterpret_cast<uintptr_t>(&scratch)));
    alignas(32) uintptr_t a[4];
    _mm256_store_si256(reinterpret_cast<__m256i*>(a),
                       _mm256_castpd_si256(_mm256_blendv_pd(_mm256_castsi256_pd(scratch_at),
                                                            _mm256_castsi256_pd(at), ok)));
    const U v = one;  // a register: the byte stores below may alias *this, not a local
    for (int k = 0; k < 4; ++k) mark(reinterpret_cast<U*>(a[k]), 0, v);
  }
#endif
};

// 512 KiB per memset task: large enough that the fork/join cost is noise.
constexpr int64_t kFillGrain = 512 * 1024;

template <typename U>
void scatter_all(const voxel_binning::Prepared& in, void* out, U one) {
  voxel_binning::bin_all(in.P, in.segs, in.total, in.si,
                         GridSink<U>{static_cast<U*>(out), in.P.out_st, one});
}

// points: T x (N_t, >=3) float32 or 1 x (N, >=3) with sweep_index (N,); transforms (T, 4, 4) f64
// -> (T, X, Y, Z) ("bev") or (T, Z, X, Y) ("frames") occupancy of `dtype`, 1 where a point falls.
at::Tensor voxel_scatter_cpu(at::TensorList points, const std::optional<at::Tensor>& sweep_index,
                             int64_t num_sweeps, const std::optional<at::Tensor>& transforms,
                             at::ArrayRef<double> voxel_size, at::ArrayRef<double> extents,
                             at::ScalarType dtype, c10::string_view layout) {
  const Grid g = voxel_scatter_detail::check_inputs(points, sweep_index, num_sweeps, transforms,
                                                    voxel_size, extents, dtype, layout);
  TORCH_CHECK(points[0].device().is_cpu(), "points must be CPU tensors here, got ",
              describe(points[0]));
  auto out = at::empty(voxel_scatter_detail::output_shape(g), points[0].options().dtype(dtype));
  // The grid is fresh: it is cleared in full, in parallel (as fast as at::zeros, measured: 4.26 MB
  // in ~0.16 ms on one core, ~0.1 ms on two).
  char* bytes = static_cast<char*>(out.mutable_data_ptr());
  at::parallel_for(0, static_cast<int64_t>(out.nbytes()), kFillGrain,
                   [&](int64_t b, int64_t e) { std::memset(bytes + b, 0, e - b); });
  if (g.num_points == 0) return out;

  const auto in = voxel_binning::prepare(g, points, sweep_index, transforms);

  // The stored value is the bit pattern of 1 in the output dtype.
  switch (dtype) {
    case at::kByte:
    case at::kBool:
      scatter_all<uint8_t>(in, bytes, 1);
      break;
    case at::kHalf:
      scatter_all<uint16_t>(in, bytes, 0x3C00);
      break;
    case at::kBFloat16:
      scatter_all<uint16_t>(in, bytes, 0x3F80);
      break;
    case at::kFloat:
      scatter_all<uint32_t>(in, bytes, 0x3F800000u);
      break;
    default:
      TORCH_CHECK(false, "dtype ", dtype, " is not supported");  // check_inputs refused it
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) {
  m.impl("voxel_scatter", &voxel_scatter_cpu);
}

}  // namespace priormotion
