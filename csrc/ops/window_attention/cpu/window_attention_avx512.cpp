// SPDX-License-Identifier: Apache-2.0
// AVX-512 and AMX engines of window_attention (see window_attention_tile.h for what a tile is).
//
// Built for baseline x86-64: every function that uses AVX-512/AMX carries a target attribute
// (PM_AVX512, PM_AMX) and is reached only through avx512_engine()/amx_bf16_engine(), which check
// the CPU (and, for AMX, the kernel's permission to use the tile state).
//
// AVX-512 engine, any dtype (bf16/fp16 widened to fp32 while packing). Queries in the 16 lanes;
// per head and block of up to 64 queries (4 zmm of lanes):
//   Q^T     the block's q rows transposed in registers (16 x 16 blocks), times the scale: (d, 64);
//   scores  S^T[j] = sum_c Q^T[c] * k[j][c], k broadcast straight from the key rows; register
//           blocks of 4 keys x 4 query vectors (16 accumulators, 8 loads per 16 FMAs); the bias
//           (SSA) is the accumulators' initial value;
//   softmax over keys = across vectors: running max, exp, sum and one vdivps per 16 queries are
//           all lane-wise; no horizontal reduction, no per-row scalar work;
//   P V     O^T[c] = sum_j P^T[j] * v[j][c], v broadcast straight from the value rows; register
//           blocks of 4 channels x 4 query vectors; scaled by 1/sum;
//   output  O^T transposed back in registers and written straight into the output rows.
// Every key is a real key (SSA regions and PCA's valid keys are separate tiles or compacted by the
// drivers), so there is no masking inside; padded query lanes compute garbage that is not stored.
// Why this layout: with keys in lanes (the obvious one, tried first), d = 16 gives one broadcast
// per FMA in P V and a horizontal max/sum per query row; FMAs with a memory operand run at
// ~1.4/cycle on this Xeon against 2/cycle from registers, and both costs went away here (PCA tile
// 57 -> 41 us).
// _mm512_dpbf16_ps was measured slower than widening bf16 and using FMAs here (one per ~2 cycles:
// 16 bf16 MACs/cycle against 32 fp32 MACs/cycle from two FMA ports), so bf16 products run either
// as fp32 FMAs or, from 32 keys on, on the AMX tile unit (the AMX engine, below).
#include "ops/window_attention/cpu/window_attention_tile.h"

#include <cmath>
#include <cstring>
#include <type_traits>

#if defined(__x86_64__) && defined(__GNUC__)
// GCC 12 warns about the deliberately undefined register in its own _mm512_undefined_* idiom.
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#include <cpuid.h>
#include <immintrin.h>
#include <sys/syscall.h>
#include <unistd.h>
#define PM_WA_AVX512 1
#else
#define PM_WA_AVX512 0
#endif

namespace priormotion::window_attention_detail {

#if PM_WA_AVX512
namespace {

#define PM_AVX512 __attribute__((target("avx512f,avx512bw,avx512vl,avx512dq,fma,f16c")))
#define PM_AVX512_INLINE PM_AVX512 inline __attribute__((always_inline))

constexpr int64_t kQB = 64;  // queries per block: 4 vectors of 16 lanes

struct F32 {
  using T = float;
};
struct BF16 {
  using T = uint16_t;
};
struct F16 {
  using T = uint16_t;
};

PM_AVX512_INLINE __mmask16 tail_mask(int64_t n) {
  return n >= 16 ? static_cast<__mmask16>(0xFFFF)
                 : n <= 0 ? static_cast<__mmask16>(0) : static_cast<__mmask16>((1u << n) - 1u);
}

// exp(s - max) for fp32, 16 lanes, given mlog = max * log2(e): y = s*log2(e) - mlog in one FMA
// (the rounding of mlog is common to a whole row and cancels in the normalisation), clamped to
// y >= -126, then 2^y = 2^f * 2^floor(y) with f = y - floor(y) in [0, 1) from vreduceps, 2^f by a
// degree-6 polynomial fitted here for minimal relative error on [0, 1) (1.9e-9 exact, ~1 ulp in
// fp32) and the power of two applied by vscalefps (which takes floor(y) itself). Measured against
// float64 exp(s - max): relative error <= 1.1e-6 where exp(s - max) >= 1e-6, i.e. for every weight
// that matters (session 21; the polynomial is within 8e-8, the rest is y's fp32 rounding, which
// grows with |y|: an earlier comment here said 2e-7). 10 vector uops. Below -87.3 (y < -126) the result is 2^-126 = 1.2e-38 instead of
// a denormal or 0: 1e-38 of the row's largest weight, and no denormal microcode assists (~100
// cycles each). NaN propagates (vmaxps returns its second operand when one is NaN).
PM_AVX512_INLINE __m512 exp_shifted(__m512 s, __m512 mlog) {
  const __m512 y = _mm512_max_ps(
      _mm512_set1_ps(-126.0f), _mm512_fmsub_ps(s, _mm512_set1_ps(1.44269504088896341f), mlog));
  const __m512 f = _mm512_reduce_ps(y, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
  __m512 p = _mm512_set1_ps(0x1.c72118p-13f);
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0x1.461956p-10f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0x1.3d28p-7f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0x1.c685p-5f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0x1.ebfd9ep-3f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0x1.62e42ap-1f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0f));
  return _mm512_scalef_ps(p, y);
}

template <class E>
PM_AVX512_INLINE __m512 load_f32(const typename E::T* p, __mmask16 m) {
  if constexpr (std::is_same_v<E, F32>) {
    return _mm512_maskz_loadu_ps(m, p);
  } else {
    const __m256i h = _mm256_maskz_loadu_epi16(m, p);
    if constexpr (std::is_same_v<E, BF16>)
      return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));
    else
      return _mm512_cvtph_ps(h);
  }
}

// fp32 -> bf16 bits, round to nearest even, NaN -> 0x7FC0 (c10::BFloat16's rounding), with
// AVX512F/BW alone: no AVX512-BF16 needed.
PM_AVX512_INLINE __m256i bf16_rne(__m512 v) {
  const __m512i b = _mm512_castps_si512(v);
  const __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(b, 16), _mm512_set1_epi32(1));
  __m512i r = _mm512_srli_epi32(
      _mm512_add_epi32(b, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF))), 16);
  r = _mm512_mask_mov_epi32(r, _mm512_cmp_ps_mask(v, v, _CMP_UNORD_Q), _mm512_set1_epi32(0x7FC0));
  return _mm512_cvtepi32_epi16(r);
}

// Round to E (RNE, like torch's .to(dtype)) and store the lanes of m.
template <class E>
PM_AVX512_INLINE void store_f32(typename E::T* p, __mmask16 m, __m512 v) {
  if constexpr (std::is_same_v<E, F32>) {
    _mm512_mask_storeu_ps(p, m, v);
  } else if constexpr (std::is_same_v<E, BF16>) {
    _mm256_mask_storeu_epi16(p, m, bf16_rne(v));
  } else {
    _mm256_mask_storeu_epi16(p, m,
                             _mm512_cvtps_ph(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
  }
}

// In-register transpose of a 16 x 16 block (rows r[i] -> columns r[c]): unpack pairs, shuffle
// quads within 128-bit lanes, then a 4 x 4 transpose of the lanes; 64 shuffles.
PM_AVX512_INLINE void transpose16(__m512 (&r)[16]) {
  __m512 t[16];
#pragma GCC unroll 8
  for (int i = 0; i < 8; ++i) {
    t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
    t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
  }
  // r[4g + k], lane L = column 4L + k of rows 4g .. 4g+3.
#pragma GCC unroll 4
  for (int g = 0; g < 4; ++g) {
    r[4 * g + 0] = _mm512_shuffle_ps(t[4 * g], t[4 * g + 2], 0x44);
    r[4 * g + 1] = _mm512_shuffle_ps(t[4 * g], t[4 * g + 2], 0xEE);
    r[4 * g + 2] = _mm512_shuffle_ps(t[4 * g + 1], t[4 * g + 3], 0x44);
    r[4 * g + 3] = _mm512_shuffle_ps(t[4 * g + 1], t[4 * g + 3], 0xEE);
  }
#pragma GCC unroll 4
  for (int k = 0; k < 4; ++k) {
    const __m512 v0 = _mm512_shuffle_f32x4(r[k], r[4 + k], 0x44);
    const __m512 v1 = _mm512_shuffle_f32x4(r[k], r[4 + k], 0xEE);
    const __m512 v2 = _mm512_shuffle_f32x4(r[8 + k], r[12 + k], 0x44);
    const __m512 v3 = _mm512_shuffle_f32x4(r[8 + k], r[12 + k], 0xEE);
    t[k] = _mm512_shuffle_f32x4(v0, v2, 0x88);       // column k
    t[4 + k] = _mm512_shuffle_f32x4(v0, v2, 0xDD);   // column 4 + k
    t[8 + k] = _mm512_shuffle_f32x4(v1, v3, 0x88);   // column 8 + k
    t[12 + k] = _mm512_shuffle_f32x4(v1, v3, 0xDD);  // column 12 + k
  }
#pragma GCC unroll 16
  for (int i = 0; i < 16; ++i) r[i] = t[i];
}

// Q^T of one head and block: qt[c * ldq + i] = scale * q[i][c] for the nq rows at
// q + qoff[i] (head offset included), c < d; lanes nq .. ldq-1 are 0.
template <class E>
PM_AVX512_INLINE void pack_qt(const typename E::T* q, const int64_t* qoff, int64_t nq, int64_t d,
                              float scale, float* qt, int64_t ldq) {
  const __m512 vs = _mm512_set1_ps(scale);
  for (int64_t i0 = 0; i0 < ldq; i0 += 16) {
    const int64_t nv = nq - i0;
    for (int64_t c0 = 0; c0 < d; c0 += 16) {
      const __mmask16 m = tail_mask(d - c0);
      __m512 r[16];
#pragma GCC unroll 16
      for (int l = 0; l < 16; ++l)
        r[l] = l < nv ? load_f32<E>(q + qoff[i0 + l] + c0, m) : _mm512_setzero_ps();
      transpose16(r);
      const int64_t nc = d - c0 < 16 ? d - c0 : 16;
      for (int64_t c = 0; c < nc; ++c)
        _mm512_store_ps(qt + (c0 + c) * ldq + i0, _mm512_mul_ps(r[c], vs));
    }
  }
}

// O^T (d x ldq, fp32) of one head and block back to the nq output rows at orow[i] (+ head),
// each query (lane) times inv[lane] when inv is given.
template <class E>
PM_AVX512_INLINE void write_rows(const float* ot, int64_t ldq, int64_t nq, int64_t d,
                                 typename E::T* const* orow, const float* inv = nullptr) {
  for (int64_t i0 = 0; i0 < nq; i0 += 16) {
    const int64_t nv = nq - i0 < 16 ? nq - i0 : 16;
    const __m512 iv = inv ? _mm512_load_ps(inv + i0) : _mm512_set1_ps(1.0f);
    for (int64_t c0 = 0; c0 < d; c0 += 16) {
      const int64_t nc = d - c0;
      __m512 r[16];
#pragma GCC unroll 16
      for (int c = 0; c < 16; ++c)
        r[c] = c < nc ? _mm512_mul_ps(_mm512_load_ps(ot + (c0 + c) * ldq + i0), iv)
                      : _mm512_setzero_ps();
      transpose16(r);
      const __mmask16 m = tail_mask(nc);
      for (int64_t l = 0; l < nv; ++l) store_f32<E>(orow[i0 + l] + c0, m, r[l]);
    }
  }
}

// ----------------------------------------------------------------------------------------------
// Scores: S^T[j] (IC vectors of 16 queries) for JR keys j0 .. j0+JR-1; m = running lane max.
// krow[j] + hoff: key j's d channels (fp32); bt: the bias block (nk x ldq) or nullptr.
// ----------------------------------------------------------------------------------------------
template <int JR, int IC, bool BIAS>
PM_AVX512_INLINE void qk_keys(const float* qt, int64_t ldq, const float* const* krow, int64_t hoff,
                              int64_t j0, int64_t d, const float* bt, float* st, __m512 (&m)[IC]) {
  __m512 acc[JR][IC];
  const float* kr[JR];
#pragma GCC unroll 12
  for (int jr = 0; jr < JR; ++jr) {
    kr[jr] = krow[j0 + jr] + hoff;
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic)
      acc[jr][ic] = BIAS ? _mm512_load_ps(bt + (j0 + jr) * ldq + 16 * ic) : _mm512_setzero_ps();
  }
  for (int64_t c = 0; c < d; ++c) {
    __m512 q[IC];
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) q[ic] = _mm512_load_ps(qt + c * ldq + 16 * ic);
#pragma GCC unroll 12
    for (int jr = 0; jr < JR; ++jr) {
      const __m512 kb = _mm512_set1_ps(kr[jr][c]);
#pragma GCC unroll 4
      for (int ic = 0; ic < IC; ++ic) acc[jr][ic] = _mm512_fmadd_ps(q[ic], kb, acc[jr][ic]);
    }
  }
#pragma GCC unroll 12
  for (int jr = 0; jr < JR; ++jr)
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) {
      _mm512_store_ps(st + (j0 + jr) * ldq + 16 * ic, acc[jr][ic]);
      m[ic] = _mm512_max_ps(m[ic], acc[jr][ic]);
    }
}

// Key blocks for IC query vectors: JR keys per block (JR x IC <= 16 accumulators), then the tail.
template <int IC>
constexpr int key_block() {
  return IC == 4 ? 4 : IC == 3 ? 5 : 8;
}

template <int JR, int IC, bool BIAS>
PM_AVX512_INLINE void qk_tail(int64_t rem, const float* qt, int64_t ldq, const float* const* krow,
                              int64_t hoff, int64_t j0, int64_t d, const float* bt, float* st,
                              __m512 (&m)[IC]) {
  if (rem == JR) {
    qk_keys<JR, IC, BIAS>(qt, ldq, krow, hoff, j0, d, bt, st, m);
  } else if constexpr (JR > 1) {
    qk_tail<JR - 1, IC, BIAS>(rem, qt, ldq, krow, hoff, j0, d, bt, st, m);
  }
}

template <int IC, bool BIAS>
PM_AVX512_INLINE void scores(const float* qt, int64_t ldq, const float* const* krow, int64_t hoff,
                             int64_t nk, int64_t d, const float* bt, float* st, __m512 (&m)[IC]) {
  constexpr int JR = key_block<IC>();
#pragma GCC unroll 4
  for (int ic = 0; ic < IC; ++ic) m[ic] = _mm512_set1_ps(-INFINITY);
  int64_t j = 0;
  for (; j + JR <= nk; j += JR) qk_keys<JR, IC, BIAS>(qt, ldq, krow, hoff, j, d, bt, st, m);
  if (j < nk) qk_tail<JR - 1, IC, BIAS>(nk - j, qt, ldq, krow, hoff, j, d, bt, st, m);
}

// P^T = exp(S^T - max) in place and, with INV, inv = 1 / (sum over keys), all lane-wise.
template <int IC, bool INV = true>
PM_AVX512_INLINE void softmax_keys(float* st, int64_t ldq, int64_t nk, const __m512 (&m)[IC],
                                   __m512 (&inv)[IC]) {
  __m512 sum[IC], mlog[IC];
#pragma GCC unroll 4
  for (int ic = 0; ic < IC; ++ic) {
    sum[ic] = _mm512_setzero_ps();
    mlog[ic] = _mm512_mul_ps(m[ic], _mm512_set1_ps(1.44269504088896341f));
  }
  for (int64_t j = 0; j < nk; ++j)
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) {
      float* s = st + j * ldq + 16 * ic;
      const __m512 p = exp_shifted(_mm512_load_ps(s), mlog[ic]);
      _mm512_store_ps(s, p);
      if constexpr (INV) sum[ic] = _mm512_add_ps(sum[ic], p);
    }
  if constexpr (INV)
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) inv[ic] = _mm512_div_ps(_mm512_set1_ps(1.0f), sum[ic]);
}

// ----------------------------------------------------------------------------------------------
// P V: O^T[c0 .. c0+CR-1] (IC vectors each) = sum_j P^T[j] * v[j][c], times inv; vrow[j] + voff0:
// value j's channel c0 (fp32).
// ----------------------------------------------------------------------------------------------
template <int CR, int IC>
PM_AVX512_INLINE void pv_chans(const float* pt, int64_t ldq, const float* const* vrow,
                               int64_t voff0, int64_t nk, const __m512 (&inv)[IC], float* ot) {
  __m512 acc[CR][IC];
#pragma GCC unroll 16
  for (int cr = 0; cr < CR; ++cr)
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) acc[cr][ic] = _mm512_setzero_ps();
  for (int64_t j = 0; j < nk; ++j) {
    __m512 p[IC];
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) p[ic] = _mm512_load_ps(pt + j * ldq + 16 * ic);
    const float* vr = vrow[j] + voff0;
#pragma GCC unroll 16
    for (int cr = 0; cr < CR; ++cr) {
      const __m512 vb = _mm512_set1_ps(vr[cr]);
#pragma GCC unroll 4
      for (int ic = 0; ic < IC; ++ic) acc[cr][ic] = _mm512_fmadd_ps(p[ic], vb, acc[cr][ic]);
    }
  }
#pragma GCC unroll 16
  for (int cr = 0; cr < CR; ++cr)
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic)
      _mm512_store_ps(ot + cr * ldq + 16 * ic, _mm512_mul_ps(acc[cr][ic], inv[ic]));
}

template <int IC>
constexpr int chan_block() {
  return IC == 4 ? 4 : IC == 3 ? 5 : IC == 2 ? 8 : 12;
}

template <int CR, int IC>
PM_AVX512_INLINE void pv_tail(int64_t rem, const float* pt, int64_t ldq, const float* const* vrow,
                              int64_t voff0, int64_t nk, const __m512 (&inv)[IC], float* ot) {
  if (rem == CR) {
    pv_chans<CR, IC>(pt, ldq, vrow, voff0, nk, inv, ot);
  } else if constexpr (CR > 1) {
    pv_tail<CR - 1, IC>(rem, pt, ldq, vrow, voff0, nk, inv, ot);
  }
}

template <int IC>
PM_AVX512_INLINE void pv(const float* pt, int64_t ldq, const float* const* vrow, int64_t hoff,
                         int64_t nk, int64_t d, const __m512 (&inv)[IC], float* ot) {
  constexpr int CR = chan_block<IC>();
  int64_t c = 0;
  for (; c + CR <= d; c += CR) pv_chans<CR, IC>(pt, ldq, vrow, hoff + c, nk, inv, ot + c * ldq);
  if (c < d) pv_tail<CR - 1, IC>(d - c, pt, ldq, vrow, hoff + c, nk, inv, ot + c * ldq);
}

// ----------------------------------------------------------------------------------------------
// SSA bias of one head and query block, transposed like the scores: bt[j * ldq + l] =
// tab[(yq - yk + w - 1) * (2w - 1) + (xq - xk + w - 1)] for query q0 + l and key j of the
// rectangle (row-major, rw wide); along a row of queries the table index runs contiguously, so
// the block is rows of masked copies. Lanes past nq are 0.
// ----------------------------------------------------------------------------------------------
PM_AVX512_INLINE void fill_bias(const float* tab, const RelBias& b, int64_t q0, int64_t nq,
                                int64_t nk, float* bt, int64_t ldq) {
  const int64_t W2 = 2 * b.w - 1;
  for (int64_t j = 0; j < nk; ++j) {
    const int64_t yk = j / b.rw, xk = j % b.rw;  // rectangle-relative: offsets cancel
    float* dst = bt + j * ldq;
    for (int64_t l = nq; l < ldq; l += 16)
      _mm512_mask_storeu_ps(dst + l, tail_mask(ldq - l), _mm512_setzero_ps());
    for (int64_t l = 0; l < nq;) {
      const int64_t i = q0 + l, yq = i / b.rw, xq = i % b.rw;
      const int64_t seg = b.rw - xq < nq - l ? b.rw - xq : nq - l;
      const float* src = tab + (yq - yk + b.w - 1) * W2 + (xq - xk + b.w - 1);
      for (int64_t x = 0; x < seg; x += 16) {
        const __mmask16 m = tail_mask(seg - x);
        _mm512_mask_storeu_ps(dst + l + x, m, _mm512_maskz_loadu_ps(m, src + x));
      }
      l += seg;
    }
  }
}

// SSA: the bias blocks of every head and query block of a tile, (nh, nblk, nk, ldq) in slot 3,
// rebuilt only when the rectangle changes (all interior windows share one): index arithmetic on
// the (2w-1)^2 table, cached per thread.
PM_AVX512 float* bias_blocks(const RelBias& rb, const TileDesc& t, int64_t ldq, Workspace& ws) {
  const int64_t nblk = (t.nq + kQB - 1) / kQB;
  float* bias = ws.get(3, t.nh * nblk * t.nk * ldq);
  const Workspace::Tag key = {reinterpret_cast<int64_t>(bias), reinterpret_cast<int64_t>(rb.tab),
                              rb.hstride, rb.w, rb.ty0, rb.tx0, rb.rh, rb.rw, t.nh};
  if (ws.tag != key) {
    for (int64_t h = 0; h < t.nh; ++h)
      for (int64_t bl = 0; bl < nblk; ++bl) {
        const int64_t q0 = bl * kQB, n = t.nq - q0 < kQB ? t.nq - q0 : kQB;
        fill_bias(rb.tab + h * rb.hstride, rb, q0, n, t.nk,
                  bias + (h * nblk + bl) * t.nk * ldq, ldq);
      }
    ws.tag = key;
  }
  return bias;
}

// One head, one block of nq <= 64 queries (IC = ceil(nq / 16) vectors).
struct Block {
  const void* q;  // head's q rows: q + qoff[i]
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
  void* const* orow;  // output rows (head offset included)
};

template <int IC, class E>
PM_AVX512_INLINE void run_block(const Block& b) {
  pack_qt<E>(static_cast<const typename E::T*>(b.q), b.qoff, b.nq, b.d, b.scale, b.qt, b.ldq);
  __m512 m[IC], inv[IC];
  if (b.bt)
    scores<IC, true>(b.qt, b.ldq, b.krow, b.hoff, b.nk, b.d, b.bt, b.st, m);
  else
    scores<IC, false>(b.qt, b.ldq, b.krow, b.hoff, b.nk, b.d, nullptr, b.st, m);
  softmax_keys<IC>(b.st, b.ldq, b.nk, m, inv);
  pv<IC>(b.st, b.ldq, b.vrow, b.hoff, b.nk, b.d, inv, b.ot);
  write_rows<E>(b.ot, b.ldq, b.nq, b.d, reinterpret_cast<typename E::T* const*>(b.orow));
}

template <class E>
void zero_rows(const TileDesc& t) {
  for (int64_t i = 0; i < t.nq; ++i)
    std::memset(static_cast<typename E::T*>(t.o) + t.ooff[i], 0,
                sizeof(typename E::T) * t.nh * t.d);
}

// The scratch: slots 0 q^T, 1 scores, 2 O^T, 3 bias blocks, 4/5 fp32 K/V rows (bf16/fp16 input),
// 6 row pointers.
template <class E>
PM_AVX512 void engine(const TileDesc& t, const RelBias* rb, Workspace& ws) {
  if (t.nq == 0) return;
  if (t.nk == 0) return zero_rows<E>(t);
  const int64_t d = t.d, nk = t.nk, nq = t.nq, C = t.nh * d;
  // Row pointers: K, V (fp32) and the output rows.
  float* pbuf = ws.get(6, 2 * (2 * nk + kQB));  // 2 floats per pointer
  const float** krow = reinterpret_cast<const float**>(pbuf);
  const float** vrow = krow + nk;
  void** orow = reinterpret_cast<void**>(pbuf + 4 * nk);
  if constexpr (std::is_same_v<E, F32>) {
    for (int64_t j = 0; j < nk; ++j)
      krow[j] = static_cast<const float*>(t.k) + t.koff[j],
      vrow[j] = static_cast<const float*>(t.v) + t.voff[j];
  } else {
    float* kf = ws.get(4, nk * C);
    float* vf = ws.get(5, nk * C);
    const auto* kk = static_cast<const typename E::T*>(t.k);
    const auto* vv = static_cast<const typename E::T*>(t.v);
    for (int64_t j = 0; j < nk; ++j) {
      for (int64_t x = 0; x < C; x += 16) {
        const __mmask16 m = tail_mask(C - x);
        _mm512_mask_storeu_ps(kf + j * C + x, m, load_f32<E>(kk + t.koff[j] + x, m));
        _mm512_mask_storeu_ps(vf + j * C + x, m, load_f32<E>(vv + t.voff[j] + x, m));
      }
      krow[j] = kf + j * C, vrow[j] = vf + j * C;
    }
  }
  const int64_t nblk = (nq + kQB - 1) / kQB;
  const int64_t ldq = nq >= kQB ? kQB : (nq + 15) & ~int64_t{15};
  Block b{};
  b.krow = krow, b.vrow = vrow, b.nk = nk, b.d = d, b.scale = t.scale, b.ldq = ldq;
  b.qt = ws.get(0, d * ldq);
  b.st = ws.get(1, nk * ldq);
  b.ot = ws.get(2, d * ldq);
  b.orow = orow;
  float* bias = rb ? bias_blocks(*rb, t, ldq, ws) : nullptr;
  for (int64_t h = 0; h < t.nh; ++h) {
    b.hoff = h * d;
    b.q = static_cast<const typename E::T*>(t.q) + h * d;
    for (int64_t bl = 0; bl < nblk; ++bl) {
      const int64_t q0 = bl * kQB;
      b.nq = nq - q0 < kQB ? nq - q0 : kQB;
      b.qoff = t.qoff + q0;
      b.bt = bias ? bias + (h * nblk + bl) * nk * ldq : nullptr;
      for (int64_t i = 0; i < b.nq; ++i)
        orow[i] = static_cast<typename E::T*>(t.o) + t.ooff[q0 + i] + h * d;
      switch ((b.nq + 15) / 16) {
        case 1: run_block<1, E>(b); break;
        case 2: run_block<2, E>(b); break;
        case 3: run_block<3, E>(b); break;
        default: run_block<4, E>(b); break;
      }
    }
  }
}


// ----------------------------------------------------------------------------------------------
// AMX engine (bf16 inputs, even head dim): the two products on the tile unit, the softmax as in
// the AVX-512 engine. One tile config for the whole call: every tile 16 rows x 64 bytes.
//   scores  C (16 keys x 16 queries, fp32) += A (16 keys x 32 channels, bf16: K rows packed,
//           zero-padded) . B (16 channel pairs x 16 queries: Q^T as pairs, the VNNI layout) =
//           S^T, the layout of the softmax phase; 4096 MACs per TDPBF16PS at d = 16;
//   P V     C (16 channels x 16 queries) += A (16 channels x 32 keys: V^T) . B (16 key pairs x
//           16 queries: P^T rounded to bf16, as pairs) = O^T.
// Padding (keys to 16/32, channels to 32) is zeros in every packed operand, so padded lanes add
// exact zeros. Measured here: a 16 x 16 x 16 score block (2 tile loads, dot, tile store) in 11 ns
// against 56 ns as 256 FMAs.
// ----------------------------------------------------------------------------------------------
#define PM_AMX                                                                               \
  __attribute__((target(                                                                     \
      "amx-tile,amx-bf16,avx512f,avx512bw,avx512vl,avx512dq,avx512bf16,fma,f16c")))

struct alignas(64) TileConfig {
  uint8_t palette, start_row, reserved[14];
  uint16_t colsb[16];
  uint8_t rows[16];
};

inline int64_t round_up(int64_t n, int64_t m) { return (n + m - 1) / m * m; }

// Rows j < nk of the d bf16 channels at src + off[j] into dst (rows16 x ld, zero-padded).
PM_AVX512_INLINE void pack_rows_bf16(const uint16_t* src, const int64_t* off, int64_t nk,
                                     int64_t d, int64_t rows, uint16_t* dst, int64_t ld) {
  for (int64_t j = 0; j < rows; ++j)
    for (int64_t c = 0; c < ld; c += 32) {
      const __mmask32 m = j < nk ? (d - c >= 32 ? ~__mmask32{0}
                                                : d - c <= 0 ? __mmask32{0}
                                                             : (__mmask32{1} << (d - c)) - 1)
                                 : __mmask32{0};
      _mm512_storeu_si512(dst + j * ld + c,
                          _mm512_maskz_loadu_epi16(m, src + (j < nk ? off[j] : 0) + c));
    }
}

// bf16 16 x 16 block transpose through fp32 (exact: bf16 -> fp32 is a shift).
PM_AVX512_INLINE void transpose16_bf16(const uint16_t* const* rows, int nv, int64_t c0, __mmask16 m,
                                       uint16_t* dst, int64_t ld) {
  __m512 r[16];
#pragma GCC unroll 16
  for (int l = 0; l < 16; ++l)
    r[l] = l < nv ? load_f32<BF16>(rows[l] + c0, m) : _mm512_setzero_ps();
  transpose16(r);
#pragma GCC unroll 16
  for (int c = 0; c < 16; ++c)
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(dst + c * ld),
                        _mm512_cvtepi32_epi16(_mm512_srli_epi32(_mm512_castps_si512(r[c]), 16)));
}

// fp32 -> bf16 (RNE, vcvtneps2bf16), zero-extended into the low half of each dword.
PM_AMX inline __attribute__((always_inline)) __m512i bf16_dwords(__m512 v) {
  return _mm512_cvtepu16_epi32((__m256i)_mm512_cvtneps_pbh(v));
}

struct AmxBlock {
  const uint16_t* q;  // head's q rows: q + qoff[i]
  const int64_t* qoff;
  int64_t nq, nk, d, dk;  // dk: channels padded to 32
  float scale;
  const uint16_t* kp;  // (round16(nk), dk) bf16 K rows
  const uint16_t* vt;  // (round16(d), round32(nk)) bf16 V^T
  int64_t ldv;
  const float* bt;  // bias block (nk x ldq) or nullptr
  uint32_t* qtv;    // (dk/2, ldq) Q^T pairs
  float* st;        // (round16(nk), ldq)
  uint32_t* ptv;    // (round32(nk)/2, ldq) P^T pairs
  float *ot, *inv;  // (round16(d), ldq), (ldq,)
  int64_t ldq;
  uint16_t* const* orow;
};

template <int IC>
PM_AMX void amx_block(const AmxBlock& b) {
  const int64_t ldq = b.ldq, nk = b.nk, nk16 = round_up(nk, 16), nk32 = round_up(nk, 32);
  // Q^T as channel pairs: lanes = queries, one dword = (q[2p], q[2p+1]).
  for (int ic = 0; ic < IC; ++ic) {
    const int64_t nv = b.nq - 16 * ic;
    for (int64_t p0 = 0; p0 < b.dk / 2; p0 += 16) {
      const int64_t np = b.d / 2 - p0;
      const __mmask16 m = tail_mask(np);
      __m512 r[16];
#pragma GCC unroll 16
      for (int l = 0; l < 16; ++l)
        r[l] = l < nv ? _mm512_castsi512_ps(_mm512_maskz_loadu_epi32(
                            m, b.q + b.qoff[16 * ic + l] + 2 * p0))
                      : _mm512_setzero_ps();
      transpose16(r);
#pragma GCC unroll 16
      for (int p = 0; p < 16; ++p)
        _mm512_store_ps(reinterpret_cast<float*>(b.qtv + (p0 + p) * ldq + 16 * ic), r[p]);
    }
  }
  // S^T = K Q^T (unscaled), 16 keys x 16 queries per tile: up to 4 key blocks in flight (C in
  // tmm2-5, K alternating between tmm0 and tmm6, Q^T in tmm1), since each dot waits ~16 cycles.
  for (int ic = 0; ic < IC; ++ic)
    for (int64_t jb = 0; jb < nk16; jb += 64) {
      const int64_t nb = (nk16 - jb) / 16;
      const uint16_t* kp = b.kp + jb * b.dk;
      const int64_t kb = 16 * b.dk, ks2 = b.dk * 2;
      _tile_zero(2);
      if (nb > 1) _tile_zero(3);
      if (nb > 2) _tile_zero(4);
      if (nb > 3) _tile_zero(5);
      for (int64_t ks = 0; ks < b.dk; ks += 32) {
        _tile_loadd(1, b.qtv + (ks / 2) * ldq + 16 * ic, ldq * 4);
        _tile_loadd(0, kp + ks, ks2);
        _tile_dpbf16ps(2, 0, 1);
        if (nb > 1) {
          _tile_loadd(6, kp + kb + ks, ks2);
          _tile_dpbf16ps(3, 6, 1);
        }
        if (nb > 2) {
          _tile_loadd(0, kp + 2 * kb + ks, ks2);
          _tile_dpbf16ps(4, 0, 1);
        }
        if (nb > 3) {
          _tile_loadd(6, kp + 3 * kb + ks, ks2);
          _tile_dpbf16ps(5, 6, 1);
        }
      }
      float* st = b.st + jb * ldq + 16 * ic;
      _tile_stored(2, st, ldq * 4);
      if (nb > 1) _tile_stored(3, st + 16 * ldq, ldq * 4);
      if (nb > 2) _tile_stored(4, st + 32 * ldq, ldq * 4);
      if (nb > 3) _tile_stored(5, st + 48 * ldq, ldq * 4);
    }
  // t = scale * s (+ bias), lane-wise max over keys.
  __m512 m[IC], sum[IC], inv[IC];
  const __m512 vs = _mm512_set1_ps(b.scale);
#pragma GCC unroll 4
  for (int ic = 0; ic < IC; ++ic) m[ic] = _mm512_set1_ps(-INFINITY), sum[ic] = _mm512_setzero_ps();
  for (int64_t j = 0; j < nk; ++j)
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) {
      float* s = b.st + j * ldq + 16 * ic;
      const __m512 x = _mm512_load_ps(s);
      const __m512 t = b.bt ? _mm512_fmadd_ps(x, vs, _mm512_load_ps(b.bt + j * ldq + 16 * ic))
                            : _mm512_mul_ps(x, vs);
      _mm512_store_ps(s, t);
      m[ic] = _mm512_max_ps(m[ic], t);
    }
  // P^T = exp(t - max) in place (fp32), then rounded to bf16 and stored as key pairs, the sums
  // taken over the rounded values (P V / sum stays a convex combination of the values).
  softmax_keys<IC, false>(b.st, ldq, nk, m, inv);
  for (int64_t jp = 0; jp < nk32 / 2; ++jp) {
    const int64_t j0 = 2 * jp, j1 = 2 * jp + 1;
#pragma GCC unroll 4
    for (int ic = 0; ic < IC; ++ic) {
      const __m512i lo = j0 < nk ? bf16_dwords(_mm512_load_ps(b.st + j0 * ldq + 16 * ic))
                                 : _mm512_setzero_si512();
      const __m512i hi = j1 < nk ? _mm512_slli_epi32(
                                       bf16_dwords(_mm512_load_ps(b.st + j1 * ldq + 16 * ic)), 16)
                                 : _mm512_setzero_si512();
      sum[ic] = _mm512_add_ps(sum[ic], _mm512_add_ps(_mm512_castsi512_ps(_mm512_slli_epi32(lo, 16)),
                                                     _mm512_castsi512_ps(hi)));
      _mm512_store_si512(b.ptv + jp * ldq + 16 * ic, _mm512_or_si512(lo, hi));
    }
  }
#pragma GCC unroll 4
  for (int ic = 0; ic < IC; ++ic)
    _mm512_store_ps(b.inv + 16 * ic, _mm512_div_ps(_mm512_set1_ps(1.0f), sum[ic]));
  // O^T = V^T P^T, 16 channels x 16 queries per tile, 32 keys per dot; one accumulator per
  // query vector in flight (tmm2-5), V^T in tmm0, P^T alternating between tmm1 and tmm6.
  for (int64_t c0 = 0; c0 < b.d; c0 += 16) {
    _tile_zero(2);
    if constexpr (IC > 1) _tile_zero(3);
    if constexpr (IC > 2) _tile_zero(4);
    if constexpr (IC > 3) _tile_zero(5);
    for (int64_t k0 = 0; k0 < nk32; k0 += 32) {
      const uint32_t* pt = b.ptv + (k0 / 2) * ldq;
      _tile_loadd(0, b.vt + c0 * b.ldv + k0, b.ldv * 2);
      _tile_loadd(1, pt, ldq * 4);
      _tile_dpbf16ps(2, 0, 1);
      if constexpr (IC > 1) {
        _tile_loadd(6, pt + 16, ldq * 4);
        _tile_dpbf16ps(3, 0, 6);
      }
      if constexpr (IC > 2) {
        _tile_loadd(1, pt + 32, ldq * 4);
        _tile_dpbf16ps(4, 0, 1);
      }
      if constexpr (IC > 3) {
        _tile_loadd(6, pt + 48, ldq * 4);
        _tile_dpbf16ps(5, 0, 6);
      }
    }
    float* ot = b.ot + c0 * ldq;
    _tile_stored(2, ot, ldq * 4);
    if constexpr (IC > 1) _tile_stored(3, ot + 16, ldq * 4);
    if constexpr (IC > 2) _tile_stored(4, ot + 32, ldq * 4);
    if constexpr (IC > 3) _tile_stored(5, ot + 48, ldq * 4);
  }
  write_rows<BF16>(b.ot, ldq, b.nq, b.d, b.orow, b.inv);
}

// Scratch: slots 0 Q^T pairs, 1 scores, 2 O^T, 3 bias blocks, 4 packed K, 5 V^T, 6 P^T pairs and
// row pointers, 7 inv.
PM_AMX void engine_amx(const TileDesc& t, const RelBias* rb, Workspace& ws) {
  if (t.nq == 0) return;
  if (t.nk == 0) return zero_rows<BF16>(t);
  const int64_t d = t.d, nk = t.nk, nq = t.nq, nh = t.nh;
  const int64_t nk16 = round_up(nk, 16), nk32 = round_up(nk, 32), dk = round_up(d, 32),
                d16 = round_up(d, 16);
  const int64_t nblk = (nq + kQB - 1) / kQB, ldq = nq >= kQB ? kQB : round_up(nq, 16);
  const auto* k = static_cast<const uint16_t*>(t.k);
  const auto* v = static_cast<const uint16_t*>(t.v);
  // Per head: K rows (nk16 x dk) and V^T (d16 x nk32), bf16, zero-padded.
  auto* kp = reinterpret_cast<uint16_t*>(ws.get(4, nh * nk16 * dk / 2 + 32));
  auto* vt = reinterpret_cast<uint16_t*>(ws.get(5, nh * d16 * nk32 / 2 + 32));
  for (int64_t h = 0; h < nh; ++h) {
    pack_rows_bf16(k + h * d, t.koff, nk, d, nk16, kp + h * nk16 * dk, dk);
    uint16_t* vh = vt + h * d16 * nk32;
    for (int64_t j0 = 0; j0 < nk32; j0 += 16) {
      const uint16_t* rows[16];
      const int nv = static_cast<int>(nk - j0 < 0 ? 0 : nk - j0 < 16 ? nk - j0 : 16);
      for (int l = 0; l < nv; ++l) rows[l] = v + t.voff[j0 + l] + h * d;
      for (int64_t c0 = 0; c0 < d16; c0 += 16)
        transpose16_bf16(rows, nv, c0, tail_mask(d - c0), vh + c0 * nk32 + j0, nk32);
    }
  }
  AmxBlock b{};
  b.nk = nk, b.d = d, b.dk = dk, b.scale = t.scale, b.ldv = nk32, b.ldq = ldq;
  b.qtv = reinterpret_cast<uint32_t*>(ws.get(0, dk / 2 * ldq));
  b.st = ws.get(1, nk16 * ldq);
  b.ot = ws.get(2, d16 * ldq);
  float* pbuf = ws.get(6, nk32 / 2 * ldq + 2 * kQB + 16);
  b.ptv = reinterpret_cast<uint32_t*>(pbuf);
  auto** orow = reinterpret_cast<uint16_t**>(pbuf + nk32 / 2 * ldq + 16);  // 64-byte aligned
  b.orow = orow;
  b.inv = ws.get(7, ldq);
  float* bias = rb ? bias_blocks(*rb, t, ldq, ws) : nullptr;
  TileConfig cfg{};
  cfg.palette = 1;
  for (int i = 0; i < 7; ++i) cfg.rows[i] = 16, cfg.colsb[i] = 64;
  _tile_loadconfig(&cfg);
  for (int64_t h = 0; h < nh; ++h) {
    b.kp = kp + h * nk16 * dk;
    b.vt = vt + h * d16 * nk32;
    b.q = static_cast<const uint16_t*>(t.q) + h * d;
    for (int64_t bl = 0; bl < nblk; ++bl) {
      const int64_t q0 = bl * kQB;
      b.nq = nq - q0 < kQB ? nq - q0 : kQB;
      b.qoff = t.qoff + q0;
      b.bt = bias ? bias + (h * nblk + bl) * nk * ldq : nullptr;
      for (int64_t i = 0; i < b.nq; ++i)
        orow[i] = static_cast<uint16_t*>(t.o) + t.ooff[q0 + i] + h * d;
      switch ((b.nq + 15) / 16) {
        case 1: amx_block<1>(b); break;
        case 2: amx_block<2>(b); break;
        case 3: amx_block<3>(b); break;
        default: amx_block<4>(b); break;
      }
    }
  }
  _tile_release();
}

// AMX needs the CPU (CPUID: AMX-TILE, AMX-BF16, AVX512-BF16) and the kernel's permission for the
// tile state (arch_prctl ARCH_REQ_XCOMP_PERM), asked once per process.
bool amx_usable() {
  static const bool yes = [] {
    unsigned a, b, c, d;
    if (!__get_cpuid_count(7, 0, &a, &b, &c, &d)) return false;
    const bool tile = (d >> 24) & 1, bf16 = (d >> 22) & 1;
    if (!__get_cpuid_count(7, 1, &a, &b, &c, &d)) return false;
    const bool avx512bf16 = (a >> 5) & 1;
    if (!(tile && bf16 && avx512bf16)) return false;
    constexpr long kReqXcompPerm = 0x1023, kXtileData = 18;
    return syscall(SYS_arch_prctl, kReqXcompPerm, kXtileData) == 0;
  }();
  return yes;
}

bool cpu_has_avx512() {
  static const bool yes = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
                          __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512dq");
  return yes;
}

}  // namespace

EngineFn avx512_engine(Dtype t) {
  if (!cpu_has_avx512()) return nullptr;
  switch (t) {
    case Dtype::f32: return &engine<F32>;
    case Dtype::bf16: return &engine<BF16>;
    default: return &engine<F16>;
  }
}

EngineFn amx_bf16_engine() { return cpu_has_avx512() && amx_usable() ? &engine_amx : nullptr; }

#else  // no x86-64 GCC/Clang: the portable engine only

EngineFn avx512_engine(Dtype) { return nullptr; }
EngineFn amx_bf16_engine() { return nullptr; }

#endif

}  // namespace priormotion::window_attention_detail
