// SPDX-License-Identifier: Apache-2.0
// A 3x3 convolution (stride 1, padding 1, NHWC) as a Hopper implicit GEMM on wgmma, with the conv
// epilogue fused: out = act(conv(x, w) + bias (+ add)), float32 sums rounded once to T.
//
// Why: DSpG's bodies are 3x3 convolutions at 64 x 64 with 96-192 channels, 7 of them on the frame's
// critical path, where cuDNN's chosen (sm80) kernels reach ~170 TFLOP/s (16 us for 2.7 GFLOP on an
// H200, session 24); an mma.sync kernel of ours (conv3x3_fused) was slower still.
//
// CTA = one warpgroup (128 threads) = an 8 x 8 block of output pixels (M = 64) x NT output
// channels (a slice of C_out). GEMM view: K = 9 taps x CIN; for tap (dy, dx) the A rows are the
// block's pixels moved by (dy - 1, dx - 1), which the input halo in shared memory holds.
//   halo    [10 rows][CIN / 8][10 columns] x 16 bytes (8 channels): the core matrix of 8 pixels
//           of a row x 8 channels is 128 contiguous bytes at any column offset, so every tap's A
//           is a descriptor into the one halo (LBO 160 bytes: the next 8 channels; SBO: the next
//           pixel row), no copies. Zero outside the image.
//   weights per tap [CIN / 8][NT][8 channels] x 2 bytes (B, K-major: LBO = NT * 16, SBO = 128),
//           packed so in global memory, loaded two taps ahead by cp.async into STAGES buffers
//           (3: the wgmmas of one tap at a time; 4: one tap's wgmmas still in flight while the
//           next tap's are issued).
// Shared memory: 1,600 * CIN bytes of halo + STAGES * CIN * NT * 2 of weights.
#pragma once

#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <cstdint>

#include "common/cuda_mma.cuh"
#include "common/cuda_wgmma.cuh"

namespace priormotion::conv3x3_wgmma {

constexpr int kThreads = 128, kBlock = 8, kHalo = kBlock + 2, kTaps = 9;

template <int CIN>
__host__ __device__ constexpr int halo_bytes() { return kHalo * (CIN / 8) * kHalo * 16; }
template <int CIN, int NT>
__host__ __device__ constexpr int tap_bytes() { return (CIN / 8) * NT * 16; }
template <int CIN, int NT, int STAGES>
__host__ __device__ constexpr int smem_bytes() { return halo_bytes<CIN>() + STAGES * tap_bytes<CIN, NT>(); }

struct Args {
  const void* x;       // (B, H, W, CIN) T, 16-byte aligned pixels
  const void* w;       // packed: (C_out / NT, 9, CIN / 8, NT, 8) T
  const float* bias;   // (C_out,) or null
  const void* add;     // (B, H, W, C_out) T or null
  void* out;           // (B, H, W, C_out) T
  int B, H, W, cout;   // H, W multiples of 8
  int relu;
};

// The CTA's tile of 8 rows x 8 * WG columns (WG warpgroups, an 8 x 8 block each, side by side):
// image, top row, left column (blockIdx.x runs over every image's tiles).
struct Tile {
  int img, y0, x0;
};
template <int WG = 1>
__device__ __forceinline__ Tile tile_of(const Args& a) {
  const int bx = a.W / (kBlock * WG), by = a.H / kBlock;
  const int rem = blockIdx.x % (bx * by);
  return {static_cast<int>(blockIdx.x) / (bx * by), (rem / bx) * kBlock, (rem % bx) * kBlock * WG};
}

// The tile's input halo, 10 rows x HX = 8 * WG + 2 columns, by cp.async (one group, not
// committed), zero outside the image; chunk(hy, hx, c8) = the byte offset in s_halo of pixel
// (hy, hx)'s channels 8 c8 .. 8 c8 + 7.
template <typename T, int CIN, int HX = kHalo, class Chunk>
__device__ __forceinline__ void load_halo(const Args& a, const Tile& tl, unsigned char* s_halo, Chunk chunk) {
  constexpr int C8 = CIN / 8;
  const T* x = static_cast<const T*>(a.x);
  for (int i = threadIdx.x; i < kHalo * HX * C8; i += blockDim.x) {
    const int c8 = i % C8, p = i / C8, hx = p % HX, hy = p / HX;
    const int yy = tl.y0 - 1 + hy, xx = tl.x0 - 1 + hx;
    const bool in = yy >= 0 && yy < a.H && xx >= 0 && xx < a.W;
    const T* src = in ? x + ((static_cast<int64_t>(tl.img) * a.H + yy) * a.W + xx) * CIN + c8 * 8 : x;
    cuda_mma::cp_async_16_or_zero(s_halo + chunk(hy, hx, c8), src, in);
  }
}

// act(d + bias (+ add)) rounded to T, stored: this thread's rows 16w + g (pixel row 2w of its
// warpgroup's block) and + 8 (row 2w + 1), column g, channels 8j + 2q, +1 of the slice; warpgroup
// k's block starts 8k columns into the tile.
template <typename T, int NT>
__device__ __forceinline__ void epilogue(const Args& a, const float (&d)[NT / 2], const Tile& tl, int slice) {
  const int tid = threadIdx.x, img = tl.img, y0 = tl.y0, x0 = tl.x0 + 8 * (tid / kThreads);
  const int warp = (tid >> 5) & 3, lane = tid & 31, g = lane >> 2, q = lane & 3;
  const T* add = static_cast<const T*>(a.add);
  T* out = static_cast<T*>(a.out);
#pragma unroll
  for (int h = 0; h < 2; ++h) {
    const int yy = y0 + 2 * warp + h, xx = x0 + g;
    const int64_t pix = (static_cast<int64_t>(img) * a.H + yy) * a.W + xx;
#pragma unroll
    for (int j = 0; j < NT / 8; ++j) {
      const int n = slice * NT + 8 * j + 2 * q;
      float v0 = d[4 * j + 2 * h], v1 = d[4 * j + 2 * h + 1];
      if (a.bias) {
        v0 += a.bias[n];
        v1 += a.bias[n + 1];
      }
      if (add) {
        const float2 r = cuda_mma::unpack2<T>(*reinterpret_cast<const uint32_t*>(add + pix * a.cout + n));
        v0 += r.x;
        v1 += r.y;
      }
      if (a.relu) {  // NaN stays NaN, as torch.relu
        v0 = v0 < 0.0f ? 0.0f : v0;
        v1 = v1 < 0.0f ? 0.0f : v1;
      }
      *reinterpret_cast<uint32_t*>(out + pix * a.cout + n) = cuda_mma::pack2<T>(v0, v1);
    }
  }
}

template <typename T, int CIN, int NT, int STAGES>
__global__ void __launch_bounds__(kThreads, 1) conv3x3_wgmma_kernel(const Args a) {
  static_assert(STAGES == 3 || STAGES == 4, "3: one tap of wgmmas at a time; 4: one in flight");
  static_assert(CIN % 16 == 0 && NT % 16 == 0, "shape");
  constexpr int C8 = CIN / 8, R = NT / 2;
  constexpr int kHaloRow = C8 * kHalo * 16;  // bytes from one halo row to the next (A's SBO)
  extern __shared__ __align__(128) unsigned char smem[];
  unsigned char* s_halo = smem;
  unsigned char* s_w = smem + halo_bytes<CIN>();
  const int tid = threadIdx.x;
  const Tile tl = tile_of(a);
  const int slice = blockIdx.y;
  const unsigned char* wsl =
      static_cast<const unsigned char*>(a.w) + static_cast<int64_t>(slice) * kTaps * tap_bytes<CIN, NT>();

  // The halo, then taps 0 and 1 (cp.async groups: halo + tap 0, tap 1, then one a tap).
  load_halo<T, CIN>(a, tl, s_halo, [](int hy, int hx, int c8) { return ((hy * C8 + c8) * kHalo + hx) * 16; });
  const auto load_tap = [&](int t) {
    const unsigned char* src = wsl + t * tap_bytes<CIN, NT>();
    unsigned char* dst = s_w + (t % STAGES) * tap_bytes<CIN, NT>();
    for (int i = tid; i < tap_bytes<CIN, NT>() / 16; i += kThreads) cuda_mma::cp_async_16(dst + i * 16, src + i * 16);
  };
  load_tap(0);
  cuda_mma::cp_async_commit();
  load_tap(1);
  cuda_mma::cp_async_commit();

  float d[R];
#pragma unroll
  for (int i = 0; i < R; ++i) d[i] = 0.0f;
  for (int t = 0; t < kTaps; ++t) {
    // Two taps ahead. With 3 stages the loads of tap t + 2 go before the wait, into the stage that
    // tap t - 1 used (its wgmmas waited for at the end of the last iteration); with 4 the tensor
    // cores keep one tap in flight, so the loads go after the barrier, into tap t - 2's stage.
    if constexpr (STAGES == 3) {
      if (t + 2 < kTaps) load_tap(t + 2);
      cuda_mma::cp_async_commit();  // (maybe empty: the group count stays one a tap)
      cuda_mma::cp_async_wait<2>();  // tap t (and the halo) landed
    } else {
      cuda_mma::cp_async_wait<1>();
    }
    cuda_wgmma::fence_async_smem();
    __syncthreads();
    if constexpr (STAGES == 4) {
      if (t + 2 < kTaps) load_tap(t + 2);
      cuda_mma::cp_async_commit();
    }
    const int dy = t / 3, dx = t % 3;
    const uint64_t da = cuda_wgmma::smem_desc(s_halo + (dy * C8 * kHalo + dx) * 16, kHalo * 16, kHaloRow);
    const uint64_t db = cuda_wgmma::smem_desc(s_w + (t % STAGES) * tap_bytes<CIN, NT>(), NT * 16, 128);
    cuda_wgmma::fence_operands(d);
    cuda_wgmma::fence();
#pragma unroll
    for (int kc = 0; kc < CIN / 16; ++kc)  // 16 channels: two core matrices of A and of B
      cuda_wgmma::wgmma_ss<T, NT>(d, cuda_wgmma::desc_advance(da, 2 * kc * kHalo * 16),
                                  cuda_wgmma::desc_advance(db, 2 * kc * NT * 16), 1);
    cuda_wgmma::commit();
    if constexpr (STAGES == 3) {
      cuda_wgmma::wait<0>();
      cuda_wgmma::fence_operands(d);
      __syncthreads();  // every warp is done with this tap's stage before it is loaded again
    } else {
      cuda_wgmma::wait<1>();  // tap t - 1 done: its stage is free once every warp passes the next barrier
      cuda_wgmma::fence_operands(d);
    }
  }
  if constexpr (STAGES == 4) {
    cuda_wgmma::wait<0>();
    cuda_wgmma::fence_operands(d);
  }

  epilogue<T, NT>(a, d, tl, slice);
}


}  // namespace priormotion::conv3x3_wgmma
