// SPDX-License-Identifier: Apache-2.0
// The three window_attention ops as "problems" for the CUDA kernels: where the rows of one attention
// tile live in the caller's tensors (the fused gather / scatter: no partitioned, rolled or
// split-head copy), plus SSA's bias and region rules. A tile is what one softmax normalises over:
//   TSA  tile = sequence n; token t at n*s_n + t*s_t, k and v C and 2C channels further.
//   SSA  tile = window (b, wy, wx); token (ty, tx) at cell ((wy*w+ty+shift) % H, (wx*w+tx+shift) % W),
//        output written back to the same cell. With shift > 0 the last window row/column holds 2
//        regions (corner: 4): a query attends only to keys of its own region.
//   PCA  tile = sample b; queries q[b, i], keys k[b, j] that key_valid[b, j] marks. Keys that are
//        not valid are never read (their K/V content cannot reach the output).
// Offsets are in elements; q/k/v/o point at channel 0 of their tensors (TSA: k = q + C, v = q + 2C).
#pragma once

#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <cstdint>
#include <type_traits>

#include "common/cuda_mma.cuh"

namespace priormotion::window_attention_cuda {

// ---------------------------------------------------------------------------------------------
// Element helpers: T is float, __half or __nv_bfloat16.
// ---------------------------------------------------------------------------------------------
using cuda_mma::from_float;  // round to nearest even, like the CPU casts
using cuda_mma::to_float;

// Elements per 16-byte vector access.
template <typename T>
constexpr int kVec = 16 / static_cast<int>(sizeof(T));

// n (<= kVec<T>) consecutive elements of a read-only global row as floats: one 16-byte load when
// `vec` (the host proved src 16-byte aligned), else element by element.
template <typename T>
__device__ __forceinline__ void load_floats(const T* src, bool vec, float* dst) {
  constexpr int V = kVec<T>;
  if (vec) {
    const uint4 raw = __ldg(reinterpret_cast<const uint4*>(src));
    const T* e = reinterpret_cast<const T*>(&raw);
#pragma unroll
    for (int i = 0; i < V; ++i) dst[i] = to_float(e[i]);
  } else {
#pragma unroll
    for (int i = 0; i < V; ++i) dst[i] = to_float(src[i]);
  }
}

// ---------------------------------------------------------------------------------------------
// Problems. Each has: Tile, tile(index), nq/nk(tile), q_off/k_off/v_off/o_off(tile, row), and the
// flags kBias (SSA's relative position bias), kRegions (SSA's shift mask), kKeyMask (PCA).
// ---------------------------------------------------------------------------------------------
struct TsaProblem {
  static constexpr bool kBias = false, kRegions = false, kKeyMask = false;
  const void *q, *k, *v;
  void* o;
  int64_t T, C, s_n, s_t;

  struct Tile {
    int64_t n;
  };
  __device__ Tile tile(int64_t t) const { return {t}; }
  __device__ int64_t nq(const Tile&) const { return T; }
  __device__ int64_t nk(const Tile&) const { return T; }
  __device__ int64_t q_off(const Tile& t, int64_t i) const { return t.n * s_n + i * s_t; }
  __device__ int64_t k_off(const Tile& t, int64_t j) const { return t.n * s_n + j * s_t; }
  __device__ int64_t v_off(const Tile& t, int64_t j) const { return t.n * s_n + j * s_t; }
  __device__ int64_t o_off(const Tile& t, int64_t i) const { return (t.n * T + i) * C; }
  __device__ bool key_valid(const Tile&, int64_t) const { return true; }
};

struct SsaProblem {
  static constexpr bool kBias = true, kRegions = true, kKeyMask = false;
  const void *q, *k, *v;
  void* o;
  int64_t H, W, C, s_b, s_h, s_w;
  int w, shift, nwy, nwx;
  const void* table;  // ((2w-1)^2, heads), float32 or the qkv dtype, strides tab_s0, tab_s1
  int64_t tab_s0, tab_s1;
  bool table_f32;

  struct Tile {
    int64_t b;
    int wy, wx;
  };
  __device__ Tile tile(int64_t t) const {
    const int64_t per_b = static_cast<int64_t>(nwy) * nwx;
    const int r = static_cast<int>(t % per_b);
    return {t / per_b, r / nwx, r % nwx};
  }
  __device__ int64_t nq(const Tile&) const { return static_cast<int64_t>(w) * w; }
  __device__ int64_t nk(const Tile&) const { return static_cast<int64_t>(w) * w; }
  // Cell of window token i: the cyclic shift is index arithmetic (y < H + w <= 2H).
  __device__ void cell(const Tile& t, int64_t i, int64_t& y, int64_t& x) const {
    const int ty = static_cast<int>(i / w), tx = static_cast<int>(i % w);
    y = static_cast<int64_t>(t.wy) * w + ty + shift;
    x = static_cast<int64_t>(t.wx) * w + tx + shift;
    if (y >= H) y -= H;
    if (x >= W) x -= W;
  }
  __device__ int64_t in_off(const Tile& t, int64_t i) const {
    int64_t y, x;
    cell(t, i, y, x);
    return t.b * s_b + y * s_h + x * s_w;
  }
  __device__ int64_t q_off(const Tile& t, int64_t i) const { return in_off(t, i); }
  __device__ int64_t k_off(const Tile& t, int64_t j) const { return in_off(t, j); }
  __device__ int64_t v_off(const Tile& t, int64_t j) const { return in_off(t, j); }
  __device__ int64_t o_off(const Tile& t, int64_t i) const {
    int64_t y, x;
    cell(t, i, y, x);
    return ((t.b * H + y) * W + x) * C;
  }
  __device__ bool key_valid(const Tile&, int64_t) const { return true; }
  // Region label of token i (0..3): tokens of the last window row with ty >= w - shift came from
  // the grid's top rows after the roll (bit 1); the same for columns (bit 0). 0 without a shift.
  __device__ int region(const Tile& t, int64_t i) const {
    const int ty = static_cast<int>(i / w), tx = static_cast<int>(i % w);
    const int ry = shift > 0 && t.wy == nwy - 1 && ty >= w - shift;
    const int rx = shift > 0 && t.wx == nwx - 1 && tx >= w - shift;
    return ry * 2 + rx;
  }
  // Bias table row of (query i, key j) = rel_q(i) - rel_k(j)
  //   = (ty_i - ty_j + w - 1) * (2w - 1) + (tx_i - tx_j + w - 1).
  __device__ int rel_q(int64_t i) const {
    const int ty = static_cast<int>(i / w), tx = static_cast<int>(i % w);
    return (ty + w - 1) * (2 * w - 1) + tx + w - 1;
  }
  __device__ int rel_k(int64_t j) const {
    const int ty = static_cast<int>(j / w), tx = static_cast<int>(j % w);
    return ty * (2 * w - 1) + tx;
  }
  template <typename T>
  __device__ float table_at(int r, int h) const {
    const int64_t off = r * tab_s0 + h * tab_s1;
    return table_f32 ? __ldg(static_cast<const float*>(table) + off)
                     : to_float(static_cast<const T*>(table)[off]);
  }
};

struct PcaProblem {
  static constexpr bool kBias = false, kRegions = false, kKeyMask = true;
  const void *q, *k, *v;
  void* o;
  const bool* valid;
  int64_t Nq, Nk, C, qs0, qs1, ks0, ks1, vs0, vs1, ms0, ms1;

  struct Tile {
    int64_t b;
  };
  __device__ Tile tile(int64_t t) const { return {t}; }
  __device__ int64_t nq(const Tile&) const { return Nq; }
  __device__ int64_t nk(const Tile&) const { return Nk; }
  __device__ int64_t q_off(const Tile& t, int64_t i) const { return t.b * qs0 + i * qs1; }
  __device__ int64_t k_off(const Tile& t, int64_t j) const { return t.b * ks0 + j * ks1; }
  __device__ int64_t v_off(const Tile& t, int64_t j) const { return t.b * vs0 + j * vs1; }
  __device__ int64_t o_off(const Tile& t, int64_t i) const { return (t.b * Nq + i) * C; }
  __device__ bool key_valid(const Tile& t, int64_t j) const {
    return valid[t.b * ms0 + j * ms1];
  }
};

}  // namespace priormotion::window_attention_cuda
