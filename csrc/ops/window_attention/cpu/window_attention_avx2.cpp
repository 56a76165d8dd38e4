// SPDX-License-Identifier: Apache-2.0
// AVX2 engine of window_attention (see window_attention_tile.h for what a tile is), for x86 CPUs
// with AVX2 + FMA + F16C but no AVX-512 (AMD Zen 2/3, most client x86): the AVX-512 engine's design
// (window_attention_avx512.cpp) on 8 lanes, the same arithmetic (fp32 throughout, bf16/fp16 widened
// while packing and rounded once when storing, the same exp approximation).
//
// Built for baseline x86-64: every function that uses AVX2 carries PM_AVX2_TARGET / PM_AVX2_INLINE
// (common/avx2_vec.h) and is reached only through avx2_engine(), which checks avx2::supported()
// (the CPU's AVX2/FMA/F16C and ATen's CPU capability, so ATEN_CPU_CAPABILITY=default keeps the
// portable engine).
//
// Per tile, K and V of all heads are copied (bf16/fp16: widened) into fp32 rows once (see
// engine() for why fp32 is copied too). Queries in the 8 lanes; per head and block of up to 32
// queries (IC <= 4 vectors of lanes):
//   Q^T     the block's q rows transposed in registers (8 x 8 blocks), times the scale: (d, 32);
//   scores  S^T[j] = sum_c Q^T[c] * k[j][c], k broadcast from the fp32 K rows; register blocks of
//           JR keys x up to 3 query vectors (a full block as two halves of 2 vectors), 8-10
//           accumulators: the 16 ymm registers also hold the query vectors and the broadcast, and
//           >= 8 in flight cover the FMA latency x 2 ports; the bias (SSA) is their start value;
//   softmax over keys = across vectors, all lane-wise (running max, exp, sum, one vdivps per 8
//           queries): no horizontal reduction, no per-row scalar work;
//   P V     O^T[c] = sum_j P^T[j] * v[j][c], v broadcast from the fp32 V rows; register blocks of
//           CR channels x up to 3 query vectors, as the scores; scaled by 1/sum;
//   output  O^T transposed back in registers and written straight into the output rows.
// 32 queries a block rather than the AVX-512 engine's 64 because of the 16 registers.
//
// AVX2 has no lane masks: channel tails (d % 8, C % 8) go through avx2::load8/store8 with a lane
// count (a zeroed buffer), so nothing past d channels of a row is read or written; query lanes past
// nq are zeros in Q^T (and the bias block), so they compute finite values that are never stored;
// every key is a real key (SSA regions and PCA's valid keys are separate tiles or compacted by the
// drivers), so there is no masking inside.
#include "ops/window_attention/cpu/window_attention_tile.h"

#include <cmath>
#include <cstring>
#include <type_traits>

#if defined(__x86_64__) && defined(__GNUC__)
#include "common/avx2_vec.h"
#define PM_WA_AVX2 1
#else
#define PM_WA_AVX2 0
#endif

namespace priormotion::window_attention_detail {

#if PM_WA_AVX2
namespace {

using avx2::load8;
using avx2::store8;

constexpr int64_t kQB = 32;  // queries per block: 4 vectors of 8 lanes

// exp(s - max) for fp32, 8 lanes, given mlog = max * log2(e): the AVX-512 engine's exp_shifted
// with what AVX2 lacks spelled out, the same operations on the same values, so the same results:
// y = s*log2(e) - mlog in one FMA, clamped to y >= -126; 2^y = 2^f * 2^floor(y) with f = y -
// floor(y) in [0, 1) (vroundps + vsubps: exact, vreduceps' result), 2^f by the same degree-6
// polynomial, and 2^floor(y) built in the exponent field ((floor(y) + 127) << 23, a normal number
// since floor(y) >= -126; the product with 2^f in [1, 2) is exact, as vscalefps'). 14 vector uops.
// Measured against float64: 2^y within 8e-8 relative (1.35 ulp) for every fp32 y in [-126, 0];
// against exp(s - max), up to 1.1e-6 relative where exp(s - max) >= 1e-6, which is the fp32
// rounding of y (|y| <= 20 there) and of log2(e), not the polynomial. Below -87.3 the result is
// 2^-126 = 1.2e-38, as in the AVX-512 engine: no denormals.
// NaN propagates: vmaxps returns its second operand when one is NaN, and f = NaN makes p NaN
// whatever the exponent bits. y <= 0 up to rounding whenever the lane's scores hold no NaN (s <=
// max), so floor(y) + 127 never leaves the exponent field; a lane with a NaN score can have a
// running max below some s, and then a garbage exponent, but its sum is NaN and so is every output
// of that lane (x * NaN), as in the portable engine.
PM_AVX2_INLINE __m256 exp_shifted(__m256 s, __m256 mlog) {
  const __m256 y = _mm256_max_ps(
      _mm256_set1_ps(-126.0f), _mm256_fmsub_ps(s, _mm256_set1_ps(1.44269504088896341f), mlog));
  const __m256 fl = _mm256_floor_ps(y);
  const __m256 f = _mm256_sub_ps(y, fl);
  __m256 p = _mm256_set1_ps(0x1.c72118p-13f);
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(0x1.461956p-10f));
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(0x1.3d28p-7f));
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(0x1.c685p-5f));
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(0x1.ebfd9ep-3f));
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(0x1.62e42ap-1f));
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(1.0f));
  const __m256i e =
      _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(fl), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(p, _mm256_castsi256_ps(e));
}

// In-register transpose of an 8 x 8 block (rows r[i] -> columns r[c]): unpack pairs, shuffle quads
// within 128-bit lanes, swap the lanes; 24 shuffles.
PM_AVX2_INLINE void transpose8(__m256 (&r)[8]) {
  __m256 t[8], u[8];
#pragma GCC unroll 4
  for (int i = 0; i < 4; ++i) {
    t[2 * i] = _mm256_unpacklo_ps(r[2 * i], r[2 * i + 1]);
    t[2 * i + 1] = _mm256_unpackhi_ps(r[2 * i], r[2 * i + 1]);
  }
  // u[4g + k]: column k (low lane) and column 4 + k (high lane) of rows 4g .. 4g+3.
#pragma GCC unroll 2
  for (int g = 0; g < 2; ++g) {
    u[4 * g + 0] = _mm256_shuffle_ps(t[4 * g], t[4 * g + 2], 0x44);
    u[4 * g + 1] = _mm256_shuffle_ps(t[4 * g], t[4 * g + 2], 0xEE);
    u[4 * g + 2] = _mm256_shuffle_ps(t[4 * g + 1], t[4 * g + 3], 0x44);
    u[4 * g + 3] = _mm256_shuffle_ps(t[4 * g + 1], t[4 * g + 3], 0xEE);
  }
#pragma GCC unroll 4
  for (int k = 0; k < 4; ++k) {
    r[k] = _mm256_permute2f128_ps(u[k], u[4 + k], 0x20);      // column k
    r[4 + k] = _mm256_permute2f128_ps(u[k], u[4 + k], 0x31);  // column 4 + k
  }
}

// Q^T of one head and block: qt[c * ldq + i] = scale * q[i][c] for the nq rows at q + qoff[i]
// (head offset included), c < d; lanes nq .. round8(nq)-1 are 0 (the lanes the block computes).
// Whole 8 x 8 blocks take plain loads; only the last query group and the channel tail go through
// the per-lane checks and load8's buffer (rows past nq are never read).
template <typename T>
PM_AVX2_INLINE void pack_qt(const T* q, const int64_t* qoff, int64_t nq, int64_t d, float scale,
                            float* qt, int64_t ldq) {
  const __m256 vs = _mm256_set1_ps(scale);
  for (int64_t i0 = 0; i0 < nq; i0 += 8) {
    const int64_t nv = nq - i0;
    const T* row[8];
#pragma GCC unroll 8
    for (int l = 0; l < 8; ++l) row[l] = l < nv ? q + qoff[i0 + l] : nullptr;
    for (int64_t c0 = 0; c0 < d; c0 += 8) {
      const int64_t nc = d - c0 < 8 ? d - c0 : 8;
      __m256 r[8];
      if (nv >= 8 && nc == 8) {
#pragma GCC unroll 8
        for (int l = 0; l < 8; ++l) r[l] = load8(row[l] + c0);
      } else {
#pragma GCC unroll 8
        for (int l = 0; l < 8; ++l) r[l] = l < nv ? load8(row[l] + c0, nc) : _mm256_setzero_ps();
      }
      transpose8(r);
      for (int64_t c = 0; c < nc; ++c)
        _mm256_store_ps(qt + (c0 + c) * ldq + i0, _mm256_mul_ps(r[c], vs));
    }
  }
}

// O^T (d x ldq, fp32) of one head and block back to the nq output rows at orow[i] (+ head): only
// the d channels of the nq rows are written (whole vectors where 8 channels remain, else store8's
// buffer).
template <typename T>
PM_AVX2_INLINE void write_rows(const float* ot, int64_t ldq, int64_t nq, int64_t d,
                               T* const* orow) {
  for (int64_t i0 = 0; i0 < nq; i0 += 8) {
    const int64_t nv = nq - i0 < 8 ? nq - i0 : 8;
    for (int64_t c0 = 0; c0 < d; c0 += 8) {
      const int64_t nc = d - c0 < 8 ? d - c0 : 8;
      __m256 r[8];
      if (nc == 8) {
#pragma GCC unroll 8
        for (int c = 0; c < 8; ++c) r[c] = _mm256_load_ps(ot + (c0 + c) * ldq + i0);
        transpose8(r);
        for (int64_t l = 0; l < nv; ++l) store8(orow[i0 + l] + c0, r[l]);
      } else {
#pragma GCC unroll 8
        for (int c = 0; c < 8; ++c)
          r[c] = c < nc ? _mm256_load_ps(ot + (c0 + c) * ldq + i0) : _mm256_setzero_ps();
        transpose8(r);
        for (int64_t l = 0; l < nv; ++l) store8(orow[i0 + l] + c0, r[l], nc);
      }
    }
  }
}

// ----------------------------------------------------------------------------------------------
// Scores: S^T[j] (IC vectors of 8 queries) for JR keys j0 .. j0+JR-1; m = running lane max.
// krow[j] + hoff: key j's d channels (fp32); bt: the bias block (nk x ldq) or nullptr.
// ----------------------------------------------------------------------------------------------
template <int JR, int IC, bool BIAS>
PM_AVX2_INLINE void qk_keys(const float* qt, int64_t ldq, const float* const* krow, int64_t hoff,
                            int64_t j0, int64_t d, const float* bt, float* st, __m256 (&m)[IC]) {
  __m256 acc[JR][IC];
  const float* kr[JR];
#pragma GCC unroll 12
  for (int jr = 0; jr < JR; ++jr) {
    kr[jr] = krow[j0 + jr] + hoff;
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic)
      acc[jr][ic] = BIAS ? _mm256_load_ps(bt + (j0 + jr) * ldq + 8 * ic) : _mm256_setzero_ps();
  }
  for (int64_t c = 0; c < d; ++c) {
    __m256 q[IC];
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) q[ic] = _mm256_load_ps(qt + c * ldq + 8 * ic);
#pragma GCC unroll 12
    for (int jr = 0; jr < JR; ++jr) {
      const __m256 kb = _mm256_broadcast_ss(kr[jr] + c);
#pragma GCC unroll 4
      for (int ic = 0; ic < IC; ++ic) acc[jr][ic] = _mm256_fmadd_ps(q[ic], kb, acc[jr][ic]);
    }
  }
#pragma GCC unroll 12
  for (int jr = 0; jr < JR; ++jr)
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) {
      _mm256_store_ps(st + (j0 + jr) * ldq + 8 * ic, acc[jr][ic]);
      m[ic] = _mm256_max_ps(m[ic], acc[jr][ic]);
    }
}

// Keys per register block for IC <= 3 query vectors: JR x IC accumulators + IC query vectors + one
// broadcast, 11-13 of the 16 registers (the running max m[IC] lives in memory across the c loop).
template <int IC>
constexpr int key_block() {
  static_assert(IC >= 1 && IC <= 3, "a full block runs as two halves");
  return IC == 3 ? 3 : IC == 2 ? 5 : 8;
}

template <int JR, int IC, bool BIAS>
PM_AVX2_INLINE void qk_tail(int64_t rem, const float* qt, int64_t ldq, const float* const* krow,
                            int64_t hoff, int64_t j0, int64_t d, const float* bt, float* st,
                            __m256 (&m)[IC]) {
  if (rem == JR) {
    qk_keys<JR, IC, BIAS>(qt, ldq, krow, hoff, j0, d, bt, st, m);
  } else if constexpr (JR > 1) {
    qk_tail<JR - 1, IC, BIAS>(rem, qt, ldq, krow, hoff, j0, d, bt, st, m);
  }
}

template <int IC, bool BIAS>
PM_AVX2_INLINE void scores_v(const float* qt, int64_t ldq, const float* const* krow,
                             int64_t hoff, int64_t nk, int64_t d, const float* bt, float* st,
                             __m256 (&m)[IC]) {
  constexpr int JR = key_block<IC>();
#pragma GCC unroll 4
  for (int ic = 0; ic < IC; ++ic) m[ic] = _mm256_set1_ps(-INFINITY);
  int64_t j = 0;
  for (; j + JR <= nk; j += JR) qk_keys<JR, IC, BIAS>(qt, ldq, krow, hoff, j, d, bt, st, m);
  if constexpr (JR > 1)
    if (j < nk) qk_tail<JR - 1, IC, BIAS>(nk - j, qt, ldq, krow, hoff, j, d, bt, st, m);
}

// A full block (IC = 4) as two halves of 2 vectors: 5 keys x 2 vectors = 10 accumulators per
// register block instead of 2 x 4 = 8, half the loop epilogues, and more FMAs in flight than the
// 4-cycle latency x 2 ports needs (measured: PCA tile 61 -> 55 us, SSA window 20 -> 18 us).
template <int IC, bool BIAS>
PM_AVX2_INLINE void scores(const float* qt, int64_t ldq, const float* const* krow, int64_t hoff,
                           int64_t nk, int64_t d, const float* bt, float* st, __m256 (&m)[IC]) {
  if constexpr (IC == 4) {
    __m256 m0[2], m1[2];
    scores_v<2, BIAS>(qt, ldq, krow, hoff, nk, d, bt, st, m0);
    scores_v<2, BIAS>(qt + 16, ldq, krow, hoff, nk, d, BIAS ? bt + 16 : bt, st + 16, m1);
    m[0] = m0[0], m[1] = m0[1], m[2] = m1[0], m[3] = m1[1];
  } else {
    scores_v<IC, BIAS>(qt, ldq, krow, hoff, nk, d, bt, st, m);
  }
}

// P^T = exp(S^T - max) in place and inv = 1 / (sum over keys), all lane-wise.
template <int IC>
PM_AVX2_INLINE void softmax_keys(float* st, int64_t ldq, int64_t nk, const __m256 (&m)[IC],
                                 __m256 (&inv)[IC]) {
  __m256 sum[IC], mlog[IC];
#pragma GCC unroll 4
  for (int ic = 0; ic < IC; ++ic) {
    sum[ic] = _mm256_setzero_ps();
    mlog[ic] = _mm256_mul_ps(m[ic], _mm256_set1_ps(1.44269504088896341f));
  }
  for (int64_t j = 0; j < nk; ++j)
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) {
      float* s = st + j * ldq + 8 * ic;
      const __m256 p = exp_shifted(_mm256_load_ps(s), mlog[ic]);
      _mm256_store_ps(s, p);
      sum[ic] = _mm256_add_ps(sum[ic], p);
    }
#pragma GCC unroll 4
  for (int ic = 0; ic < IC; ++ic) inv[ic] = _mm256_div_ps(_mm256_set1_ps(1.0f), sum[ic]);
}

// ----------------------------------------------------------------------------------------------
// P V: O^T[c0 .. c0+CR-1] (IC vectors each) = sum_j P^T[j] * v[j][c], times inv; vrow[j] + voff0:
// value j's channel c0 (fp32).
// ----------------------------------------------------------------------------------------------
template <int CR, int IC>
PM_AVX2_INLINE void pv_chans(const float* pt, int64_t ldq, const float* const* vrow,
                             int64_t voff0, int64_t nk, const __m256 (&inv)[IC], float* ot) {
  __m256 acc[CR][IC];
#pragma GCC unroll 12
  for (int cr = 0; cr < CR; ++cr)
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) acc[cr][ic] = _mm256_setzero_ps();
  for (int64_t j = 0; j < nk; ++j) {
    __m256 p[IC];
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) p[ic] = _mm256_load_ps(pt + j * ldq + 8 * ic);
    const float* vr = vrow[j] + voff0;
#pragma GCC unroll 12
    for (int cr = 0; cr < CR; ++cr) {
      const __m256 vb = _mm256_broadcast_ss(vr + cr);
#pragma GCC unroll 4
      for (int ic = 0; ic < IC; ++ic) acc[cr][ic] = _mm256_fmadd_ps(p[ic], vb, acc[cr][ic]);
    }
  }
#pragma GCC unroll 12
  for (int cr = 0; cr < CR; ++cr)
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic)
      _mm256_store_ps(ot + cr * ldq + 8 * ic, _mm256_mul_ps(acc[cr][ic], inv[ic]));
}

// Channels per register block: CR x IC accumulators + IC P^T vectors + one broadcast, as above.
// NB: 6 x 2 (15 registers) left GCC 12 one accumulator short in the bf16 instantiation: a stack
// round trip on the loop-carried chain, PCA 57 -> 79 us a tile; 13 registers leave slack.
template <int IC>
constexpr int chan_block() {
  static_assert(IC >= 1 && IC <= 3, "a full block runs as two halves");
  return IC == 3 ? 3 : IC == 2 ? 5 : 8;
}

template <int CR, int IC>
PM_AVX2_INLINE void pv_tail(int64_t rem, const float* pt, int64_t ldq, const float* const* vrow,
                            int64_t voff0, int64_t nk, const __m256 (&inv)[IC], float* ot) {
  if (rem == CR) {
    pv_chans<CR, IC>(pt, ldq, vrow, voff0, nk, inv, ot);
  } else if constexpr (CR > 1) {
    pv_tail<CR - 1, IC>(rem, pt, ldq, vrow, voff0, nk, inv, ot);
  }
}

template <int IC>
PM_AVX2_INLINE void pv_v(const float* pt, int64_t ldq, const float* const* vrow, int64_t hoff,
                         int64_t nk, int64_t d, const __m256 (&inv)[IC], float* ot) {
  constexpr int CR = chan_block<IC>();
  int64_t c = 0;
  for (; c + CR <= d; c += CR) pv_chans<CR, IC>(pt, ldq, vrow, hoff + c, nk, inv, ot + c * ldq);
  if constexpr (CR > 1)
    if (c < d) pv_tail<CR - 1, IC>(d - c, pt, ldq, vrow, hoff + c, nk, inv, ot + c * ldq);
}

// As scores: a full block as two halves.
template <int IC>
PM_AVX2_INLINE void pv(const float* pt, int64_t ldq, const float* const* vrow, int64_t hoff,
                       int64_t nk, int64_t d, const __m256 (&inv)[IC], float* ot) {
  if constexpr (IC == 4) {
    const __m256 i0[2] = {inv[0], inv[1]}, i1[2] = {inv[2], inv[3]};
    pv_v<2>(pt, ldq, vrow, hoff, nk, d, i0, ot);
    pv_v<2>(pt + 16, ldq, vrow, hoff, nk, d, i1, ot + 16);
  } else {
    pv_v<IC>(pt, ldq, vrow, hoff, nk, d, inv, ot);
  }
}

// ----------------------------------------------------------------------------------------------
// SSA bias of one head and query block, transposed like the scores: bt[j * ldq + l] =
// tab[(yq - yk + w - 1) * (2w - 1) + (xq - xk + w - 1)] for query q0 + l and key j of the
// rectangle (row-major, rw wide); along a row of queries the table index runs contiguously, so a
// key's row is a few contiguous copies. Lanes nq .. ldq-1 are 0. Built once per rectangle (cached,
// below), so plain copies: no vector code needed.
// ----------------------------------------------------------------------------------------------
void fill_bias(const float* tab, const RelBias& b, int64_t q0, int64_t nq, int64_t nk, float* bt,
               int64_t ldq) {
  const int64_t W2 = 2 * b.w - 1;
  for (int64_t j = 0; j < nk; ++j) {
    const int64_t yk = j / b.rw, xk = j % b.rw;  // rectangle-relative: offsets cancel
    float* dst = bt + j * ldq;
    std::memset(dst + nq, 0, static_cast<size_t>(ldq - nq) * sizeof(float));
    for (int64_t l = 0; l < nq;) {
      const int64_t i = q0 + l, yq = i / b.rw, xq = i % b.rw;
      const int64_t seg = b.rw - xq < nq - l ? b.rw - xq : nq - l;
      std::memcpy(dst + l, tab + (yq - yk + b.w - 1) * W2 + (xq - xk + b.w - 1),
                  static_cast<size_t>(seg) * sizeof(float));
      l += seg;
    }
  }
}

// SSA: the bias blocks of every head and query block of a tile, (nh, nblk, nk, ldq) in slot 3,
// rebuilt only when the rectangle changes (all interior windows share one), cached per thread.
float* bias_blocks(const RelBias& rb, const TileDesc& t, int64_t ldq, Workspace& ws) {
  const int64_t nblk = (t.nq + kQB - 1) / kQB;
  float* bias = ws.get(3, t.nh * nblk * t.nk * ldq);
  const Workspace::Tag key = {reinterpret_cast<int64_t>(bias), reinterpret_cast<int64_t>(rb.tab),
                              rb.hstride, rb.w, rb.ty0, rb.tx0, rb.rh, rb.rw, t.nh};
  if (ws.tag != key) {
    for (int64_t h = 0; h < t.nh; ++h)
      for (int64_t bl = 0; bl < nblk; ++bl) {
        const int64_t q0 = bl * kQB, n = t.nq - q0 < kQB ? t.nq - q0 : kQB;
        fill_bias(rb.tab + h * rb.hstride, rb, q0, n, t.nk, bias + (h * nblk + bl) * t.nk * ldq,
                  ldq);
      }
    ws.tag = key;
  }
  return bias;
}

// One head, one block of nq <= 32 queries (IC = ceil(nq / 8) vectors).
template <typename T>
struct Block {
  const T* q;  // head's q rows: q + qoff[i]
  const int64_t* qoff;
  int64_t nq;
  const float* const* krow;
  const float* const* vrow;
  int64_t hoff;  // head's channel offset in the fp32 K / V rows
  int64_t nk, d;
  float scale;
  const float* bt;  // bias block or nullptr
  float *qt, *st, *ot;
  int64_t ldq;
  T* const* orow;  // output rows (head offset included)
};

template <int IC, typename T>
PM_AVX2_INLINE void run_block(const Block<T>& b) {
  pack_qt<T>(b.q, b.qoff, b.nq, b.d, b.scale, b.qt, b.ldq);
  __m256 m[IC], inv[IC];
  if (b.bt)
    scores<IC, true>(b.qt, b.ldq, b.krow, b.hoff, b.nk, b.d, b.bt, b.st, m);
  else
    scores<IC, false>(b.qt, b.ldq, b.krow, b.hoff, b.nk, b.d, nullptr, b.st, m);
  softmax_keys<IC>(b.st, b.ldq, b.nk, m, inv);
  pv<IC>(b.st, b.ldq, b.vrow, b.hoff, b.nk, b.d, inv, b.ot);
  write_rows<T>(b.ot, b.ldq, b.nq, b.d, b.orow);
}

// A tile without keys (a PCA sample without valid keys): its rows are 0, as in the other engines.
template <typename T>
void zero_rows(const TileDesc& t) {
  for (int64_t i = 0; i < t.nq; ++i)
    std::memset(static_cast<T*>(t.o) + t.ooff[i], 0, sizeof(T) * t.nh * t.d);
}

// The scratch: slots 0 Q^T, 1 scores, 2 O^T, 3 bias blocks, 4/5 fp32 K/V rows, 6 row pointers.
template <typename T>
PM_AVX2_TARGET void engine(const TileDesc& t, const RelBias* rb, Workspace& ws) {
  if (t.nq == 0) return;
  if (t.nk == 0) return zero_rows<T>(t);
  const int64_t d = t.d, nk = t.nk, nq = t.nq, C = t.nh * d;
  // Row pointers: K, V (fp32 copies) and the output rows.
  float* pbuf = ws.get(6, 2 * (2 * nk + kQB));  // 2 floats per pointer
  const float** krow = reinterpret_cast<const float**>(pbuf);
  const float** vrow = krow + nk;
  T** orow = reinterpret_cast<T**>(pbuf + 4 * nk);
  // K and V of all heads copied (bf16/fp16: widened) once per tile into rows of Cp = round8(C)
  // floats: whole aligned vector stores, the lanes past C zeros that are never read. fp32 is copied
  // too, though it could be read in place: the copy reads each row's k and v in address order,
  // which the hardware prefetcher follows, where the products read a head's d channels of every
  // row at a time. Measured on Zen 3, TSA 4096 x 20 tokens fp32, one thread: 26.6 ms read in place
  // (with the driver's prefetch), 21.0 ms copied (without it: run_tsa), 22.5 ms copied with it; a
  // tile already in L1 pays ~0.25 us of its ~2.6 us.
  const int64_t Cp = (C + 7) & ~int64_t{7};
  float* kf = ws.get(4, nk * Cp);
  float* vf = ws.get(5, nk * Cp);
  const T* kk = static_cast<const T*>(t.k);
  const T* vv = static_cast<const T*>(t.v);
  for (int64_t j = 0; j < nk; ++j) {
    const T* ks = kk + t.koff[j];
    const T* vs = vv + t.voff[j];
    float* kd = kf + j * Cp;
    float* vd = vf + j * Cp;
    int64_t x = 0;
    for (; x + 8 <= C; x += 8) {
      _mm256_store_ps(kd + x, load8(ks + x));
      _mm256_store_ps(vd + x, load8(vs + x));
    }
    if (x < C) {
      _mm256_store_ps(kd + x, load8(ks + x, C - x));
      _mm256_store_ps(vd + x, load8(vs + x, C - x));
    }
    krow[j] = kd, vrow[j] = vd;
  }
  const int64_t nblk = (nq + kQB - 1) / kQB;
  const int64_t ldq = nq >= kQB ? kQB : (nq + 7) & ~int64_t{7};
  Block<T> b{};
  b.krow = krow, b.vrow = vrow, b.nk = nk, b.d = d, b.scale = t.scale, b.ldq = ldq;
  b.qt = ws.get(0, d * ldq);
  b.st = ws.get(1, nk * ldq);
  b.ot = ws.get(2, d * ldq);
  b.orow = orow;
  float* bias = rb ? bias_blocks(*rb, t, ldq, ws) : nullptr;
  for (int64_t h = 0; h < t.nh; ++h) {
    b.hoff = h * d;
    b.q = static_cast<const T*>(t.q) + h * d;
    for (int64_t bl = 0; bl < nblk; ++bl) {
      const int64_t q0 = bl * kQB;
      b.nq = nq - q0 < kQB ? nq - q0 : kQB;
      b.qoff = t.qoff + q0;
      b.bt = bias ? bias + (h * nblk + bl) * nk * ldq : nullptr;
      for (int64_t i = 0; i < b.nq; ++i) orow[i] = static_cast<T*>(t.o) + t.ooff[q0 + i] + h * d;
      switch ((b.nq + 7) / 8) {
        case 1: run_block<1, T>(b); break;
        case 2: run_block<2, T>(b); break;
        case 3: run_block<3, T>(b); break;
        default: run_block<4, T>(b); break;
      }
    }
  }
}

}  // namespace

EngineFn avx2_engine(Dtype t) {
  if (!avx2::supported()) return nullptr;
  switch (t) {
    case Dtype::f32: return &engine<float>;
    case Dtype::bf16: return &engine<c10::BFloat16>;
    default: return &engine<c10::Half>;
  }
}

#else  // no x86-64 GCC/Clang: the portable engine only

EngineFn avx2_engine(Dtype) { return nullptr; }

#endif

}  // namespace priormotion::window_attention_detail
