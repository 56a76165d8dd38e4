// SPDX-License-Identifier: Apache-2.0
// conv3x3_winograd's vector kernels (conv3x3_winograd_kernel.cpp explains the blocking), included
// by it once per vector width with these defined (it undefines them):
//   PM_WG_ISA     the width's struct (common/winograd_isa.h: Avx512 or Avx2)
//   PM_WG_TARGET  its target attribute; PM_WG_INLINE the same, always inlined
//   PM_WG_NS      the namespace the kernels land in (conv_with<F4> is the entry)
// The transforms and GEMMs are common/winograd_core.inc, included below.
namespace PM_WG_NS {
using Isa = PM_WG_ISA;
using V = Isa::V;
constexpr int kL = Isa::kLanes;
constexpr int kNV = Isa::kNV;
#include "common/winograd_core.inc"

// The output transform of one tile (top-left output pixel (b, oy, ox)) for the output channels
// [n0, n0 + W) (m: the tile's row of the block's M, W floats a frequency row) with the epilogue
// out = act(y + bias + add) for the pixels inside the image. Returns whether any of the
// transform's outputs (all m^2 pixels, inside the image or not) is not finite: the pass's one
// check for inf/NaN inputs or overflow (an inf/NaN input always makes some of them non-finite).
template <typename S, bool kBias, bool kAdd, bool kRelu>
PM_WG_TARGET bool output_tile(const ConvArgs& a, const winograd::Geometry& g, const float* m,
                              int64_t mstride, int64_t n0, int64_t W, int64_t b, int64_t oy,
                              int64_t ox) {
  constexpr int kA = S::kA, kM = S::kM;
  const int64_t N = a.cout;
  const int rows = static_cast<int>(std::min<int64_t>(kM, g.H - oy));
  const int cols = static_cast<int>(std::min<int64_t>(kM, g.W - ox));
  alignas(64) float t[kA][kM][kL];  // t[i] = (m A) row i
  unsigned bad = 0;
  for (int64_t j = 0; j < W; j += kL) {
    const int64_t c = n0 + j;
    rows_times_a<S>(m + j, mstride, t);
    const V bias = kBias ? Isa::loadu(a.bias + c) : Isa::zero();
    for (int jj = 0; jj < kM; ++jj) {
      V y[kM];
      column_at<S>(t, jj, y);
      for (int ii = 0; ii < kM; ++ii) bad |= Isa::non_finite(y[ii]);
      if (jj >= cols) continue;
      for (int ii = 0; ii < rows; ++ii) {
        const int64_t p = (b * g.H + oy + ii) * g.W + ox + jj;
        V v = kBias ? Isa::add(y[ii], bias) : y[ii];
        if constexpr (kAdd) v = Isa::add(v, Isa::loadu(a.add + p * N + c));
        if constexpr (kRelu) v = Isa::relu(v);
        Isa::storeu(a.out + p * N + c, v);
      }
    }
  }
  return bad != 0;
}

// Every work item (a block of a.tiles_per_block tiles x a panel of a.panel output channels): the
// block's input transforms into V (skipped when this thread's previous item had the same block),
// the kF GEMMs of the panel into M, the output transforms with the epilogue. Items are handed out
// one at a time from a shared counter (a thread that loses its core on a shared host then delays
// only the item it holds).
template <typename S, bool kBias, bool kAdd, bool kRelu>
bool conv_pass(const ConvArgs& a, const winograd::Geometry& g) {
  constexpr int kM = S::kM, kF = S::kF;
  const int64_t K = a.cin, N = a.cout, T = a.tiles_per_block, P = a.panel;
  const int64_t panels = (N + P - 1) / P;
  // +16 floats: the kF slices of a block are then not 4 KiB apart (L1 set conflicts on the stores).
  const int64_t vstride = T * K + 16, mstride = T * P + 16;
  const int64_t blocks = (g.tiles + T - 1) / T, items = blocks * panels;
  std::atomic<bool> bad{false};
  std::atomic<int64_t> next{0};
  const int64_t workers = std::min<int64_t>(at::get_num_threads(), items);
  at::parallel_for(0, workers, 1, [&](int64_t, int64_t) {
    float* Vb = winograd::thread_scratch(static_cast<size_t>(kF * (vstride + mstride)));
    float* M = Vb + kF * vstride;
    bool local_bad = false;
    int64_t have = -1;  // the block whose transforms V holds
    for (int64_t item; (item = next.fetch_add(1, std::memory_order_relaxed)) < items;) {
      const int64_t blk = item / panels, n0 = item % panels * P, W = std::min<int64_t>(P, N - n0);
      const int64_t t0 = blk * T, nt = std::min<int64_t>(T, g.tiles - t0);
      if (blk != have) {
        for (int64_t s = 0; s < nt; ++s) {
          const int64_t t = t0 + s, tx = t % g.tiles_x, ty = (t / g.tiles_x) % g.tiles_y,
                        b = t / (g.tiles_x * g.tiles_y);
          input_tile<S>(a.x + b * g.H * g.W * K, g, K, ty * kM - 1, tx * kM - 1, Vb + s * K,
                        vstride);
        }
        have = blk;
      }
      block_gemm_cols<S>(Vb, vstride, a.u, N, n0, W, M, mstride, W, nt, K);
      for (int64_t s = 0; s < nt; ++s) {
        const int64_t t = t0 + s, tx = t % g.tiles_x, ty = (t / g.tiles_x) % g.tiles_y,
                      b = t / (g.tiles_x * g.tiles_y);
        local_bad |= output_tile<S, kBias, kAdd, kRelu>(a, g, M + s * W, mstride, n0, W, b,
                                                        ty * kM, tx * kM);
      }
    }
    if (local_bad) bad.store(true, std::memory_order_relaxed);
  });
  return !bad.load();
}

template <typename S>
bool conv_with(const ConvArgs& a) {
  const winograd::Geometry g = winograd::geometry(a.batch, a.height, a.width, S::kM);
  if (g.tiles == 0) return true;
  const bool bias = a.bias != nullptr, add = a.add != nullptr;
  // The epilogue's 8 forms, each compiled without branches in its inner loop.
  if (bias) {
    if (add) return a.relu ? conv_pass<S, true, true, true>(a, g) : conv_pass<S, true, true, false>(a, g);
    return a.relu ? conv_pass<S, true, false, true>(a, g) : conv_pass<S, true, false, false>(a, g);
  }
  if (add) return a.relu ? conv_pass<S, false, true, true>(a, g) : conv_pass<S, false, true, false>(a, g);
  return a.relu ? conv_pass<S, false, false, true>(a, g) : conv_pass<S, false, false, false>(a, g);
}
}  // namespace PM_WG_NS

#undef PM_WG_ISA
#undef PM_WG_TARGET
#undef PM_WG_INLINE
#undef PM_WG_NS
