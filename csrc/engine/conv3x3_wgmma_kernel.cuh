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

#include "common/cuda_cluster.cuh"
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

// act(d + bias (+ add)) rounded to T, stored: this thread's rows 16w + g (pixel row 2w of the
// block) and + 8 (row 2w + 1), column g, channels 8j + 2q, +1 of the slice.
template <typename T, int NT>
__device__ __forceinline__ void epilogue(const Args& a, const float (&d)[NT / 2], int img, int y0, int x0,
                                         int slice) {
  const int tid = threadIdx.x;
  const int warp = tid >> 5, lane = tid & 31, g = lane >> 2, q = lane & 3;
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
  const int bx = a.W / kBlock, by = a.H / kBlock;
  const int img = blockIdx.x / (bx * by), rem = blockIdx.x % (bx * by);
  const int y0 = (rem / bx) * kBlock, x0 = (rem % bx) * kBlock;
  const int slice = blockIdx.y;
  const T* x = static_cast<const T*>(a.x);
  const unsigned char* wsl =
      static_cast<const unsigned char*>(a.w) + static_cast<int64_t>(slice) * kTaps * tap_bytes<CIN, NT>();

  // The halo, then taps 0 and 1 (cp.async groups: halo + tap 0, tap 1, then one a tap).
  for (int i = tid; i < kHalo * kHalo * C8; i += kThreads) {
    const int c8 = i % C8, p = i / C8, hx = p % kHalo, hy = p / kHalo;
    const int yy = y0 - 1 + hy, xx = x0 - 1 + hx;
    const bool in = yy >= 0 && yy < a.H && xx >= 0 && xx < a.W;
    const T* src = in ? x + ((static_cast<int64_t>(img) * a.H + yy) * a.W + xx) * CIN + c8 * 8 : x;
    cuda_mma::cp_async_16_or_zero(s_halo + ((hy * C8 + c8) * kHalo + hx) * 16, src, in);
  }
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

  epilogue<T, NT>(a, d, img, y0, x0, slice);
}


// The same convolution with the weight taps shared by a cluster of CS CTAs (CS consecutive pixel
// tiles of one channel slice): each CTA bulk-copies 1/CS of every tap and multicasts it to all CS,
// so L2 serves each tap once a cluster instead of once a CTA (the single-CTA kernel above moves
// 42 MB of weights a 192 -> 192 conv at 64 x 64 and runs at ~230 TFLOP/s, H200, session 35).
// Pipeline: 4 stages, taps 3 ahead; a stage's `full` barrier counts the tap's bytes from all CS
// copies, its `empty` barrier the CS CTAs that finished reading it (their wgmmas done) before
// any of them copies the next tap into it. The grid's pixel tiles are a multiple of CS.
template <typename T, int CIN, int NT, int CS>
__global__ void __cluster_dims__(CS, 1, 1) __launch_bounds__(kThreads, 1) conv3x3_wgmma_mc_kernel(const Args a) {
  constexpr int S = 4, D = 3, C8 = CIN / 8, R = NT / 2, TAP = tap_bytes<CIN, NT>(), PART = TAP / CS;
  static_assert(TAP % (16 * CS) == 0 && CIN % 16 == 0 && NT % 16 == 0, "shape");
  constexpr int kHaloRow = C8 * kHalo * 16;
  extern __shared__ __align__(128) unsigned char smem[];
  unsigned char* s_halo = smem;
  unsigned char* s_w = smem + halo_bytes<CIN>();
  uint64_t* full = reinterpret_cast<uint64_t*>(s_w + S * TAP);
  uint64_t* empty = full + S;
  const int tid = threadIdx.x;
  const uint32_t rank = cuda_cluster::rank();
  const int bx = a.W / kBlock, by = a.H / kBlock;
  const int img = blockIdx.x / (bx * by), rem = blockIdx.x % (bx * by);
  const int y0 = (rem / bx) * kBlock, x0 = (rem % bx) * kBlock;
  const int slice = blockIdx.y;
  const T* x = static_cast<const T*>(a.x);
  const unsigned char* wsl = static_cast<const unsigned char*>(a.w) + static_cast<int64_t>(slice) * kTaps * TAP;
  if (tid == 0) {
#pragma unroll
    for (int s = 0; s < S; ++s) {
      cuda_cluster::mbar_init(&full[s], 1);
      cuda_cluster::mbar_init(&empty[s], CS);
    }
    cuda_cluster::fence_mbar_init();
  }
  for (int i = tid; i < kHalo * kHalo * C8; i += kThreads) {
    const int c8 = i % C8, p = i / C8, hx = p % kHalo, hy = p / kHalo;
    const int yy = y0 - 1 + hy, xx = x0 - 1 + hx;
    const bool in = yy >= 0 && yy < a.H && xx >= 0 && xx < a.W;
    const T* src = in ? x + ((static_cast<int64_t>(img) * a.H + yy) * a.W + xx) * CIN + c8 * 8 : x;
    cuda_mma::cp_async_16_or_zero(s_halo + ((hy * C8 + c8) * kHalo + hx) * 16, src, in);
  }
  cuda_mma::cp_async_commit();
  cuda_cluster::sync();  // every CTA's barriers are initialised before a copy completes on them
  const auto issue = [&](int t) {  // thread 0: this CTA's part of tap t, to every CTA of the cluster
    const int s = t % S;
    cuda_cluster::mbar_arrive_expect_tx(&full[s], TAP);
    cuda_cluster::bulk_copy_multicast(s_w + s * TAP + rank * PART, wsl + t * TAP + rank * PART, PART, &full[s],
                                      static_cast<uint16_t>((1u << CS) - 1));
  };
  if (tid == 0)
    for (int t = 0; t < D; ++t) issue(t);
  cuda_mma::cp_async_wait<0>();
  cuda_wgmma::fence_async_smem();  // the halo (cp.async) is read by the tensor cores
  __syncthreads();

  float d[R];
#pragma unroll
  for (int i = 0; i < R; ++i) d[i] = 0.0f;
  for (int t = 0; t < kTaps; ++t) {
    cuda_cluster::mbar_wait(&full[t % S], (t / S) & 1);
    const int dy = t / 3, dx = t % 3;
    const uint64_t da = cuda_wgmma::smem_desc(s_halo + (dy * C8 * kHalo + dx) * 16, kHalo * 16, kHaloRow);
    const uint64_t db = cuda_wgmma::smem_desc(s_w + (t % S) * TAP, NT * 16, 128);
    cuda_wgmma::fence_operands(d);
    cuda_wgmma::fence();
#pragma unroll
    for (int kc = 0; kc < CIN / 16; ++kc)
      cuda_wgmma::wgmma_ss<T, NT>(d, cuda_wgmma::desc_advance(da, 2 * kc * kHalo * 16),
                                  cuda_wgmma::desc_advance(db, 2 * kc * NT * 16), 1);
    cuda_wgmma::commit();
    cuda_wgmma::wait<1>();  // tap t - 1's wgmmas are done
    cuda_wgmma::fence_operands(d);
    __syncthreads();        // ... in every warp
    if (tid == 0) {
      if (t >= 1)
        for (int r = 0; r < CS; ++r) cuda_cluster::mbar_arrive_remote(&empty[(t - 1) % S], r);
      const int u = t + D;  // into tap u - S's stage once every CTA has read it
      if (u < kTaps) {
        if (u >= S) cuda_cluster::mbar_wait(&empty[u % S], (u / S - 1) & 1);
        issue(u);
      }
    }
  }
  cuda_wgmma::wait<0>();
  cuda_wgmma::fence_operands(d);
  epilogue<T, NT>(a, d, img, y0, x0, slice);
  cuda_cluster::sync();  // no CTA exits while another may still arrive on its barriers
}

template <int CIN, int NT>
__host__ __device__ constexpr int mc_smem_bytes() { return halo_bytes<CIN>() + 4 * tap_bytes<CIN, NT>() + 8 * 8; }

}  // namespace priormotion::conv3x3_wgmma
