// SPDX-License-Identifier: Apache-2.0
// The wgmma 3x3 convolution of conv3x3_wgmma_kernel.cuh with its weight taps brought in by bulk
// copies on an mbarrier pipeline (4 stages, taps 3 ahead), optionally shared by a cluster of CS
// CTAs (CS consecutive pixel tiles of one channel slice: each CTA copies 1/CS of a tap and
// multicasts it to all CS, so L2 serves a tap once a cluster), and optionally with both operands
// in 128-byte-swizzled shared memory, and optionally two warpgroups a CTA (WG = 2: a tile of two
// 8 x 8 blocks side by side, which the same weight taps serve).
//
// Why: the cp.async kernel spent ~220-240 cycles a wgmma whatever its N (48 or 96), where the
// tensor cores need ~48 at N 96 (H200, session 35). Two suspects: L2 serving every tap to every
// CTA (42 MB a 192-channel conv), and the no-swizzle layout, in which a core matrix is 128
// contiguous bytes and a wgmma's 8 core matrices along M are one halo row apart, so on the same
// banks. In the swizzled layout (as cuBLAS and CUTLASS lay out operands) a row is 64 channels (128
// bytes) and chunk c of row r sits at c ^ (r mod 8).
//   kInterleave  as conv3x3_wgmma_kernel.cuh (halo [10][C_in / 8][10] x 16 bytes).
//   kSw128, kSw128Base  halo [10 rows][C_in / 64 blocks][16 pixel slots (10 used)] x 128 bytes: a
//           block's 16 slots are two 1024-byte atoms, so a tap's 8 pixels (slots dx .. dx + 7) are 8
//           consecutive rows whose swizzle phase is their slot; the descriptor starts dx rows in, with
//           base offset 0 (kSw128) or dx (kSw128Base: which reading the hardware wants is what
//           tools/gpu_probe_wgmma_conv.cu asks), SBO = one halo row (a multiple of 1024). Weights
//           per tap [C_in / 64][NT rows][128 bytes], pre-swizzled in global memory. C_in not a
//           multiple of 64 (96, 32): the last block's rows are half used; its k-steps past C_in are
//           not issued.
// A stage's `full` barrier counts the tap's bytes from all CS copies, its `empty` barrier the CS
// CTAs that finished reading it (their wgmmas done) before any of them copies the next tap in.
#pragma once

#include "common/cuda_cluster.cuh"
#include "engine/conv3x3_wgmma_kernel.cuh"

namespace priormotion::conv3x3_wgmma {

enum Layout : int { kInterleave = 0, kSw128 = 1, kSw128Base = 2 };

// Halo columns (8 * WG + 2) and, swizzled, the pixel slots of a row block (whole 8-row atoms).
template <int WG>
__host__ __device__ constexpr int halo_cols() { return 8 * WG + 2; }
template <int WG>
__host__ __device__ constexpr int halo_slots() { return (halo_cols<WG>() + 7) / 8 * 8; }
template <int CIN, int L, int WG = 1>
__host__ __device__ constexpr int bulk_halo_bytes() {
  return L == kInterleave ? kHalo * (CIN / 8) * halo_cols<WG>() * 16
                          : kHalo * ((CIN + 63) / 64) * halo_slots<WG>() * 128;
}
template <int CIN, int NT, int L>
__host__ __device__ constexpr int bulk_tap_bytes() {
  return L == kInterleave ? tap_bytes<CIN, NT>() : ((CIN + 63) / 64) * NT * 128;
}
template <int CIN, int NT, int L, int WG = 1>
__host__ __device__ constexpr int bulk_smem_bytes() {  // + alignment slack, 8 barriers
  return 1024 + bulk_halo_bytes<CIN, L, WG>() + 4 * bulk_tap_bytes<CIN, NT, L>() + 8 * 8;
}

// WG warpgroups a CTA (1 or 2), each an 8 x 8-pixel block of the tile: the same weight taps serve
// WG blocks (half the L2 traffic a pixel at WG 2) and the SM has 4 * WG warps.
// Launched in clusters of CS along x (cudaLaunchKernelEx's cluster attribute: no __cluster_dims__,
// which the sm_80 pass of a build rejects); the body is sm_90 code (elsewhere it traps).
template <typename T, int CIN, int NT, int CS, int L, int WG = 1>
__global__ void __launch_bounds__(kThreads * WG, 1) conv3x3_wgmma_bulk_kernel(const Args a) {
  static_assert(WG == 1 || WG == 2, "warpgroups a CTA");
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ < 900
  __trap();
#else
  constexpr int S = 4, D = 3, C8 = CIN / 8, R = NT / 2, CB = (CIN + 63) / 64;
  constexpr int HX = halo_cols<WG>(), SL = halo_slots<WG>();
  constexpr int TAP = bulk_tap_bytes<CIN, NT, L>(), PART = TAP / CS;
  static_assert(TAP % (16 * CS) == 0 && CIN % 16 == 0 && NT % 16 == 0, "shape");
  extern __shared__ unsigned char smem_raw[];
  // 1024-byte aligned: a swizzled row's phase is its address bits 7-9.
  unsigned char* smem = reinterpret_cast<unsigned char*>(
      (reinterpret_cast<uintptr_t>(smem_raw) + 1023) & ~static_cast<uintptr_t>(1023));
  unsigned char* s_halo = smem;
  unsigned char* s_w = smem + bulk_halo_bytes<CIN, L, WG>();
  uint64_t* full = reinterpret_cast<uint64_t*>(s_w + S * TAP);
  uint64_t* empty = full + S;
  const int tid = threadIdx.x;
  const uint32_t rank = CS > 1 ? cuda_cluster::rank() : 0;
  const Tile tl = tile_of<WG>(a);
  const int col = 8 * (tid / kThreads);  // this warpgroup's block, in halo columns
  const int slice = blockIdx.y;
  const unsigned char* wsl = static_cast<const unsigned char*>(a.w) + static_cast<int64_t>(slice) * kTaps * TAP;
  if (tid == 0) {
#pragma unroll
    for (int s = 0; s < S; ++s) {
      cuda_cluster::mbar_init(&full[s], 1);
      cuda_cluster::mbar_init(&empty[s], CS);
    }
    cuda_cluster::fence_mbar_init();
  }
  if constexpr (L == kInterleave)
    load_halo<T, CIN, HX>(a, tl, s_halo, [](int hy, int hx, int c8) { return ((hy * C8 + c8) * HX + hx) * 16; });
  else
    load_halo<T, CIN, HX>(a, tl, s_halo, [](int hy, int hx, int c8) {
      return ((hy * CB + (c8 >> 3)) * SL + hx) * 128 + 16 * ((c8 & 7) ^ (hx & 7));
    });
  cuda_mma::cp_async_commit();
  if constexpr (CS > 1)
    cuda_cluster::sync();  // every CTA's barriers are initialised before a copy completes on them
  else
    __syncthreads();
  const auto issue = [&](int t) {  // thread 0: this CTA's part of tap t (CS > 1: to every CTA)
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
  cuda_wgmma::fence_async_smem();  // the halo (cp.async) is read by the tensor cores
  __syncthreads();

  float d[R];
#pragma unroll
  for (int i = 0; i < R; ++i) d[i] = 0.0f;
  for (int t = 0; t < kTaps; ++t) {
    cuda_cluster::mbar_wait(&full[t % S], (t / S) & 1);
    __syncwarp();  // the wgmma instructions below are .aligned: every lane of the warp together
    const int dy = t / 3, dx = t % 3;
    const unsigned char* b0 = s_w + (t % S) * TAP;
    cuda_wgmma::fence_operands(d);
    cuda_wgmma::fence();
    if constexpr (L == kInterleave) {
      const uint64_t da = cuda_wgmma::smem_desc(s_halo + (dy * C8 * HX + col + dx) * 16, HX * 16, C8 * HX * 16);
      const uint64_t db = cuda_wgmma::smem_desc(b0, NT * 16, 128);
#pragma unroll
      for (int kc = 0; kc < CIN / 16; ++kc)  // 16 channels: two core matrices of A and of B
        cuda_wgmma::wgmma_ss<T, NT>(d, cuda_wgmma::desc_advance(da, 2 * kc * HX * 16),
                                    cuda_wgmma::desc_advance(db, 2 * kc * NT * 16), 1);
    } else {
      const unsigned char* a0 = s_halo + (dy * CB * SL + col + dx) * 128;  // phase dx: col is whole atoms
#pragma unroll
      for (int kc = 0; kc < CIN / 16; ++kc) {  // block kc / 4, 32 bytes (16 channels) kc % 4 into its rows
        const int blk = kc >> 2, kb = 32 * (kc & 3);
        const uint64_t da =
            cuda_wgmma::smem_desc_sw128(a0 + blk * SL * 128 + kb, CB * SL * 128, L == kSw128Base ? dx : 0);
        const uint64_t db = cuda_wgmma::smem_desc_sw128(b0 + blk * NT * 128 + kb, 1024, 0);
        cuda_wgmma::wgmma_ss<T, NT>(d, da, db, 1);
      }
    }
    cuda_wgmma::commit();
    cuda_wgmma::wait<1>();  // tap t - 1's wgmmas are done
    cuda_wgmma::fence_operands(d);
    __syncthreads();        // ... in every warp of every warpgroup
    if (tid == 0) {
      if (t >= 1) {
        if constexpr (CS > 1) {
          for (int r = 0; r < CS; ++r) cuda_cluster::mbar_arrive_remote(&empty[(t - 1) % S], r);
        } else {
          cuda_cluster::mbar_arrive(&empty[(t - 1) % S]);
        }
      }
      const int u = t + D;  // into tap u - S's stage once every CTA has read it
      if (u < kTaps) {
        if (u >= S) cuda_cluster::mbar_wait(&empty[u % S], (u / S - 1) & 1);
        issue(u);
      }
    }
    __syncwarp();  // warp 0 reconverges after thread 0's producer step
  }
  cuda_wgmma::wait<0>();
  cuda_wgmma::fence_operands(d);
  epilogue<T, NT>(a, d, tl, slice);
  if constexpr (CS > 1) cuda_cluster::sync();  // no CTA exits while another may still arrive on its barriers
#endif
}

}  // namespace priormotion::conv3x3_wgmma
