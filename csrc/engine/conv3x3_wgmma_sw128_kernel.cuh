// SPDX-License-Identifier: Apache-2.0
// The wgmma 3x3 convolution of conv3x3_wgmma_kernel.cuh with its operands in 128-byte-swizzled
// shared memory instead of the no-swizzle layout.
//
// Why: in the no-swizzle kernels each wgmma took ~220-240 cycles whatever its N (48 or 96), where
// the tensor cores need ~48 at N 96 (H200, session 35): a core matrix there is 128 contiguous bytes,
// and the 8 of a wgmma's M are one halo row apart, so they fall on the same banks. In the swizzled
// layout a row is 64 channels (128 bytes) and chunk c of row r sits at c ^ (r mod 8), as cuBLAS and
// CUTLASS lay out their operands.
//   halo    [10 rows][C_in / 64 blocks][16 pixel slots (10 used)] x 128 bytes: a block's 16 slots
//           are two 1024-byte atoms, so a tap's 8 pixels (slots dx .. dx + 7) are 8 consecutive rows
//           whose swizzle phase is their slot; the descriptor starts dx rows in (base offset dx,
//           BASEOFF = 1; BASEOFF = 0 leaves it 0, for a probe of which the hardware wants), SBO =
//           one halo row (a multiple of 1024).
//   weights per tap [C_in / 64 blocks][NT rows][128 bytes], pre-swizzled in global memory
//           (pack_sw128), bulk-copied (CS > 1: multicast by a cluster, as conv3x3_wgmma_mc_kernel).
// C_in not a multiple of 64 (96, 32): the last block's rows are half used; its k-steps past C_in
// are not issued.
#pragma once

#include "engine/conv3x3_wgmma_kernel.cuh"

namespace priormotion::conv3x3_wgmma {

template <int CIN>
__host__ __device__ constexpr int sw_blocks() { return (CIN + 63) / 64; }
template <int CIN>
__host__ __device__ constexpr int sw_halo_bytes() { return kHalo * sw_blocks<CIN>() * 16 * 128; }
template <int CIN, int NT>
__host__ __device__ constexpr int sw_tap_bytes() { return sw_blocks<CIN>() * NT * 128; }
template <int CIN, int NT>
__host__ __device__ constexpr int sw_smem_bytes() {
  return 1024 + sw_halo_bytes<CIN>() + 4 * sw_tap_bytes<CIN, NT>() + 8 * 8;  // + alignment slack, barriers
}

template <typename T, int CIN, int NT, int CS, int BASEOFF>
__global__ void __cluster_dims__(CS, 1, 1) __launch_bounds__(kThreads, 1) conv3x3_wgmma_sw128_kernel(const Args a) {
  constexpr int S = 4, D = 3, C8 = CIN / 8, R = NT / 2, CB = sw_blocks<CIN>();
  constexpr int TAP = sw_tap_bytes<CIN, NT>(), PART = TAP / CS, kHaloRow = CB * 16 * 128;
  static_assert(TAP % (16 * CS) == 0 && CIN % 16 == 0 && NT % 16 == 0, "shape");
  extern __shared__ unsigned char smem_raw[];
  // Atoms are 1024-byte aligned: the swizzle phase of a row is its address bits 7-9.
  unsigned char* smem = reinterpret_cast<unsigned char*>(
      (reinterpret_cast<uintptr_t>(smem_raw) + 1023) & ~static_cast<uintptr_t>(1023));
  unsigned char* s_halo = smem;
  unsigned char* s_w = smem + sw_halo_bytes<CIN>();
  uint64_t* full = reinterpret_cast<uint64_t*>(s_w + S * TAP);
  uint64_t* empty = full + S;
  const int tid = threadIdx.x;
  const uint32_t rank = CS > 1 ? cuda_cluster::rank() : 0;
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
    const int blk = c8 >> 3, c = c8 & 7;
    cuda_mma::cp_async_16_or_zero(s_halo + ((hy * CB + blk) * 16 + hx) * 128 + 16 * (c ^ (hx & 7)), src, in);
  }
  cuda_mma::cp_async_commit();
  if constexpr (CS > 1)
    cuda_cluster::sync();  // every CTA's barriers are initialised before a copy completes on them
  else
    __syncthreads();
  const auto issue = [&](int t) {  // thread 0
    const int s = t % S;
    cuda_cluster::mbar_arrive_expect_tx(&full[s], TAP);
    if constexpr (CS > 1)
      cuda_cluster::bulk_copy_multicast(s_w + s * TAP + rank * PART, wsl + t * TAP + rank * PART, PART, &full[s],
                                        static_cast<uint16_t>((1u << CS) - 1));
    else
      cuda_cluster::bulk_copy(s_w + s * TAP, wsl + t * TAP, TAP, &full[s]);
  };
  if (tid == 0)
    for (int t = 0; t < D; ++t) issue(t);
  cuda_mma::cp_async_wait<0>();
  cuda_wgmma::fence_async_smem();
  __syncthreads();

  float d[R];
#pragma unroll
  for (int i = 0; i < R; ++i) d[i] = 0.0f;
  for (int t = 0; t < kTaps; ++t) {
    cuda_cluster::mbar_wait(&full[t % S], (t / S) & 1);
    const int dy = t / 3, dx = t % 3;
    const unsigned char* a0 = s_halo + (dy * CB * 16 + dx) * 128;
    const unsigned char* b0 = s_w + (t % S) * TAP;
    cuda_wgmma::fence_operands(d);
    cuda_wgmma::fence();
#pragma unroll
    for (int kc = 0; kc < CIN / 16; ++kc) {  // block kc / 4, 32 bytes (16 channels) kc % 4 into its rows
      const int blk = kc >> 2, kb = 32 * (kc & 3);
      const uint64_t da = cuda_wgmma::smem_desc_sw128(a0 + blk * 16 * 128 + kb, kHaloRow, BASEOFF ? dx : 0);
      const uint64_t db = cuda_wgmma::smem_desc_sw128(b0 + blk * NT * 128 + kb, 1024, 0);
      cuda_wgmma::wgmma_ss<T, NT>(d, da, db, 1);
    }
    cuda_wgmma::commit();
    cuda_wgmma::wait<1>();
    cuda_wgmma::fence_operands(d);
    __syncthreads();
    if (tid == 0) {
      if (t >= 1) {
        if constexpr (CS > 1) {
          for (int r = 0; r < CS; ++r) cuda_cluster::mbar_arrive_remote(&empty[(t - 1) % S], r);
        } else {
          cuda_cluster::mbar_arrive(&empty[(t - 1) % S]);
        }
      }
      const int u = t + D;
      if (u < kTaps) {
        if (u >= S) cuda_cluster::mbar_wait(&empty[u % S], (u / S - 1) & 1);
        issue(u);
      }
    }
  }
  cuda_wgmma::wait<0>();
  cuda_wgmma::fence_operands(d);
  epilogue<T, NT>(a, d, img, y0, x0, slice);
  if constexpr (CS > 1) cuda_cluster::sync();
}

}  // namespace priormotion::conv3x3_wgmma
