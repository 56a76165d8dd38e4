// SPDX-License-Identifier: Apache-2.0
// CPU kernel of voxel_cells: voxel_scatter's binning pass (voxel_binning.h, the same arithmetic bit
// for bit) writing each point's cell offset, or -1, instead of marking a grid. Every task writes
// only its own rows: no atomics, no zero-fill.
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cstdint>

#include "ops/voxel_cells/voxel_cells.h"
#include "ops/voxel_scatter/cpu/voxel_binning.h"

namespace priormotion {
namespace {

// voxel_binning's sink for per-point offsets of type I (int32_t or int64_t).
template <typename I>
struct CellSink {
  static constexpr int kShift = 0;  // offsets, not addresses
  static constexpr bool kCells32 = sizeof(I) == 4;  // voxel_binning: put4_32
  I* out;
  int64_t out_st;

  int64_t base(int64_t t) const { return t * out_st; }
  void put(int64_t row, int64_t t, int64_t c) {
    out[row] = c >= 0 ? static_cast<I>(t * out_st + c) : I{-1};
  }
  void drop(int64_t row) { out[row] = I{-1}; }
#ifdef PRIORMOTION_VB_AVX2
  __attribute__((target("avx2"), always_inline)) void put4_32(int64_t row, __m128i at, __m128 ok) {
    _mm_storeu_si128(reinterpret_cast<__m128i*>(out + row),
                     _mm_castps_si128(_mm_blendv_ps(_mm_castsi128_ps(_mm_set1_epi32(-1)),
                                                    _mm_castsi128_ps(at), ok)));
  }
  __attribute__((target("avx2"), always_inline)) void put4(int64_t row, __m256i at, __m256d ok) {
    const __m256i v = _mm256_castpd_si256(_mm256_blendv_pd(
        _mm256_castsi256_pd(_mm256_set1_epi64x(-1)), _mm256_castsi256_pd(at), ok));
    if constexpr (sizeof(I) == 8) {
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(out + row), v);
    } else {  // the low halves of the 4 lanes (check_inputs: every offset fits int32)
      const __m256i lo = _mm256_permutevar8x32_epi32(v, _mm256_setr_epi32(0, 2, 4, 6, 0, 2, 4, 6));
      _mm_storeu_si128(reinterpret_cast<__m128i*>(out + row), _mm256_castsi256_si128(lo));
    }
  }
#endif
};

at::Tensor voxel_cells_cpu(at::TensorList points, const std::optional<at::Tensor>& sweep_index,
                           int64_t num_sweeps, const std::optional<at::Tensor>& transforms,
                           at::ArrayRef<double> voxel_size, at::ArrayRef<double> extents,
                           at::ScalarType dtype, c10::string_view layout) {
  const auto g = voxel_cells_detail::check_inputs(points, sweep_index, num_sweeps, transforms,
                                                  voxel_size, extents, dtype, layout);
  TORCH_CHECK(points[0].device().is_cpu(), "points must be CPU tensors here, got ",
              describe(points[0]));
  auto out = at::empty({g.num_points}, points[0].options().dtype(dtype));
  voxel_cells_detail::cells_cpu(g, points, sweep_index, transforms, dtype, out.mutable_data_ptr());
  return out;
}

}  // namespace

void voxel_cells_detail::cells_cpu(const voxel_scatter_detail::Grid& g, at::TensorList points,
                                   const std::optional<at::Tensor>& sweep_index,
                                   const std::optional<at::Tensor>& transforms,
                                   at::ScalarType dtype, void* out) {
  if (g.num_points == 0) return;
  const auto in = voxel_binning::prepare(g, points, sweep_index, transforms);
  if (dtype == at::kInt)
    voxel_binning::bin_all(in.P, in.segs, in.total, in.si,
                           CellSink<int32_t>{static_cast<int32_t*>(out), in.P.out_st});
  else
    voxel_binning::bin_all(in.P, in.segs, in.total, in.si,
                           CellSink<int64_t>{static_cast<int64_t*>(out), in.P.out_st});
}

TORCH_LIBRARY_IMPL(priormotion, CPU, m) {
  m.impl("voxel_cells", &voxel_cells_cpu);
}

}  // namespace priormotion
