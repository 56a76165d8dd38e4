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
// GEMM: a register-blocked micro-kernel, 6 tiles x 64 output channels on AVX-512 (24 accumulators)
// or 6 x 16 on AVX2 (12 of its 16 registers), the V values broadcast from memory, U rows loaded
// once per k; it runs near the FMA peak (about the rate of oneDNN's direct convolution), so the 4x
// fewer multiplies are ~4x less GEMM time. The kernels are winograd_f32_kernels.inc, compiled once
// per vector width (16 lanes AVX-512, 8 lanes AVX2); the caller picks the width (StepArgs::isa).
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
#include "ops/sgru_step/cpu/sgru_math_avx2.h"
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
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

struct Geometry {
  int64_t H, W, tiles_y, tiles_x, tiles;
};

// Per-thread scratch of V and M, 64-byte aligned, kept between calls.
float* scratch(size_t floats) {
  thread_local std::vector<float> buf;
  if (buf.size() < floats + 16) buf.resize(floats + 16);
  const uintptr_t p = reinterpret_cast<uintptr_t>(buf.data());
  return reinterpret_cast<float*>((p + 63) & ~uintptr_t{63});
}

// The two vector widths of the kernels (winograd_f32_kernels.inc): the same algorithm, blocking
// and coefficients; the pointwise functions are sgru_math_avx512.h's and sgru_math_avx2.h's (the
// same polynomials, see there). kNV: vectors of output channels in a micro-kernel row, so that
// its 6 x kNV accumulators, kNV loaded B vectors and one broadcast fit the register file.
struct Avx512 {
  using V = __m512;
  static constexpr int kLanes = 16, kNV = 4;  // 24 + 4 + 1 of 32 registers
  static PM_AVX512_INLINE V zero() { return _mm512_setzero_ps(); }
  static PM_AVX512_INLINE V set1(float c) { return _mm512_set1_ps(c); }
  static PM_AVX512_INLINE V load(const float* p) { return _mm512_load_ps(p); }
  static PM_AVX512_INLINE V loadu(const float* p) { return _mm512_loadu_ps(p); }
  static PM_AVX512_INLINE void store(float* p, V v) { _mm512_store_ps(p, v); }
  static PM_AVX512_INLINE void storeu(float* p, V v) { _mm512_storeu_ps(p, v); }
  static PM_AVX512_INLINE V add(V a, V b) { return _mm512_add_ps(a, b); }
  static PM_AVX512_INLINE V sub(V a, V b) { return _mm512_sub_ps(a, b); }
  static PM_AVX512_INLINE V mul(V a, V b) { return _mm512_mul_ps(a, b); }
  static PM_AVX512_INLINE V fmadd(V a, V b, V c) { return _mm512_fmadd_ps(a, b, c); }
  // inf, -inf, quiet or signalling NaN.
  static PM_AVX512_INLINE unsigned non_finite(V v) { return _mm512_fpclass_ps_mask(v, 0x99); }
  static PM_AVX512_INLINE V sigmoid(V x) { return sgru_avx512::sigmoid16<false>(x); }
  static PM_AVX512_INLINE V tanh(V x) { return sgru_avx512::tanh16<false>(x); }
  static PM_AVX512_INLINE V relu(V x) { return sgru_avx512::relu16(x); }
};
struct Avx2 {
  using V = __m256;
  static constexpr int kLanes = 8, kNV = 2;  // 12 + 2 + 1 of 16 registers
  static PM_AVX2_INLINE V zero() { return _mm256_setzero_ps(); }
  static PM_AVX2_INLINE V set1(float c) { return _mm256_set1_ps(c); }
  static PM_AVX2_INLINE V load(const float* p) { return _mm256_load_ps(p); }
  static PM_AVX2_INLINE V loadu(const float* p) { return _mm256_loadu_ps(p); }
  static PM_AVX2_INLINE void store(float* p, V v) { _mm256_store_ps(p, v); }
  static PM_AVX2_INLINE void storeu(float* p, V v) { _mm256_storeu_ps(p, v); }
  static PM_AVX2_INLINE V add(V a, V b) { return _mm256_add_ps(a, b); }
  static PM_AVX2_INLINE V sub(V a, V b) { return _mm256_sub_ps(a, b); }
  static PM_AVX2_INLINE V mul(V a, V b) { return _mm256_mul_ps(a, b); }
  static PM_AVX2_INLINE V fmadd(V a, V b, V c) { return _mm256_fmadd_ps(a, b, c); }
  // x - x is 0 for finite x and NaN for inf or NaN.
  static PM_AVX2_INLINE unsigned non_finite(V v) {
    return static_cast<unsigned>(
        _mm256_movemask_ps(_mm256_cmp_ps(_mm256_sub_ps(v, v), _mm256_setzero_ps(), _CMP_NEQ_UQ)));
  }
  static PM_AVX2_INLINE V sigmoid(V x) { return sgru_avx2::sigmoid8<false>(x); }
  static PM_AVX2_INLINE V tanh(V x) { return sgru_avx2::tanh8<false>(x); }
  static PM_AVX2_INLINE V relu(V x) { return sgru_avx2::relu8(x); }
};

#define PM_WG_ISA Avx512
#define PM_WG_TARGET PM_AVX512
#define PM_WG_INLINE PM_AVX512_INLINE
#define PM_WG_NS avx512_kernels
#include "ops/sgru_step/cpu/winograd_f32_kernels.inc"
#define PM_WG_ISA Avx2
#define PM_WG_TARGET PM_AVX2_TARGET
#define PM_WG_INLINE PM_AVX2_INLINE
#define PM_WG_NS avx2_kernels
#include "ops/sgru_step/cpu/winograd_f32_kernels.inc"

#pragma GCC diagnostic pop
}  // namespace

bool step(const StepArgs& a) {
  TORCH_CHECK(eligible_hid(a.hid), "sgru_step: Winograd path called with hid = ", a.hid);
  if (a.isa == Width::kAvx512)
    return a.tile == Tile::k4 ? avx512_kernels::step_with<F4>(a) : avx512_kernels::step_with<F2>(a);
  return a.tile == Tile::k4 ? avx2_kernels::step_with<F4>(a) : avx2_kernels::step_with<F2>(a);
}
#endif  // __x86_64__

}  // namespace priormotion::sgru_winograd
