// SPDX-License-Identifier: Apache-2.0
// The fused rollout with one grid barrier a step ($PRIORMOTION_SGRU_PHASES=1, sgru_rollout_fused.h;
// written in session 32 without a GPU: compile-checked only, opt-in until its tests and
// compute-sanitizer have run). sgru_rollout_fused.cu separates each step's gates from its
// candidate by a second grid barrier, because the candidate's 3 x 3 convolution reads r * h on the
// neighbour tiles. Here each 8 x 8 tile's pair of CTAs is a 2-CTA thread-block cluster, and:
//   1. both load h's 12 x 12 halo (two rings); each computes its 32 r channels on the tile's
//      10 x 10 region (the tile and one ring: 100 pixels as 7 m16 tiles, the ring's r computed
//      again by the neighbour tiles' CTAs, with the same operands in the same order: the same
//      bits) and writes r * h into its own and its peer's shared memory (distributed shared
//      memory), zero outside the image;
//   2. one cluster barrier; then each computes its 32 u channels (from the h halo) and its 32
//      candidate channels (from the 10 x 10 r * h) for the tile's 64 pixels with the same warp
//      tiling, so a thread holds u and the candidate of the same (pixel, channel) and updates h
//      in registers: no u or r * h in global memory;
//   3. one grid barrier before the next step reads h.
// So a step is one grid barrier, one L2 round trip for the halo and one cluster barrier, where the
// two-barrier kernel has two of each (plus u and r * h through L2), for 25% more MMA work (the
// ring's r). Every stored value is computed as the two-barrier kernel computes it: the same bits.
// Needs a cooperative launch in 2-CTA clusters (tools/gpu_probe_coop_cluster.cu asks a GPU).
#include <c10/cuda/CUDAException.h>
#include <cooperative_groups.h>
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

namespace cg = cooperative_groups;
using cuda_mma::pack2;
using cuda_mma::unpack2;

constexpr int kC = kFusedHid;        // hid
constexpr int kHalf = kC / 2;        // channels of u, r and the candidate a CTA computes
constexpr int kTile = 8;             // output tile edge
constexpr int kRegion = kTile + 2;   // 10: the tile and one ring (where r * h is needed)
constexpr int kHalo = kTile + 4;     // 12: two rings (where h is needed)
constexpr int kRegionPix = kRegion * kRegion, kRegionRows = 112;  // 7 m16 tiles
constexpr int kPixStride = kC + 8;   // 72 elements = 144 B: ldmatrix rows hit distinct banks
constexpr int kK = 9 * kC;           // 576, ordered (tap, channel) as channels-last weights
constexpr int kWStride = kK + 8;     // 584 elements = 1168 B
constexpr int kBlockThreads = 256;   // 8 warps
constexpr size_t kSmemBytes =
    sizeof(uint16_t) * (static_cast<size_t>(3 * kHalf) * kWStride +
                        static_cast<size_t>(kHalo * kHalo + kRegionPix) * kPixStride);

// The lane's 16 rows x (NT * 8) channels of a 3 x 3 convolution from a map src_w pixels wide
// (sgru_conv_rows.cuh: the two-barrier kernel's MMA order, so the same sums).
template <typename T, int NT>
__device__ __forceinline__ void conv3x3(const uint16_t* a_row, int src_w, const uint16_t* w_s, int n0,
                                        int lane, float (&acc)[NT][4]) {
  conv3x3_rows<T, NT, kC, kPixStride, kWStride>(a_row, src_w, w_s, n0, lane, acc);
}

template <typename T, Candidate kAct>
__global__ void __launch_bounds__(kBlockThreads, 1) one_barrier_rollout_kernel(const FusedRolloutArgs a) {
  extern __shared__ __align__(16) uint16_t smem[];
  uint16_t* wr_s = smem;                       // [32][kWStride] this half's r rows of wg
  uint16_t* wu_s = wr_s + kHalf * kWStride;    // [32][kWStride] its u rows
  uint16_t* wc_s = wu_s + kHalf * kWStride;    // [32][kWStride] its candidate rows of wc
  uint16_t* hh = wc_s + kHalf * kWStride;      // [12 x 12][kPixStride] h, origin (y0 - 2, x0 - 2)
  uint16_t* rhs = hh + kHalo * kHalo * kPixStride;  // [10 x 10][kPixStride] r * h, origin (y0 - 1, x0 - 1)
  cg::cluster_group cluster = cg::this_cluster();
  const int half = static_cast<int>(cluster.block_rank());  // the pair's CTAs: ranks 0 and 1
  uint16_t* peer_rhs = cluster.map_shared_rank(rhs, half ^ 1);
  const int slot = blockIdx.x >> 1, slots = gridDim.x >> 1;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, g = lane >> 2, q = lane & 3;
  const int H = a.height, W = a.width;

  {  // This half's weight rows, read once for the whole rollout.
    constexpr int kChunks = kK / 8;  // 16-byte chunks a row
    const uint4* wg = reinterpret_cast<const uint4*>(a.wg);
    const uint4* wc = reinterpret_cast<const uint4*>(a.wc);
    for (int i = threadIdx.x; i < 3 * kHalf * kChunks; i += kBlockThreads) {
      const int row = i / kChunks, col = i - row * kChunks, which = row / kHalf, k = row - which * kHalf;
      const uint4* src = which == 0   ? wg + (kC + half * kHalf + k) * kChunks        // r: gate rows 64..
                         : which == 1 ? wg + (half * kHalf + k) * kChunks             // u: gate rows 0..
                                      : wc + (half * kHalf + k) * kChunks;            // candidate
      *reinterpret_cast<uint4*>(wr_s + row * kWStride + col * 8) = __ldg(src + col);
    }
  }  // (ordered before their reads by the __syncthreads after the first halo load)

  const int tiles_x = (W + kTile - 1) / kTile, tiles_y = (H + kTile - 1) / kTile;
  const int tiles_per_image = tiles_x * tiles_y, tiles = a.batch * tiles_per_image;
  const int64_t plane = static_cast<int64_t>(a.batch) * H * W * kC;
  const T* gz = static_cast<const T*>(a.gz);
  const T* cz = static_cast<const T*>(a.cz);
  T* out = static_cast<T*>(a.out);
  unsigned arrivals = 0;
  // This lane's A row inside a 16-row tile, and its k-half (sgru_rollout_fused.cu's mapping).
  const int a_row_in_tile = (lane & 7) + ((lane >> 3) & 1) * 8, a_k = (lane >> 4) * 8;

  for (int step = 0; step < a.steps; ++step) {
    const T* h = step == 0 ? static_cast<const T*>(a.h0) : out + (step - 1) * plane;
    T* h_next = out + step * plane;
    for (int tile = slot; tile < tiles; tile += slots) {  // both CTAs of a cluster: the same tiles
      const int b = tile / tiles_per_image, rt = tile - b * tiles_per_image;
      const int y0 = rt / tiles_x * kTile, x0 = (rt - rt / tiles_x * tiles_x) * kTile;
      // h's 12 x 12 halo (zero outside the image).
#pragma unroll 4
      for (int i = threadIdx.x; i < kHalo * kHalo * 8; i += kBlockThreads) {
        const int pix = i >> 3, chunk = i & 7, hy = pix / kHalo, hx = pix - hy * kHalo;
        const int y = y0 + hy - 2, x = x0 + hx - 2;
        uint4 v = make_uint4(0u, 0u, 0u, 0u);
        if (y >= 0 && y < H && x >= 0 && x < W)
          v = __ldcg(reinterpret_cast<const uint4*>(h + ((static_cast<int64_t>(b) * H + y) * W + x) * kC) + chunk);
        *reinterpret_cast<uint4*>(hh + pix * kPixStride + chunk * 8) = v;
      }
      __syncthreads();

      // 1. r on the 10 x 10 region: warp w < 7 takes rows 16w..16w+15 (rows >= 100 are padding,
      //    computed on pixel 0 and dropped), this half's 32 r channels.
      if (warp < kRegionRows / 16) {
        int p = warp * 16 + a_row_in_tile;
        if (p >= kRegionPix) p = 0;
        const int py = p / kRegion, px = p - py * kRegion;  // region pixel = h halo (py + dy, px + dx) at tap (dy, dx)
        float acc[4][4];
        conv3x3<T, 4>(hh + (py * kHalo + px) * kPixStride + a_k, kHalo, wr_s, 0, lane, acc);
#pragma unroll
        for (int hr = 0; hr < 2; ++hr) {
          const int rp = warp * 16 + g + hr * 8;
          if (rp >= kRegionPix) continue;
          const int ry = rp / kRegion, rx = rp - ry * kRegion, y = y0 + ry - 1, x = x0 + rx - 1;
          const bool inside = y >= 0 && y < H && x >= 0 && x < W;
          const int64_t pix = (static_cast<int64_t>(b) * H + y) * W + x;
#pragma unroll
          for (int nt = 0; nt < 4; ++nt) {
            const int ch = half * kHalf + nt * 8 + 2 * q;  // r channel = rh channel, 0..63
            uint32_t v = 0u;                             // r * h is zero padding outside the image
            if (inside) {
              const float2 zz = unpack2<T>(__ldg(reinterpret_cast<const unsigned*>(gz + pix * a.gz_stride + kC + ch)));
              const float s0 = sigmoid_f32(acc[nt][2 * hr] + zz.x), s1 = sigmoid_f32(acc[nt][2 * hr + 1] + zz.y);
              const float2 hv = unpack2<T>(*reinterpret_cast<const uint32_t*>(
                  hh + ((ry + 1) * kHalo + rx + 1) * kPixStride + ch));
              v = pack2<T>(s0 * hv.x, s1 * hv.y);
            }
            *reinterpret_cast<uint32_t*>(rhs + rp * kPixStride + ch) = v;
            *reinterpret_cast<uint32_t*>(peer_rhs + rp * kPixStride + ch) = v;
          }
        }
      }
      cluster.sync();  // both halves of r * h in both CTAs' shared memory

      // 2. u (from h) and the candidate (from r * h) for the tile's 64 pixels: warp (wm, wn) takes
      //    pixels 16wm.. and this half's channels 16wn.., the same (pixel, channel) for both.
      {
        const int wm = warp & 3, wn = warp >> 2, n0 = wn * 16;
        const int p = wm * 16 + a_row_in_tile, py = p >> 3, px = p & 7;
        float au[2][4], ac[2][4];
        conv3x3<T, 2>(hh + ((py + 1) * kHalo + px + 1) * kPixStride + a_k, kHalo, wu_s, n0, lane, au);
        conv3x3<T, 2>(rhs + (py * kRegion + px) * kPixStride + a_k, kRegion, wc_s, n0, lane, ac);
#pragma unroll
        for (int hr = 0; hr < 2; ++hr) {
          const int tp = wm * 16 + g + hr * 8, ty = tp >> 3, tx = tp & 7, y = y0 + ty, x = x0 + tx;
          if (y >= H || x >= W) continue;
          const int64_t pix = (static_cast<int64_t>(b) * H + y) * W + x;
#pragma unroll
          for (int nt = 0; nt < 2; ++nt) {
            const int ch = half * kHalf + n0 + nt * 8 + 2 * q;  // u / candidate / h channel
            const float2 zu = unpack2<T>(__ldg(reinterpret_cast<const unsigned*>(gz + pix * a.gz_stride + ch)));
            const float2 zc = unpack2<T>(__ldg(reinterpret_cast<const unsigned*>(cz + pix * a.cz_stride + ch)));
            const float2 hv = unpack2<T>(*reinterpret_cast<const uint32_t*>(
                hh + ((ty + 2) * kHalo + tx + 2) * kPixStride + ch));
            const float u0 = sigmoid_f32(au[nt][2 * hr] + zu.x), u1 = sigmoid_f32(au[nt][2 * hr + 1] + zu.y);
            const float c0 = candidate_f32<kAct>(ac[nt][2 * hr] + zc.x);
            const float c1 = candidate_f32<kAct>(ac[nt][2 * hr + 1] + zc.y);
            *reinterpret_cast<uint32_t*>(h_next + pix * kC + ch) =
                pack2<T>(fmaf(u0, c0 - hv.x, hv.x), fmaf(u1, c1 - hv.y, hv.y));
          }
        }
      }
      cluster.sync();  // the peer is done reading our r * h (and we ours, and h) before a next tile
    }
    if (step + 1 < a.steps) grid_barrier(a.barrier, ++arrivals * gridDim.x);
  }
}

template <typename T, Candidate kAct>
auto kernel_of() {
  return &one_barrier_rollout_kernel<T, kAct>;
}


cudaLaunchConfig_t launch_config(int grid, cudaStream_t stream, cudaLaunchAttribute (&attr)[2]) {
  cudaLaunchConfig_t cfg = {};
  cfg.gridDim = dim3(static_cast<unsigned>(grid));
  cfg.blockDim = dim3(kBlockThreads);
  cfg.dynamicSmemBytes = kSmemBytes;
  cfg.stream = stream;
  attr[0].id = cudaLaunchAttributeCooperative;  // co-residency, which the grid barrier needs
  attr[0].val.cooperative = 1;
  attr[1].id = cudaLaunchAttributeClusterDimension;  // each tile's pair of CTAs
  attr[1].val.clusterDim.x = 2;
  attr[1].val.clusterDim.y = 1;
  attr[1].val.clusterDim.z = 1;
  cfg.attrs = attr;
  cfg.numAttrs = 2;
  // $PRIORMOTION_SGRU_COOP_CLUSTER=0 (a measurement switch, for a driver that refuses cooperative
  // cluster launches): clusters alone. The grid is at most the co-resident clusters, so its CTAs
  // still all become resident once the kernels beside it finish, which the grid barrier needs.
  const char* coop = std::getenv("PRIORMOTION_SGRU_COOP_CLUSTER");
  if (coop != nullptr && std::string(coop) == "0") {
    cfg.attrs = attr + 1;
    cfg.numAttrs = 1;
  }
  return cfg;
}

}  // namespace

bool one_barrier_requested() {
  const char* v = std::getenv("PRIORMOTION_SGRU_PHASES");
  return v != nullptr && std::string(v) == "1";
}

int one_barrier_grid(bool bf16, int device, int64_t batch, int64_t height, int64_t width) {
  int major = 0, coop = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&major, cudaDevAttrComputeCapabilityMajor, device));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&coop, cudaDevAttrCooperativeLaunch, device));
  if (major < 9 || !coop) return 0;  // thread-block clusters: sm_90+
  const auto kernel = bf16 ? kernel_of<__nv_bfloat16, Candidate::kTanh>()
                           : kernel_of<__half, Candidate::kTanh>();
  // More than the default 48 KB of dynamic shared memory: 0 where the device cannot give it.
  if (!cuda_launch::try_allow_dynamic_shared_memory(reinterpret_cast<const void*>(kernel),
                                                    static_cast<int>(kSmemBytes)))
    return 0;
  const int64_t tiles = batch * ((height + kTile - 1) / kTile) * ((width + kTile - 1) / kTile);
  if (tiles > (int64_t{1} << 24)) return 0;
  cudaLaunchAttribute attr[2];
  cudaLaunchConfig_t cfg = launch_config(static_cast<int>(std::min<int64_t>(2 * tiles, 1 << 20)), nullptr, attr);
  cfg.attrs = attr + 1;  // the query takes the cluster shape only
  cfg.numAttrs = 1;
  int clusters = 0;
  if (cudaOccupancyMaxActiveClusters(&clusters, kernel, &cfg) != cudaSuccess) {
    (void)cudaGetLastError();
    return 0;
  }
  if (clusters < 1) return 0;
  return static_cast<int>(std::min<int64_t>(2 * static_cast<int64_t>(clusters), 2 * tiles));
}

void launch_one_barrier_rollout(const FusedRolloutArgs& a, bool bf16, Candidate act, int grid,
                                cudaStream_t stream) {
  TORCH_CHECK(grid >= 2 && grid % 2 == 0, "sgru_rollout: the one-barrier kernel's grid must be even, got ", grid);
  C10_CUDA_CHECK(cudaMemsetAsync(a.barrier, 0, sizeof(unsigned), stream));
  cudaLaunchAttribute attr[2];
  const cudaLaunchConfig_t cfg = launch_config(grid, stream, attr);
  launch_rollout(cfg, bf16, act, a, "one-barrier", [](auto dtype, auto candidate) {
    return kernel_of<typename decltype(dtype)::type, decltype(candidate)::value>();
  });
}

}  // namespace priormotion::sgru_cuda
