// SPDX-License-Identifier: Apache-2.0
// The fused rollout kernel (see sgru_rollout_fused.h). Work is split into 8 x 8-pixel tiles, each
// owned by a pair of CTAs ("halves"); a CTA keeps its half of the weights in shared memory for the
// whole rollout:
//   half 0: gate channels 0..63 (u) and candidate channels 0..31
//   half 1: gate channels 64..127 (r) and candidate channels 32..63
// One step is two phases separated by grid barriers:
//   A  load h's 10 x 10 halo; G = conv3x3(h, wg_half) + gz  (implicit GEMM, mma.sync m16n8k16,
//      M = 64 pixels, N = 64, K = 9 * 64); half 0 stores u = sigmoid(G) (fp32), half 1 stores
//      rh = sigmoid(G) * h (in T, as the per-step path's rh buffer)
//   B  load rh's halo; C = conv3x3(rh, wc_half) + cz (N = 32);
//      h' = h + u * (act(C) - h) into the step's slice of out.
// Data written inside the kernel (h of step >= 1, rh, u) is read with ld.global.cg: L1 is not
// coherent across SMs, and these buffers are rewritten every step.
// With a.flags (PRIORMOTION_SGRU_SYNC=neighbors), the grid barriers are replaced by per-tile
// flags: after each phase of a tile, each half publishes how many phases it has done, and a phase
// waits only for the tiles whose data it reads (or whose reads it overwrites), see wait_tiles.
// A grid barrier waits for the slowest of all CTAs and funnels every arrival through one counter;
// a tile's 3 x 3 neighbourhood is all that a step's 3 x 3 convolutions couple.
#include <c10/cuda/CUDAException.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <algorithm>
#include <cstdlib>
#include <string>

#include "common/cuda_launch.cuh"
#include "common/cuda_mma.cuh"
#include "ops/sgru_step/cuda/sgru_conv_rows.cuh"
#include "ops/sgru_step/cuda/sgru_gate_passes.cuh"
#include "ops/sgru_step/cuda/sgru_rollout_common.cuh"
#include "ops/sgru_step/cuda/sgru_rollout_fused.h"

namespace priormotion::sgru_cuda {
namespace {

using cuda_mma::pack2;
using cuda_mma::unpack2;

constexpr int kC = kFusedHid;            // hid
constexpr int kTile = 8;                 // output tile edge
constexpr int kHaloW = kTile + 2;        // 10
constexpr int kHaloPix = kHaloW * kHaloW;
constexpr int kPixStride = kC + 8;       // 72 elements = 144 B: ldmatrix rows hit distinct banks
constexpr int kK = 9 * kC;               // 576, ordered (tap, channel) as channels-last weights
constexpr int kWStride = kK + 8;         // 584 elements = 1168 B: likewise
constexpr int kGateN = kC;               // gate channels a CTA computes
constexpr int kCandN = kC / 2;           // candidate channels a CTA computes
constexpr int kBlockThreads = 256;            // 8 warps: 4 along the 64 pixels x 2 along N
constexpr size_t kSmemBytes =
    sizeof(uint16_t) * (static_cast<size_t>(kGateN + kCandN) * kWStride + kHaloPix * kPixStride);

struct Tile {
  int b, y0, x0;
};

__device__ __forceinline__ Tile tile_at(int tile, int tiles_x, int tiles_per_image) {
  const int b = tile / tiles_per_image, r = tile - b * tiles_per_image;
  const int ty = r / tiles_x;
  return {b, ty * kTile, (r - ty * tiles_x) * kTile};
}

// Waits (every thread of the CTA, like grid_barrier) until the flags this phase of tile `tile`
// (tile coordinates tx, ty of a tiles_x x tiles_y image) depends on reach `target` phases done.
// Flags are [tile][half]. Phase A of step s (target 2s) reads h of step s - 1 on the 3 x 3
// neighbour tiles (both halves wrote it: their candidate channels) and overwrites u and rh, which
// phase B of step s - 1 read there: both halves of all 9 tiles. Phase B (target 2s + 1) reads rh
// on the neighbours (half 1 wrote it) and u of its own tile (half 0). One thread polls each flag.
__device__ __forceinline__ void wait_tiles(const unsigned* flags, int tile, int tx, int ty,
                                           int tiles_x, int tiles_y, unsigned target, bool phase_b) {
  const int i = threadIdx.x;
  if (i < 18) {
    const int n = i >> 1, h = i & 1, dy = n / 3 - 1, dx = n % 3 - 1;
    const int y = ty + dy, x = tx + dx;
    if (y >= 0 && y < tiles_y && x >= 0 && x < tiles_x && (!phase_b || h == 1 || n == 4)) {
      const unsigned* f = flags + 2 * (tile + dy * tiles_x + dx) + h;
      wait_at_least(f, target, 20);
      __threadfence();
    }
  }
  __syncthreads();
}

// After every thread's stores of this tile's phase (the caller's __syncthreads): the half's flag
// says `done` phases are complete (fence, then a release store, as grid_barrier's arrival).
__device__ __forceinline__ void publish_tile(unsigned* flag, unsigned done) {
  if (threadIdx.x == 0) {
    __threadfence();
    asm volatile("st.release.gpu.global.u32 [%0], %1;" : : "l"(flag), "r"(done) : "memory");
  }
}

// The tile's 10 x 10 input halo (zero outside the image), all 64 channels, into shared memory.
template <typename T>
__device__ __forceinline__ void load_halo(uint16_t* halo, const T* src, Tile t, int H, int W) {
#pragma unroll 4
  for (int i = threadIdx.x; i < kHaloPix * 8; i += kBlockThreads) {
    const int pix = i >> 3, chunk = i & 7;
    const int hy = pix / kHaloW, hx = pix - hy * kHaloW;
    const int y = t.y0 + hy - 1, x = t.x0 + hx - 1;
    uint4 v = make_uint4(0u, 0u, 0u, 0u);
    if (y >= 0 && y < H && x >= 0 && x < W)
      v = __ldcg(reinterpret_cast<const uint4*>(
                     src + ((static_cast<int64_t>(t.b) * H + y) * W + x) * kC) + chunk);
    *reinterpret_cast<uint4*>(halo + pix * kPixStride + chunk * 8) = v;
  }
}

// acc[n8] = the warp's 16 pixels x (NT * 8) channels of conv3x3(halo, w_s rows n0 ..): pixel p of
// the warp is tile row wm * 2 + p / 8, column p % 8, whose taps read the halo from there.
template <typename T, int NT>
__device__ __forceinline__ void conv_tile(const uint16_t* halo, const uint16_t* w_s, int n0, int wm,
                                          int lane, float (&acc)[NT][4]) {
  const int p = (lane & 7) + ((lane >> 3) & 1) * 8;
  const uint16_t* a_row = halo + ((wm * 2 + (p >> 3)) * kHaloW + (p & 7)) * kPixStride + (lane >> 4) * 8;
  conv3x3_rows<T, NT, kC, kPixStride, kWStride>(a_row, kHaloW, w_s, n0, lane, acc);
}

// This lane's accumulator pixel (hr = 0: row g, 1: row g + 8 of the warp's 16) in the image, or
// -1 outside it (a partial tile at the right or bottom edge).
__device__ __forceinline__ int64_t lane_pixel(Tile t, int wm, int g, int hr, int H, int W,
                                              int& py, int& px) {
  const int p = g + hr * 8;
  py = wm * 2 + (p >> 3);
  px = p & 7;
  const int y = t.y0 + py, x = t.x0 + px;
  if (y >= H || x >= W) return -1;
  return (static_cast<int64_t>(t.b) * H + y) * W + x;
}

template <typename T, Candidate kAct>
__global__ void __launch_bounds__(kBlockThreads, 1) fused_rollout_kernel(const FusedRolloutArgs a) {
  extern __shared__ __align__(16) uint16_t smem[];
  uint16_t* wg_s = smem;                      // [kGateN][kWStride]
  uint16_t* wc_s = wg_s + kGateN * kWStride;  // [kCandN][kWStride]
  uint16_t* halo = wc_s + kCandN * kWStride;  // [kHaloPix][kPixStride]
  const int half = blockIdx.x & 1, slot = blockIdx.x >> 1, slots = gridDim.x >> 1;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  const int wm = warp & 3, wn = warp >> 2, g = lane >> 2, q = lane & 3;
  const int H = a.height, W = a.width;
  allow_dependent_launch();  // every CTA is resident: a step consumer may take the SMs' remainder

  {  // This half's weight rows, read once for the whole rollout.
    constexpr int kChunks = kK / 8;  // 16-byte chunks a row
    const uint4* wg = reinterpret_cast<const uint4*>(a.wg) + half * kGateN * kChunks;
    for (int i = threadIdx.x; i < kGateN * kChunks; i += kBlockThreads) {
      const int row = i / kChunks, col = i - row * kChunks;
      *reinterpret_cast<uint4*>(wg_s + row * kWStride + col * 8) = __ldg(wg + i);
    }
    const uint4* wc = reinterpret_cast<const uint4*>(a.wc) + half * kCandN * kChunks;
    for (int i = threadIdx.x; i < kCandN * kChunks; i += kBlockThreads) {
      const int row = i / kChunks, col = i - row * kChunks;
      *reinterpret_cast<uint4*>(wc_s + row * kWStride + col * 8) = __ldg(wc + i);
    }
  }  // (the __syncthreads after the first halo load orders these stores before their reads)

  const int tiles_x = (W + kTile - 1) / kTile, tiles_y = (H + kTile - 1) / kTile;
  const int tiles_per_image = tiles_x * tiles_y, tiles = a.batch * tiles_per_image;
  const int64_t plane = static_cast<int64_t>(a.batch) * H * W * kC;
  const T* gz = static_cast<const T*>(a.gz);
  const T* cz = static_cast<const T*>(a.cz);
  T* out = static_cast<T*>(a.out);
  T* rh = static_cast<T*>(a.rh);
  unsigned arrivals = 0;

  for (int step = 0; step < a.steps; ++step) {
    const T* h = step == 0 ? static_cast<const T*>(a.h0) : out + (step - 1) * plane;
    T* h_next = out + step * plane;

    // Phase A: the gates of this half.
    for (int tile = slot; tile < tiles; tile += slots) {
      const Tile t = tile_at(tile, tiles_x, tiles_per_image);
      // The z terms first (read-only inputs), so their latency hides behind the halo and MMAs.
      uint32_t z[4][2];
#pragma unroll
      for (int hr = 0; hr < 2; ++hr) {
        int py, px;
        const int64_t pix = lane_pixel(t, wm, g, hr, H, W, py, px);
#pragma unroll
        for (int nt = 0; nt < 4; ++nt) {
          const int ch = half * kGateN + wn * 32 + nt * 8 + 2 * q;
          z[nt][hr] = pix < 0 ? 0u
                              : __ldg(reinterpret_cast<const unsigned*>(gz + pix * a.gz_stride + ch));
        }
      }
      if (a.flags && step > 0)
        wait_tiles(a.flags, tile, t.x0 / kTile, t.y0 / kTile, tiles_x, tiles_y, 2u * step, false);
      load_halo(halo, h, t, H, W);
      __syncthreads();
      float acc[4][4];
      conv_tile<T, 4>(halo, wg_s, wn * 32, wm, lane, acc);
#pragma unroll
      for (int hr = 0; hr < 2; ++hr) {
        int py, px;
        const int64_t pix = lane_pixel(t, wm, g, hr, H, W, py, px);
        if (pix < 0) continue;
#pragma unroll
        for (int nt = 0; nt < 4; ++nt) {
          const int ch = wn * 32 + nt * 8 + 2 * q;  // channel of u or r, 0..63
          const float2 zz = unpack2<T>(z[nt][hr]);
          const float s0 = sigmoid_f32(acc[nt][2 * hr] + zz.x);
          const float s1 = sigmoid_f32(acc[nt][2 * hr + 1] + zz.y);
          if (half == 0) {
            *reinterpret_cast<float2*>(a.u + pix * kC + ch) = make_float2(s0, s1);
          } else {
            const float2 hv = unpack2<T>(*reinterpret_cast<const uint32_t*>(
                halo + ((py + 1) * kHaloW + px + 1) * kPixStride + ch));
            *reinterpret_cast<uint32_t*>(rh + pix * kC + ch) = pack2<T>(s0 * hv.x, s1 * hv.y);
          }
        }
      }
      __syncthreads();  // the halo is reloaded by the next tile
      if (a.flags) publish_tile(a.flags + 2 * tile + half, 2u * step + 1);
    }
    if (!a.flags) grid_barrier(a.barrier, ++arrivals * gridDim.x, a.lean_barrier != 0);

    // Phase B: this half's candidate channels and the state update.
    for (int tile = slot; tile < tiles; tile += slots) {
      const Tile t = tile_at(tile, tiles_x, tiles_per_image);
      uint32_t zc[2][2], hh[2][2];
      float2 uu[2][2];
#pragma unroll
      for (int hr = 0; hr < 2; ++hr) {  // the read-only z term first: its latency hides behind the wait
        int py, px;
        const int64_t pix = lane_pixel(t, wm, g, hr, H, W, py, px);
#pragma unroll
        for (int nt = 0; nt < 2; ++nt) {
          const int ch = half * kCandN + wn * 16 + nt * 8 + 2 * q;
          zc[nt][hr] = pix < 0 ? 0u
                               : __ldg(reinterpret_cast<const unsigned*>(cz + pix * a.cz_stride + ch));
        }
      }
      if (a.flags)
        wait_tiles(a.flags, tile, t.x0 / kTile, t.y0 / kTile, tiles_x, tiles_y, 2u * step + 1, true);
#pragma unroll
      for (int hr = 0; hr < 2; ++hr) {
        int py, px;
        const int64_t pix = lane_pixel(t, wm, g, hr, H, W, py, px);
#pragma unroll
        for (int nt = 0; nt < 2; ++nt) {
          const int ch = half * kCandN + wn * 16 + nt * 8 + 2 * q;
          if (pix < 0) {
            hh[nt][hr] = 0u;
            uu[nt][hr] = make_float2(0.0f, 0.0f);
            continue;
          }
          hh[nt][hr] = __ldcg(reinterpret_cast<const unsigned*>(h + pix * kC + ch));
          uu[nt][hr] = __ldcg(reinterpret_cast<const float2*>(a.u + pix * kC + ch));
        }
      }
      load_halo(halo, static_cast<const T*>(rh), t, H, W);
      __syncthreads();
      float acc[2][4];
      conv_tile<T, 2>(halo, wc_s, wn * 16, wm, lane, acc);
#pragma unroll
      for (int hr = 0; hr < 2; ++hr) {
        int py, px;
        const int64_t pix = lane_pixel(t, wm, g, hr, H, W, py, px);
        if (pix < 0) continue;
#pragma unroll
        for (int nt = 0; nt < 2; ++nt) {
          const int ch = half * kCandN + wn * 16 + nt * 8 + 2 * q;
          const float2 zz = unpack2<T>(zc[nt][hr]), hv = unpack2<T>(hh[nt][hr]);
          const float c0 = candidate_f32<kAct>(acc[nt][2 * hr] + zz.x);
          const float c1 = candidate_f32<kAct>(acc[nt][2 * hr + 1] + zz.y);
          *reinterpret_cast<uint32_t*>(h_next + pix * kC + ch) =
              pack2<T>(fmaf(uu[nt][hr].x, c0 - hv.x, hv.x), fmaf(uu[nt][hr].y, c1 - hv.y, hv.y));
        }
      }
      __syncthreads();
      if (a.flags) publish_tile(a.flags + 2 * tile + half, 2u * step + 2);
    }
    if (!a.flags && step + 1 < a.steps) grid_barrier(a.barrier, ++arrivals * gridDim.x, a.lean_barrier != 0);
  }
  // The counter now reads 2 * steps * gridDim.x once every CTA is through: step t is complete when
  // it reaches 2 * (t + 1) * gridDim.x (RolloutProgress, sgru_rollout_terms.h).
  if (!a.flags && a.steps > 0) grid_arrive(a.barrier);
}

template <typename T, Candidate kAct>
auto kernel_of() {
  return &fused_rollout_kernel<T, kAct>;
}


}  // namespace

bool neighbour_sync_requested() {
  const char* v = std::getenv("PRIORMOTION_SGRU_SYNC");
  return v != nullptr && std::string(v) == "neighbors";
}

bool lean_barrier_requested() {
  const char* v = std::getenv("PRIORMOTION_SGRU_BARRIER");
  return v == nullptr || std::string(v) != "fenced";
}

bool fused_rollout_requested() {
  const char* v = std::getenv("PRIORMOTION_SGRU_FUSED");
  return v == nullptr || std::string(v) != "0";
}

int fused_rollout_grid(bool bf16, int device, int64_t batch, int64_t height, int64_t width) {
  int major = 0, coop = 0, sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&major, cudaDevAttrComputeCapabilityMajor, device));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&coop, cudaDevAttrCooperativeLaunch, device));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, device));
  if (major < 8 || !coop) return 0;
  // Both candidates share the kernel's resources; the tanh instantiation stands for both.
  const auto kernel = bf16 ? kernel_of<__nv_bfloat16, Candidate::kTanh>()
                           : kernel_of<__half, Candidate::kTanh>();
  // More than the default 48 KB of dynamic shared memory: 0 where the device cannot give it.
  if (!cuda_launch::try_allow_dynamic_shared_memory(reinterpret_cast<const void*>(kernel),
                                                    static_cast<int>(kSmemBytes)))
    return 0;
  int per_sm = 0;
  if (cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kernel, kBlockThreads, kSmemBytes) !=
      cudaSuccess) {
    (void)cudaGetLastError();
    return 0;
  }
  const int64_t tiles = batch * ((height + kTile - 1) / kTile) * ((width + kTile - 1) / kTile);
  const int64_t resident = (static_cast<int64_t>(per_sm) * sms) & ~int64_t{1};
  // 32-bit tile and barrier arithmetic in the kernel.
  if (resident < 2 || tiles > (int64_t{1} << 24)) return 0;
  return static_cast<int>(std::min<int64_t>(resident, 2 * tiles));
}

void launch_fused_rollout(const FusedRolloutArgs& a, bool bf16, Candidate act, int grid,
                          cudaStream_t stream) {
  const int64_t tiles = static_cast<int64_t>(a.batch) * ((a.height + kTile - 1) / kTile) *
                       ((a.width + kTile - 1) / kTile);
  TORCH_CHECK(!a.flags || a.flags == a.barrier + 1, "sgru_rollout: the tile flags follow the counter");
  C10_CUDA_CHECK(cudaMemsetAsync(a.barrier, 0, sizeof(unsigned) * (a.flags ? 1 + 2 * tiles : 1),
                                 stream));
  cudaLaunchConfig_t cfg = {};
  cfg.gridDim = dim3(static_cast<unsigned>(grid));
  cfg.blockDim = dim3(kBlockThreads);
  cfg.dynamicSmemBytes = kSmemBytes;
  cfg.stream = stream;
  cudaLaunchAttribute attr[1];
  attr[0].id = cudaLaunchAttributeCooperative;  // co-residency, which the grid barriers need
  attr[0].val.cooperative = 1;
  cfg.attrs = attr;
  cfg.numAttrs = 1;
  launch_rollout(cfg, bf16, act, a, "fused", [](auto dtype, auto candidate) {
    return kernel_of<typename decltype(dtype)::type, decltype(candidate)::value>();
  });
}

}  // namespace priormotion::sgru_cuda
