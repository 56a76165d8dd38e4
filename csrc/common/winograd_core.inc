// SPDX-License-Identifier: Apache-2.0
// The float32 Winograd kernels' shared vector pieces (common/winograd_f32.h explains the method):
// the transforms' fixed-coefficient combinations, the input tile transform, the GEMM micro-kernels
// and a block's GEMMs, and the output transform's two halves. Included, inside a namespace of its
// own per vector width, by each kernel file's per-width code (ops/sgru_step/cpu/
// winograd_f32_kernels.inc, ops/conv3x3_winograd/cpu/conv3x3_winograd_kernels.inc), which defines
// before it:
//   Isa, V, kL (lanes), kNV   the width (common/winograd_isa.h: Avx512 or Avx2, or a struct derived
//                             from one)
//   PM_WG_TARGET              its target attribute; PM_WG_INLINE the same, always inlined
// A target attribute cannot depend on a template argument, and the Isa members only inline into
// functions of their own target: hence one textual copy per width rather than a template.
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
PM_WG_TARGET void input_tile(const float* img, const winograd::Geometry& g, int64_t K, int64_t y0,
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

// M[f] (nt x W, row stride ldm) = V[f] (nt x K) . U[f][:, n0 : n0 + W] for the kF f of a block,
// U[f] being K x N (W and N multiples of kL): all output channels (block_gemm) or one panel of
// them (a layer whose transformed weight is too large to stream once a block, split by channels).
template <typename S>
void block_gemm_cols(const float* Vb, int64_t vstride, const float* U, int64_t N, int64_t n0,
                     int64_t W, float* M, int64_t mstride, int64_t ldm, int64_t nt, int64_t K) {
  for (int f = 0; f < S::kF; ++f) {
    const float* a = Vb + f * vstride;
    const float* b = U + f * K * N + n0;
    float* c = M + f * mstride;
    for (int64_t j = 0; j < W; j += kNV * kL) {
      const int64_t nv = std::min<int64_t>(kNV, (W - j) / kL);
      for (int64_t r0 = 0; r0 < nt; r0 += kRows) {
        const int64_t r = std::min<int64_t>(kRows, nt - r0);
        kGemm[r - 1][nv - 1](a + r0 * K, K, b + j, N, c + r0 * ldm + j, ldm, K);
      }
    }
  }
}
template <typename S>
void block_gemm(const float* Vb, int64_t vstride, const float* U, float* M, int64_t mstride,
                int64_t nt, int64_t K, int64_t N) {
  block_gemm_cols<S>(Vb, vstride, U, N, 0, N, M, mstride, N, nt, K);
}

// The output transform y = A^T m A of one tile for kL channels, in two halves so that the caller
// can apply its epilogue column by column while y is in registers:
//   rows_times_a:  t[i] = (m A) row i from m[f] = mc[f * mstride] (through a stack buffer, as in
//                  input_tile)
//   column_at:     y[ii] = (A^T t)[ii][jj] for one output column jj
template <typename S>
PM_WG_INLINE void rows_times_a(const float* mc, int64_t mstride, float (*t)[S::kM][kL]) {
  constexpr int kA = S::kA, kM = S::kM;
  for (int i = 0; i < kA; ++i) {
    V row[kA], o[kM];
    for (int j = 0; j < kA; ++j) row[j] = Isa::loadu(mc + (i * kA + j) * mstride);
    apply<S::AT, kM, kA>(row, o);
    for (int jj = 0; jj < kM; ++jj) Isa::store(t[i][jj], o[jj]);
  }
}
template <typename S>
PM_WG_INLINE void column_at(const float (*t)[S::kM][kL], int jj, V* y) {
  V col[S::kA];
  for (int i = 0; i < S::kA; ++i) col[i] = Isa::load(t[i][jj]);
  apply<S::AT, S::kM, S::kA>(col, y);
}

