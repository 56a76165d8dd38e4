// SPDX-License-Identifier: Apache-2.0
// The fp32 SGRU step with Winograd convolutions, fused with the z terms and the gate math.
//
// Why: in fp32 the two direct 3x3 convolutions of a step (906 MFLOP at the design shape) already run
// near the FMA peak of the 2 cores in oneDNN, so only fewer multiplies make the step faster.
// F(m x m, 3x3) computes an m x m output tile of a 3x3 correlation from an a x a input tile d
// (a = m + 2) with a^2 products per (input, output channel) pair instead of 9 m^2:
//   Y = A^T [ (G g G^T) (.) (B^T d B) ] A                          (.) elementwise over the a^2 f
// and summing over input channels k turns the a^2 elementwise products into a^2 independent GEMMs
// (tiles x k) . (k x out channels). F(4x4, 3x3) (the default): 36 products for 16 outputs, 4x fewer
// multiplies than direct; F(2x2, 3x3): 16 for 4, 2.25x fewer.
// The matrices are the Toom-Cook construction, derived here from the math: for the linear
// convolution of a 3-tap filter u with an m-tap signal v at points a_j (and infinity),
// E_u[j][k] = a_j^k / prod_{l != j}(a_j - a_l), E_v[j][i] = a_j^i (the infinity row picks the top
// coefficient), C[:, j] = coefficients of prod_{l != j}(x - a_l) (C[:, inf] = of prod_l (x - a_l));
// correlation is its transpose: A^T = E_v^T, G = E_u, B^T = C^T. F(2x2): points 0, 1, -1;
// F(4x4): 0, 1, -1, 1/2, -2. The pair (1/2, -2) instead of the common (2, -2) keeps the magnitudes
// of B^T and A^T small: in an fp32 model of the algorithm at the design shape with model-like
// weights, the gate convolution's error was 2.9e-6 with these points against 7.2e-6 with (2, -2)
// (direct fp32: 3.7e-7), a whole step's 0.9e-6 against 2.4e-6. The measured errors of this kernel
// are in tests/test_sgru_step.py (F(4x4): 7e-7 a step on model-like inputs; F(2x2) ~ direct).
//
// Blocking: tiles (b, ty, tx) in row-major order, kTiles per block (16 for F(4x4): one tile row of
// a 64 x 64 map; 24 for F(2x2)). Per block, on one thread:
//   1. input transform: V[f][t][k] (36 x 16 x hid floats for F(4x4), 147 KB at hid 64)
//   2. for each f: M[f] (tiles x Cout) = V[f] (tiles x hid) . U[f] (hid x Cout), U the weights
//      transformed once and cached by the caller; U[f] (32 KB for the gate at hid 64) stays in L1
//      across the block's row blocks, all of U (1.2 MB gate, 0.6 MB candidate for F(4x4)) in L2
//   3. output transform of each tile, fused with the epilogue: + z, then
//        gate pass:      u = sigmoid(G_u) -> u buffer, rh = sigmoid(G_r) * h -> rh buffer
//        candidate pass: h' = h + u * (act(C) - h) -> out
// so V and M (147 + 295 KB) never leave L2 and G/C never exist as whole maps. The candidate pass
// needs rh of the neighbouring tiles (3x3 halo), so the step is two passes over the blocks
// (at::parallel_for each, a join between): rh and u (1 MB each at the design shape) stay in L2/L3.
// GEMM: a register-blocked AVX-512 micro-kernel, 6 tiles x 64 output channels (24 accumulators),
// the V values broadcast from memory, U rows loaded once per k; it runs near the FMA peak (about
// the rate of oneDNN's direct convolution), so the 4x fewer multiplies are ~4x less GEMM time.
// Where the time goes (F(4x4), design shape, one thread, perf): the GEMMs ~65 %, the output
// transforms with the gate math ~25 %, the input transforms ~8 %.
//
// Non-finite values: the transforms mix all inputs of a tile, so one inf or NaN would reach the
// whole tile (inf - inf = NaN) instead of its 3x3 neighbourhood. The output transforms check
// what they produce (a non-finite input always makes some of it non-finite); on any non-finite
// value step() returns false and the caller recomputes the step with the direct convolutions, so inf/NaN
// propagate exactly as in the reference. (Non-finite transformed weights are refused up front.)
#include "ops/sgru_step/cpu/winograd_f32.h"

#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <utility>
#include <vector>

#if defined(__x86_64__)
#include "ops/sgru_step/cpu/sgru_math_avx512.h"
#endif

namespace priormotion::sgru_winograd {
namespace {

// The two tile sizes (winograd_f32.h: Tile). Toom-Cook at the points listed (header comment); the
// entries of B^T and A^T are exact in fp32, G is applied in float64 once per weight tensor.
// kTiles: tiles per block, so that a block's V and M stay in L2 (about 150 + 300 KB at hid 64).
struct F4 {  // F(4x4, 3x3): 0, 1, -1, 1/2, -2, inf
  static constexpr int kM = 4, kA = 6, kF = 36, kTiles = 16;
  static constexpr float BT[6][6] = {{1, -1.5f, -2, 1.5f, 1, 0}, {0, -1, 0.5f, 2.5f, 1, 0},
                                     {0, 1, -2.5f, 0.5f, 1, 0},  {0, -2, -1, 2, 1, 0},
                                     {0, 0.5f, -1, -0.5f, 1, 0}, {0, 1, -1.5f, -2, 1.5f, 1}};
  static constexpr double G[6][3] = {{1, 0, 0},
                                     {1.0 / 3, 1.0 / 3, 1.0 / 3},
                                     {-1.0 / 3, 1.0 / 3, -1.0 / 3},
                                     {-16.0 / 15, -8.0 / 15, -4.0 / 15},
                                     {1.0 / 15, -2.0 / 15, 4.0 / 15},
                                     {0, 0, 1}};
  static constexpr float AT[4][6] = {{1, 1, 1, 1, 1, 0},
                                     {0, 1, -1, 0.5f, -2, 0},
                                     {0, 1, 1, 0.25f, 4, 0},
                                     {0, 1, -1, 0.125f, -8, 1}};
};
struct F2 {  // F(2x2, 3x3): 0, 1, -1, inf (row 0 of B^T and G negated, which cancels)
  static constexpr int kM = 2, kA = 4, kF = 16, kTiles = 24;
  static constexpr float BT[4][4] = {{1, 0, -1, 0}, {0, 1, 1, 0}, {0, -1, 1, 0}, {0, -1, 0, 1}};
  static constexpr double G[4][3] = {{1, 0, 0}, {0.5, 0.5, 0.5}, {0.5, -0.5, 0.5}, {0, 0, 1}};
  static constexpr float AT[2][4] = {{1, 1, 1, 0}, {0, 1, -1, 1}};
};

template <typename S>
at::Tensor transform_weight_with(const at::Tensor& w, int64_t c0, int64_t c1) {
  constexpr int kA = S::kA;
  const int64_t N = w.size(0), K = c1 - c0;
  const at::Tensor wd = w.slice(1, c0, c1).to(at::kDouble).contiguous();  // (N, K, 3, 3)
  at::Tensor u = at::empty({S::kF, K, N}, w.options().dtype(at::kFloat));
  const double* g = wd.const_data_ptr<double>();
  float* up = u.mutable_data_ptr<float>();
  bool finite = true;
  for (int64_t n = 0; n < N; ++n) {
    for (int64_t k = 0; k < K; ++k) {
      const double* gw = g + (n * K + k) * 9;
      double gg[kA][3];  // G g
      for (int i = 0; i < kA; ++i)
        for (int b = 0; b < 3; ++b)
          gg[i][b] = S::G[i][0] * gw[b] + S::G[i][1] * gw[3 + b] + S::G[i][2] * gw[6 + b];
      for (int i = 0; i < kA; ++i) {
        for (int j = 0; j < kA; ++j) {
          const float v = static_cast<float>(gg[i][0] * S::G[j][0] + gg[i][1] * S::G[j][1] +
                                             gg[i][2] * S::G[j][2]);
          finite = finite && std::isfinite(v);
          up[((i * kA + j) * K + k) * N + n] = v;
        }
      }
    }
  }
  return finite ? u : at::Tensor();
}

}  // namespace

at::Tensor transform_weight(const at::Tensor& w, int64_t c0, int64_t c1, Tile tile) {
  return tile == Tile::k4 ? transform_weight_with<F4>(w, c0, c1)
                          : transform_weight_with<F2>(w, c0, c1);
}

#if !defined(__x86_64__)
bool step(const StepArgs&) { return false; }
#else

namespace {
using sgru_step_detail::Candidate;
using namespace sgru_avx512;
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

constexpr int kRows = 6;  // micro-kernel rows (tiles) x 4 vectors of output channels

// y = sum_l M[R][l] x[l] with the coefficients known at compile time: zeros skipped, +-1 as add /
// sub, the first term a multiply (or a copy), the others FMAs.
template <const auto& Mat, int kCols, int R, int L = 0, bool kStarted = false>
PM_AVX512_INLINE __m512 comb(const __m512* x, __m512 acc) {
  if constexpr (L == kCols) {
    if constexpr (kStarted) return acc;
    return _mm512_setzero_ps();
  } else {
    constexpr float c = Mat[R][L];
    if constexpr (c == 0.0f) {
      return comb<Mat, kCols, R, L + 1, kStarted>(x, acc);
    } else if constexpr (!kStarted) {
      if constexpr (c == 1.0f) return comb<Mat, kCols, R, L + 1, true>(x, x[L]);
      return comb<Mat, kCols, R, L + 1, true>(x, _mm512_mul_ps(_mm512_set1_ps(c), x[L]));
    } else if constexpr (c == 1.0f) {
      return comb<Mat, kCols, R, L + 1, true>(x, _mm512_add_ps(acc, x[L]));
    } else if constexpr (c == -1.0f) {
      return comb<Mat, kCols, R, L + 1, true>(x, _mm512_sub_ps(acc, x[L]));
    } else {
      return comb<Mat, kCols, R, L + 1, true>(x, _mm512_fmadd_ps(_mm512_set1_ps(c), x[L], acc));
    }
  }
}

// y[R] = sum_l Mat[R][l] x[l] for every row R of Mat.
template <const auto& Mat, int kCols, int... R>
PM_AVX512_INLINE void apply(const __m512* x, __m512* y, std::integer_sequence<int, R...>) {
  ((y[R] = comb<Mat, kCols, R>(x, _mm512_setzero_ps())), ...);
}
template <const auto& Mat, int kRowsOf, int kCols>
PM_AVX512_INLINE void apply(const __m512* x, __m512* y) {
  apply<Mat, kCols>(x, y, std::make_integer_sequence<int, kRowsOf>{});
}

// inf, -inf, quiet or signalling NaN.
PM_AVX512_INLINE __mmask16 non_finite(__m512 v) { return _mm512_fpclass_ps_mask(v, 0x99); }

struct Geometry {
  int64_t H, W, tiles_y, tiles_x, tiles;
};

// V[f * vstride + k] (k in [0, K)) = (B^T d B)[f] of the kA x kA input tile whose top-left pixel
// is (y0, x0) of image img (H x W x K, dense NHWC), zeros outside the image. The intermediate d B
// goes through a small stack buffer: its kA^2 vectors do not fit the 32 registers, and explicit
// stores are cheaper than the compiler's spills. No non-finite check here: an inf/NaN input makes
// V, hence M, non-finite for every output channel (inf * 0 and inf - inf are NaN, every input of a
// tile has a nonzero coefficient in some f and every f in some output), which output_part sees.
template <typename S>
PM_AVX512 void input_tile(const float* img, const Geometry& g, int64_t K, int64_t y0, int64_t x0,
                          float* v, int64_t vstride) {
  constexpr int kA = S::kA;
  alignas(64) float t[kA][kA][16];  // t[i] = (d B) row i, 16 channels
  bool col_ok[kA];
  for (int j = 0; j < kA; ++j) col_ok[j] = x0 + j >= 0 && x0 + j < g.W;
  for (int64_t kk = 0; kk < K; kk += 16) {
    for (int i = 0; i < kA; ++i) {
      __m512 d[kA], o[kA];
      const int64_t y = y0 + i;
      const bool row_ok = y >= 0 && y < g.H;
      const float* row = img + (y * g.W + x0) * K + kk;
      for (int j = 0; j < kA; ++j) {
        d[j] = row_ok && col_ok[j] ? _mm512_loadu_ps(row + j * K) : _mm512_setzero_ps();
      }
      apply<S::BT, kA, kA>(d, o);
      for (int j = 0; j < kA; ++j) _mm512_store_ps(t[i][j], o[j]);
    }
    for (int j = 0; j < kA; ++j) {
      __m512 col[kA], o[kA];
      for (int i = 0; i < kA; ++i) col[i] = _mm512_load_ps(t[i][j]);
      apply<S::BT, kA, kA>(col, o);
      for (int i = 0; i < kA; ++i) _mm512_storeu_ps(v + (i * kA + j) * vstride + kk, o[i]);
    }
  }
}

// C (R x 16 NV) = A (R x K, row stride lda) . B (K x 16 NV, row stride ldb).
template <int R, int NV>
PM_AVX512 void gemm_kernel(const float* __restrict a, int64_t lda, const float* __restrict b,
                           int64_t ldb, float* __restrict c, int64_t ldc, int64_t K) {
  __m512 acc[R][NV];
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_setzero_ps();
#pragma GCC unroll 2
  for (int64_t k = 0; k < K; ++k) {
    __m512 bv[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) bv[v] = _mm512_loadu_ps(b + k * ldb + 16 * v);
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) {
      const __m512 av = _mm512_set1_ps(a[r * lda + k]);
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(av, bv[v], acc[r][v]);
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) _mm512_storeu_ps(c + r * ldc + 16 * v, acc[r][v]);
}

using GemmFn = void (*)(const float*, int64_t, const float*, int64_t, float*, int64_t, int64_t);

template <int R, int... V>
constexpr std::array<GemmFn, sizeof...(V)> gemm_row(std::integer_sequence<int, V...>) {
  return {&gemm_kernel<R, V + 1>...};
}
template <int... R>
constexpr std::array<std::array<GemmFn, 4>, sizeof...(R)> gemm_table(
    std::integer_sequence<int, R...>) {
  return {gemm_row<R + 1>(std::make_integer_sequence<int, 4>{})...};
}
// kGemm[R - 1][NV - 1]
constexpr auto kGemm = gemm_table(std::make_integer_sequence<int, kRows>{});

// M[f] (nt x N) = V[f] (nt x K) . U[f] (K x N) for the 36 f of a block.
template <typename S>
void block_gemm(const float* V, int64_t vstride, const float* U, float* M, int64_t mstride,
                int64_t nt, int64_t K, int64_t N) {
  for (int f = 0; f < S::kF; ++f) {
    const float* a = V + f * vstride;
    const float* b = U + f * K * N;
    float* c = M + f * mstride;
    for (int64_t n0 = 0; n0 < N; n0 += 64) {
      const int64_t nv = std::min<int64_t>(4, (N - n0) / 16);
      for (int64_t r0 = 0; r0 < nt; r0 += kRows) {
        const int64_t r = std::min<int64_t>(kRows, nt - r0);
        kGemm[r - 1][nv - 1](a + r0 * K, K, b + n0, N, c + r0 * N + n0, N, K);
      }
    }
  }
}

// Output transforms and epilogue of one tile (top-left output pixel (b, oy, ox)), output channels
// [c0, c1). y = A^T m A from m[f] = M[f * mstride] per 16 channels (m A through a stack buffer, as
// in input_tile), then per valid pixel with G or C = z + y:
//   kPart 0 (gate, channels [0, hid)):      u = sigmoid(G) -> a.u
//   kPart 1 (gate, channels [hid, 2 hid)):  rh = sigmoid(G) h -> a.rh
//   kPart 2 (candidate, [0, hid)):           out = h + u (act(C) - h)
// Returns whether any of the transform's outputs (all m^2 pixels, inside the image or not) is not
// finite: the one check of the pass for inf/NaN inputs, weights or overflow (see input_tile).
template <typename S, int kPart, Candidate kAct>
PM_AVX512 bool output_part(const StepArgs& a, const Geometry& g, const float* m, int64_t mstride,
                           int64_t b, int64_t oy, int64_t ox) {
  constexpr int kA = S::kA, kM = S::kM;
  const int64_t hid = a.hid;
  const int rows = static_cast<int>(std::min<int64_t>(kM, g.H - oy));
  const int cols = static_cast<int>(std::min<int64_t>(kM, g.W - ox));
  const int64_t c0 = kPart == 1 ? hid : 0;
  alignas(64) float t[kA][kM][16];  // t[i] = (m A) row i
  __mmask16 bad = 0;
  for (int64_t c = 0; c < hid; c += 16) {
    const float* mc = m + c0 + c;
    for (int i = 0; i < kA; ++i) {
      __m512 row[kA], o[kM];
      for (int j = 0; j < kA; ++j) row[j] = _mm512_loadu_ps(mc + (i * kA + j) * mstride);
      apply<S::AT, kM, kA>(row, o);
      for (int jj = 0; jj < kM; ++jj) _mm512_store_ps(t[i][jj], o[jj]);
    }
    for (int jj = 0; jj < kM; ++jj) {
      __m512 col[kA], y[kM];
      for (int i = 0; i < kA; ++i) col[i] = _mm512_load_ps(t[i][jj]);
      apply<S::AT, kM, kA>(col, y);
      for (int ii = 0; ii < kM; ++ii) bad |= non_finite(y[ii]);
      if (jj >= cols) continue;
      for (int ii = 0; ii < rows; ++ii) {
        const int64_t p = (b * g.H + oy + ii) * g.W + ox + jj;
        if constexpr (kPart < 2) {
          const __m512 s = sigmoid16<false>(
              _mm512_add_ps(_mm512_loadu_ps(a.gate_z + p * 2 * hid + c0 + c), y[ii]));
          if constexpr (kPart == 0)
            _mm512_storeu_ps(a.u + p * hid + c, s);
          else
            _mm512_storeu_ps(a.rh + p * hid + c,
                             _mm512_mul_ps(s, _mm512_loadu_ps(a.h + p * hid + c)));
        } else {
          const __m512 x = _mm512_add_ps(_mm512_loadu_ps(a.cand_z + p * hid + c), y[ii]);
          const __m512 cv = kAct == Candidate::kTanh ? tanh16<false>(x) : relu16(x);
          const __m512 hv = _mm512_loadu_ps(a.h + p * hid + c);
          const __m512 uv = _mm512_loadu_ps(a.u + p * hid + c);
          _mm512_storeu_ps(a.out + p * hid + c, _mm512_fmadd_ps(uv, _mm512_sub_ps(cv, hv), hv));
        }
      }
    }
  }
  return bad != 0;
}

template <typename S, bool kGate, Candidate kAct>
bool output_tile(const StepArgs& a, const Geometry& g, const float* m, int64_t mstride, int64_t b,
                 int64_t oy, int64_t ox) {
  if constexpr (kGate) {
    const bool bad_u = output_part<S, 0, kAct>(a, g, m, mstride, b, oy, ox);
    return output_part<S, 1, kAct>(a, g, m, mstride, b, oy, ox) || bad_u;
  }
  return output_part<S, 2, kAct>(a, g, m, mstride, b, oy, ox);
}

// Per-thread scratch of V and M, 64-byte aligned, kept between calls.
float* scratch(size_t floats) {
  thread_local std::vector<float> buf;
  if (buf.size() < floats + 16) buf.resize(floats + 16);
  const uintptr_t p = reinterpret_cast<uintptr_t>(buf.data());
  return reinterpret_cast<float*>((p + 63) & ~uintptr_t{63});
}

// One pass over all blocks: the gate convolution (kGate, input h) or the candidate one (input rh).
template <typename S, bool kGate, Candidate kAct>
bool pass(const StepArgs& a, const Geometry& g) {
  constexpr int kM = S::kM, kF = S::kF, kTiles = S::kTiles;
  const int64_t K = a.hid, N = kGate ? 2 * a.hid : a.hid;
  const float* src = kGate ? a.h : a.rh;
  const float* U = kGate ? a.ug : a.uc;
  // +16 floats: the 36 slices of a block are not 4 KiB apart (L1 set conflicts on the stores).
  const int64_t vstride = kTiles * K + 16, mstride = kTiles * N + 16;
  const int64_t blocks = (g.tiles + kTiles - 1) / kTiles;
  std::atomic<bool> bad{false};
  // Blocks are handed out one at a time from a shared counter rather than in fixed ranges: on a
  // shared host a thread that loses its core for a while then costs the pass only the blocks it
  // holds, not half of them (the join at the end of the pass waits for the slowest thread).
  std::atomic<int64_t> next{0};
  const int64_t workers = std::min<int64_t>(at::get_num_threads(), blocks);
  at::parallel_for(0, workers, 1, [&](int64_t, int64_t) {
    float* V = scratch(static_cast<size_t>(kF * (vstride + mstride)));
    float* M = V + kF * vstride;
    bool local_bad = false;
    for (int64_t blk; (blk = next.fetch_add(1, std::memory_order_relaxed)) < blocks;) {
      const int64_t t0 = blk * kTiles, nt = std::min<int64_t>(kTiles, g.tiles - t0);
      for (int64_t s = 0; s < nt; ++s) {
        const int64_t t = t0 + s, tx = t % g.tiles_x, ty = (t / g.tiles_x) % g.tiles_y,
                      b = t / (g.tiles_x * g.tiles_y);
        input_tile<S>(src + b * g.H * g.W * K, g, K, ty * kM - 1, tx * kM - 1,
                                V + s * K, vstride);
      }
      block_gemm<S>(V, vstride, U, M, mstride, nt, K, N);
      for (int64_t s = 0; s < nt; ++s) {
        const int64_t t = t0 + s, tx = t % g.tiles_x, ty = (t / g.tiles_x) % g.tiles_y,
                      b = t / (g.tiles_x * g.tiles_y);
        local_bad |= output_tile<S, kGate, kAct>(a, g, M + s * N, mstride, b, ty * kM, tx * kM);
      }
    }
    if (local_bad) bad.store(true, std::memory_order_relaxed);
  });
  return !bad.load();
}

template <typename S>
bool step_with(const StepArgs& a) {
  constexpr int kM = S::kM;
  Geometry g{a.height, a.width, (a.height + kM - 1) / kM, (a.width + kM - 1) / kM, 0};
  g.tiles = a.batch * g.tiles_y * g.tiles_x;
  if (g.tiles == 0) return true;
  if (!pass<S, true, Candidate::kTanh>(a, g)) return false;
  if (a.act == Candidate::kTanh) return pass<S, false, Candidate::kTanh>(a, g);
  return pass<S, false, Candidate::kRelu>(a, g);
}

#pragma GCC diagnostic pop
}  // namespace

bool step(const StepArgs& a) {
  TORCH_CHECK(eligible_hid(a.hid), "sgru_step: Winograd path called with hid = ", a.hid);
  return a.tile == Tile::k4 ? step_with<F4>(a) : step_with<F2>(a);
}
#endif  // __x86_64__

}  // namespace priormotion::sgru_winograd
