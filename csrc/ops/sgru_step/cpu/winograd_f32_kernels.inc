// SPDX-License-Identifier: Apache-2.0
// The Winograd step's vector kernels (winograd_f32.cpp explains the method, the blocking and the
// error), included by winograd_f32.cpp once per vector width with these defined (it undefines
// them):
//   PM_WG_ISA     the width's struct (Avx512: 16 lanes, Avx2: 8): V, kLanes, kNV (vectors of output
//                 channels in a GEMM micro-kernel row), zero, set1, load / store (aligned), loadu /
//                 storeu, add, sub, mul, fmadd, non_finite (a lane mask), sigmoid, tanh, relu
//   PM_WG_TARGET  its target attribute; PM_WG_INLINE the same, always inlined
//   PM_WG_NS      the namespace the kernels land in (step_with<F4 or F2> is the entry)
// A target attribute cannot depend on a template argument, and the Isa members only inline into
// functions of their own target: hence one textual copy per width rather than a template.
namespace PM_WG_NS {
using Isa = PM_WG_ISA;
using V = Isa::V;
constexpr int kL = Isa::kLanes;
constexpr int kNV = Isa::kNV;
constexpr int kRows = 6;  // micro-kernel rows (tiles) x kNV vectors of output channels

// y = sum_l M[R][l] x[l] with the coefficients known at compile time: zeros skipped, +-1 as add /
// sub, the first term a multiply (or a copy), the others FMAs.
template <const auto& Mat, int kCols, int R, int L = 0, bool kStarted = false>
PM_WG_INLINE V comb(const V* x, V acc) {
  if constexpr (L == kCols) {
    if constexpr (kStarted) return acc;
    return Isa::zero();
  } else {
    constexpr float c = Mat[R][L];
    if constexpr (c == 0.0f) {
      return comb<Mat, kCols, R, L + 1, kStarted>(x, acc);
    } else if constexpr (!kStarted) {
      if constexpr (c == 1.0f) return comb<Mat, kCols, R, L + 1, true>(x, x[L]);
      return comb<Mat, kCols, R, L + 1, true>(x, Isa::mul(Isa::set1(c), x[L]));
    } else if constexpr (c == 1.0f) {
      return comb<Mat, kCols, R, L + 1, true>(x, Isa::add(acc, x[L]));
    } else if constexpr (c == -1.0f) {
      return comb<Mat, kCols, R, L + 1, true>(x, Isa::sub(acc, x[L]));
    } else {
      return comb<Mat, kCols, R, L + 1, true>(x, Isa::fmadd(Isa::set1(c), x[L], acc));
    }
  }
}

// y[R] = sum_l Mat[R][l] x[l] for every row R of Mat.
template <const auto& Mat, int kCols, int... R>
PM_WG_INLINE void apply(const V* x, V* y, std::integer_sequence<int, R...>) {
  ((y[R] = comb<Mat, kCols, R>(x, Isa::zero())), ...);
}
template <const auto& Mat, int kRowsOf, int kCols>
PM_WG_INLINE void apply(const V* x, V* y) {
  apply<Mat, kCols>(x, y, std::make_integer_sequence<int, kRowsOf>{});
}

// V[f * vstride + k] (k in [0, K)) = (B^T d B)[f] of the kA x kA input tile whose top-left pixel
// is (y0, x0) of image img (H x W x K, dense NHWC), zeros outside the image. The intermediate d B
// goes through a small stack buffer: its kA^2 vectors do not fit the registers, and explicit
// stores are cheaper than the compiler's spills. No non-finite check here: an inf/NaN input makes
// V, hence M, non-finite for every output channel (inf * 0 and inf - inf are NaN, every input of a
// tile has a nonzero coefficient in some f and every f in some output), which output_part sees.
template <typename S>
PM_WG_TARGET void input_tile(const float* img, const Geometry& g, int64_t K, int64_t y0,
                             int64_t x0, float* v, int64_t vstride) {
  constexpr int kA = S::kA;
  alignas(64) float t[kA][kA][kL];  // t[i] = (d B) row i, kL channels
  bool col_ok[kA];
  for (int j = 0; j < kA; ++j) col_ok[j] = x0 + j >= 0 && x0 + j < g.W;
  for (int64_t kk = 0; kk < K; kk += kL) {
    for (int i = 0; i < kA; ++i) {
      V d[kA], o[kA];
      const int64_t y = y0 + i;
      const bool row_ok = y >= 0 && y < g.H;
      const float* row = img + (y * g.W + x0) * K + kk;
      for (int j = 0; j < kA; ++j) d[j] = row_ok && col_ok[j] ? Isa::loadu(row + j * K) : Isa::zero();
      apply<S::BT, kA, kA>(d, o);
      for (int j = 0; j < kA; ++j) Isa::store(t[i][j], o[j]);
    }
    for (int j = 0; j < kA; ++j) {
      V col[kA], o[kA];
      for (int i = 0; i < kA; ++i) col[i] = Isa::load(t[i][j]);
      apply<S::BT, kA, kA>(col, o);
      for (int i = 0; i < kA; ++i) Isa::storeu(v + (i * kA + j) * vstride + kk, o[i]);
    }
  }
}

// C (R x kL NV) = A (R x K, row stride lda) . B (K x kL NV, row stride ldb): R x NV accumulators
// (AVX-512: up to 6 x 4 of its 32 registers; AVX2: 6 x 2 of its 16), the A values broadcast.
template <int R, int NV>
PM_WG_TARGET void gemm_kernel(const float* __restrict a, int64_t lda, const float* __restrict b,
                              int64_t ldb, float* __restrict c, int64_t ldc, int64_t K) {
  V acc[R][NV];
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) acc[r][v] = Isa::zero();
#pragma GCC unroll 2
  for (int64_t k = 0; k < K; ++k) {
    V bv[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) bv[v] = Isa::loadu(b + k * ldb + kL * v);
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) {
      const V av = Isa::set1(a[r * lda + k]);
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) acc[r][v] = Isa::fmadd(av, bv[v], acc[r][v]);
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) Isa::storeu(c + r * ldc + kL * v, acc[r][v]);
}

using GemmFn = void (*)(const float*, int64_t, const float*, int64_t, float*, int64_t, int64_t);

template <int R, int... NV>
constexpr std::array<GemmFn, sizeof...(NV)> gemm_row(std::integer_sequence<int, NV...>) {
  return {&gemm_kernel<R, NV + 1>...};
}
template <int... R>
constexpr std::array<std::array<GemmFn, kNV>, sizeof...(R)> gemm_table(
    std::integer_sequence<int, R...>) {
  return {gemm_row<R + 1>(std::make_integer_sequence<int, kNV>{})...};
}
// kGemm[R - 1][NV - 1]
constexpr auto kGemm = gemm_table(std::make_integer_sequence<int, kRows>{});

// M[f] (nt x N) = V[f] (nt x K) . U[f] (K x N) for the kF f of a block (N a multiple of kL).
template <typename S>
void block_gemm(const float* Vb, int64_t vstride, const float* U, float* M, int64_t mstride,
                int64_t nt, int64_t K, int64_t N) {
  for (int f = 0; f < S::kF; ++f) {
    const float* a = Vb + f * vstride;
    const float* b = U + f * K * N;
    float* c = M + f * mstride;
    for (int64_t n0 = 0; n0 < N; n0 += kNV * kL) {
      const int64_t nv = std::min<int64_t>(kNV, (N - n0) / kL);
      for (int64_t r0 = 0; r0 < nt; r0 += kRows) {
        const int64_t r = std::min<int64_t>(kRows, nt - r0);
        kGemm[r - 1][nv - 1](a + r0 * K, K, b + n0, N, c + r0 * N + n0, N, K);
      }
    }
  }
}

// Output transforms and epilogue of one tile (top-left output pixel (b, oy, ox)), output channels
// [c0, c1). y = A^T m A from m[f] = M[f * mstride] per kL channels (m A through a stack buffer, as
// in input_tile), then per valid pixel with G or C = z + y:
//   kPart 0 (gate, channels [0, hid)):      u = sigmoid(G) -> a.u
//   kPart 1 (gate, channels [hid, 2 hid)):  rh = sigmoid(G) h -> a.rh
//   kPart 2 (candidate, [0, hid)):           out = h + u (act(C) - h)
// Returns whether any of the transform's outputs (all m^2 pixels, inside the image or not) is not
// finite: the one check of the pass for inf/NaN inputs, weights or overflow (see input_tile).
template <typename S, int kPart, Candidate kAct>
PM_WG_TARGET bool output_part(const StepArgs& a, const Geometry& g, const float* m,
                              int64_t mstride, int64_t b, int64_t oy, int64_t ox) {
  constexpr int kA = S::kA, kM = S::kM;
  const int64_t hid = a.hid;
  const int rows = static_cast<int>(std::min<int64_t>(kM, g.H - oy));
  const int cols = static_cast<int>(std::min<int64_t>(kM, g.W - ox));
  const int64_t c0 = kPart == 1 ? hid : 0;
  alignas(64) float t[kA][kM][kL];  // t[i] = (m A) row i
  unsigned bad = 0;
  for (int64_t c = 0; c < hid; c += kL) {
    const float* mc = m + c0 + c;
    for (int i = 0; i < kA; ++i) {
      V row[kA], o[kM];
      for (int j = 0; j < kA; ++j) row[j] = Isa::loadu(mc + (i * kA + j) * mstride);
      apply<S::AT, kM, kA>(row, o);
      for (int jj = 0; jj < kM; ++jj) Isa::store(t[i][jj], o[jj]);
    }
    for (int jj = 0; jj < kM; ++jj) {
      V col[kA], y[kM];
      for (int i = 0; i < kA; ++i) col[i] = Isa::load(t[i][jj]);
      apply<S::AT, kM, kA>(col, y);
      for (int ii = 0; ii < kM; ++ii) bad |= Isa::non_finite(y[ii]);
      if (jj >= cols) continue;
      for (int ii = 0; ii < rows; ++ii) {
        const int64_t p = (b * g.H + oy + ii) * g.W + ox + jj;
        if constexpr (kPart < 2) {
          const V s = Isa::sigmoid(Isa::add(Isa::loadu(a.gate_z + p * 2 * hid + c0 + c), y[ii]));
          if constexpr (kPart == 0)
            Isa::storeu(a.u + p * hid + c, s);
          else
            Isa::storeu(a.rh + p * hid + c, Isa::mul(s, Isa::loadu(a.h + p * hid + c)));
        } else {
          const V x = Isa::add(Isa::loadu(a.cand_z + p * hid + c), y[ii]);
          const V cv = kAct == Candidate::kTanh ? Isa::tanh(x) : Isa::relu(x);
          const V hv = Isa::loadu(a.h + p * hid + c);
          const V uv = Isa::loadu(a.u + p * hid + c);
          Isa::storeu(a.out + p * hid + c, Isa::fmadd(uv, Isa::sub(cv, hv), hv));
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

// One pass over all blocks: the gate convolution (kGate, input h) or the candidate one (input rh).
template <typename S, bool kGate, Candidate kAct>
bool pass(const StepArgs& a, const Geometry& g) {
  constexpr int kM = S::kM, kF = S::kF, kTiles = S::kTiles;
  const int64_t K = a.hid, N = kGate ? 2 * a.hid : a.hid;
  const float* src = kGate ? a.h : a.rh;
  const float* U = kGate ? a.ug : a.uc;
  // +16 floats: the kF slices of a block are not 4 KiB apart (L1 set conflicts on the stores).
  const int64_t vstride = kTiles * K + 16, mstride = kTiles * N + 16;
  const int64_t blocks = (g.tiles + kTiles - 1) / kTiles;
  std::atomic<bool> bad{false};
  // Blocks are handed out one at a time from a shared counter rather than in fixed ranges: on a
  // shared host a thread that loses its core for a while then costs the pass only the blocks it
  // holds, not half of them (the join at the end of the pass waits for the slowest thread).
  std::atomic<int64_t> next{0};
  const int64_t workers = std::min<int64_t>(at::get_num_threads(), blocks);
  at::parallel_for(0, workers, 1, [&](int64_t, int64_t) {
    float* Vb = scratch(static_cast<size_t>(kF * (vstride + mstride)));
    float* M = Vb + kF * vstride;
    bool local_bad = false;
    for (int64_t blk; (blk = next.fetch_add(1, std::memory_order_relaxed)) < blocks;) {
      const int64_t t0 = blk * kTiles, nt = std::min<int64_t>(kTiles, g.tiles - t0);
      for (int64_t s = 0; s < nt; ++s) {
        const int64_t t = t0 + s, tx = t % g.tiles_x, ty = (t / g.tiles_x) % g.tiles_y,
                      b = t / (g.tiles_x * g.tiles_y);
        input_tile<S>(src + b * g.H * g.W * K, g, K, ty * kM - 1, tx * kM - 1, Vb + s * K,
                      vstride);
      }
      block_gemm<S>(Vb, vstride, U, M, mstride, nt, K, N);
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
}  // namespace PM_WG_NS

#undef PM_WG_ISA
#undef PM_WG_TARGET
#undef PM_WG_INLINE
#undef PM_WG_NS
