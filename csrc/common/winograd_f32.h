// SPDX-License-Identifier: Apache-2.0
// Winograd F(m x m, 3x3) in float32 on the CPU, the pieces shared by the convolution op
// (ops/conv3x3_winograd) and the SGRU step (ops/sgru_step/cpu/winograd_f32.cpp): the transform
// matrices, the weight transform and the tile geometry. The per-width vector kernels are
// winograd_core.inc; the vector-width structs are winograd_isa.h.
//
// F(m x m, 3x3) computes an m x m output tile of a 3x3 correlation from an a x a input tile d
// (a = m + 2) with a^2 products per (input, output channel) pair instead of 9 m^2:
//   Y = A^T [ (G g G^T) (.) (B^T d B) ] A                          (.) elementwise over the a^2 f
// and summing over input channels k turns the a^2 elementwise products into a^2 independent GEMMs
// (tiles x k) . (k x out channels). F(4x4, 3x3): 36 products for 16 outputs, 4x fewer multiplies
// than direct; F(2x2, 3x3): 16 for 4, 2.25x fewer.
// The matrices are the Toom-Cook construction, derived here from the math: for the linear
// convolution of a 3-tap filter u with an m-tap signal v at points a_j (and infinity),
// E_u[j][k] = a_j^k / prod_{l != j}(a_j - a_l), E_v[j][i] = a_j^i (the infinity row picks the top
// coefficient), C[:, j] = coefficients of prod_{l != j}(x - a_l) (C[:, inf] = of prod_l (x - a_l));
// correlation is its transpose: A^T = E_v^T, G = E_u, B^T = C^T. F(2x2): points 0, 1, -1;
// F(4x4): 0, 1, -1, 1/2, -2. The pair (1/2, -2) instead of the common (2, -2) keeps the magnitudes
// of B^T and A^T small: in an fp32 model of the algorithm at the SGRU's shape with model-like
// weights, the gate convolution's error was 2.9e-6 with these points against 7.2e-6 with (2, -2)
// (direct fp32: 3.7e-7). The measured errors are in tests/test_conv3x3_winograd.py and
// tests/test_sgru_step.py.
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <vector>

#if defined(__x86_64__)
#include <cpuid.h>
#endif

namespace priormotion::winograd {

// Output tile side: F(2x2, 3x3) (2.25x fewer multiplies than direct, about its rounding error) or
// F(4x4, 3x3) (4x fewer, several times its error).
enum class Tile { k2 = 2, k4 = 4 };

// The vector width the kernels run in: 16 lanes (AVX-512 F/BW/VL/DQ and FMA) or 8 (AVX2, FMA).
enum class Width { kAvx512, kAvx2 };

// The two tile sizes at the points listed above; the entries of B^T and A^T are exact in fp32, G is
// applied in float64 once per weight tensor. kTiles: the SGRU step's tiles per block (one tile row
// of its 64 x 64 map for F(4x4)).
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

// An image batch cut into m x m output tiles, numbered (b, ty, tx) row-major.
struct Geometry {
  int64_t H, W, tiles_y, tiles_x, tiles;
};
inline Geometry geometry(int64_t batch, int64_t H, int64_t W, int m) {
  Geometry g{H, W, (H + m - 1) / m, (W + m - 1) / m, 0};
  g.tiles = batch * g.tiles_y * g.tiles_x;
  return g;
}

// Whether the CPU has AMX-BF16 tiles (CPUID.(EAX=7, ECX=0):EDX[22]), with which oneDNN's bf16
// convolutions outrun the float32 Winograd kernels on widened operands (the SGRU step: 0.35 ms on
// a Sapphire Rapids class Xeon against ~1.2 ms); without AMX (e.g. AVX512-BF16 on an AMD EPYC)
// the widened Winograd kernels win where channels are many (cpu-2core.md, sessions 27-28). The
// half-type routes of the SGRU step and of conv3x3_winograd check it.
inline bool cpu_has_amx_bf16() {
#if defined(__x86_64__)
  static const bool yes = [] {
    unsigned a = 0, b = 0, c = 0, d = 0;
    return __get_cpuid_count(7, 0, &a, &b, &c, &d) != 0 && ((d >> 22) & 1u) != 0;
  }();
  return yes;
#else
  return false;
#endif
}

// Per-thread scratch of a block's V and M, 64-byte aligned, kept between calls (one buffer per
// thread for every Winograd kernel: a thread runs one block at a time).
inline float* thread_scratch(size_t floats) {
  thread_local std::vector<float> buf;
  if (buf.size() < floats + 16) buf.resize(floats + 16);
  const uintptr_t p = reinterpret_cast<uintptr_t>(buf.data());
  return reinterpret_cast<float*>((p + 63) & ~uintptr_t{63});
}

// The kF transformed values (G g G^T)[f] of one 3x3 filter g (row-major float64), each rounded once;
// returns whether all are finite. out[f * stride].
template <typename S>
inline bool transform_filter(const double* gw, float* out, int64_t stride) {
  constexpr int kA = S::kA;
  double gg[kA][3];  // G g
  for (int i = 0; i < kA; ++i)
    for (int b = 0; b < 3; ++b)
      gg[i][b] = S::G[i][0] * gw[b] + S::G[i][1] * gw[3 + b] + S::G[i][2] * gw[6 + b];
  bool finite = true;
  for (int i = 0; i < kA; ++i) {
    for (int j = 0; j < kA; ++j) {
      const float v = static_cast<float>(gg[i][0] * S::G[j][0] + gg[i][1] * S::G[j][1] +
                                         gg[i][2] * S::G[j][2]);
      finite = finite && std::isfinite(v);
      out[(i * kA + j) * stride] = v;
    }
  }
  return finite;
}

template <typename S>
at::Tensor transform_weight_with(const at::Tensor& w, int64_t c0, int64_t c1) {
  const int64_t N = w.size(0), K = c1 - c0;
  const at::Tensor wd = w.slice(1, c0, c1).to(at::kDouble).contiguous();  // (N, K, 3, 3)
  at::Tensor u = at::empty({S::kF, K, N}, w.options().dtype(at::kFloat));
  const double* g = wd.const_data_ptr<double>();
  float* up = u.mutable_data_ptr<float>();
  bool finite = true;
  for (int64_t n = 0; n < N; ++n)
    for (int64_t k = 0; k < K; ++k)
      finite = transform_filter<S>(g + (n * K + k) * 9, up + k * N + n, K * N) && finite;
  return finite ? u : at::Tensor();
}

// w (Cout, Cin_total, 3, 3) of any float dtype, input channels [c0, c1) -> U (F, c1 - c0, Cout)
// float32 with F = (tile + 2)^2 frequencies: U[f][k][n] = (G w[n][c0+k] G^T)[f], computed in
// float64 and rounded once. Undefined tensor when a transformed weight is not finite (the callers
// then take a direct convolution).
inline at::Tensor transform_weight(const at::Tensor& w, int64_t c0, int64_t c1, Tile tile) {
  return tile == Tile::k4 ? transform_weight_with<F4>(w, c0, c1)
                          : transform_weight_with<F2>(w, c0, c1);
}

}  // namespace priormotion::winograd
