// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of occupancy_stem, fp16/bf16 with C1 = C2 = 32 (MotionNet's conv_pre_1 + conv_pre_2);
// other shapes and float32 run the composite (occupancy_conv, then cuDNN).
//
// A CTA loops over 16 x 16 output tiles of one frame (persistent: the weights are staged once):
//   1. the 16-bit height mask of each of the tile's (16+4)^2 cells (the bytes of a grid row are
//      contiguous, so the loads coalesce). With kPrefetch ($PRIORMOTION_STEM_PREFETCH=1, on a
//      16-byte aligned grid) the tile's 20 cell rows arrive as raw 16-byte chunks by cp.async,
//      issued while the previous tile is computed (the first tile's before the weight staging),
//      and the masks are built from shared memory: the global latency leaves the tile's chain, and
//      the 13 strided byte loads a cell become ~1.4 chunk copies a thread. Measured (H200, session
//      25, in a graph): 51.8-52.0 us against 50.5-50.6 with the byte loads, so the mask loads were
//      not what the kernel waits on, and it stays opt-in;
//   2. x1 = conv_pre_1 on the (16+2)^2 halo pixels, exactly as occupancy_conv (bias, then the set
//      voxels' weights tap-major and bin-ascending, fp32, ReLU, one rounding to T), zero outside
//      the image (conv_pre_2's padding), into shared memory [pixel][32 + 8] (the +8: the 8 rows an
//      ldmatrix reads fall in distinct banks). With kListed (the default; $PRIORMOTION_STEM_X1=dense
//      turns it off) a first pass ORs each pixel's 9 cell masks: a pixel with no set voxel around
//      it (~75% of a LiDAR frame's) is relu(b1) rounded, copied from a row staged once, and only
//      the others are listed and summed, so a warp's 8 pixels of a sum are all occupied ones
//      (without the list, every pixel took 4 items of 9 mask loads and a warp ran as long as its
//      densest pixel). The same sums in the same order either way: the same bits;
//   3. conv_pre_2 as an implicit GEMM on tensor cores: each warp owns 2 tile rows (M = 32 pixels)
//      x 32 channels, K = 9 taps x 32 channels in 18 steps of mma.m16n8k16 (fp32 accumulators);
//      the A rows of a tap are the halo pixels shifted by it (ldmatrix), B is w2 as [n][k] rows;
//   4. bias + ReLU, rounded to T, staged in shared memory and stored as contiguous 16-byte rows.
// So the (B*T, 32, H, W) x1 map (21 MB a 5-frame 256 x 256 frame in fp16) never goes to DRAM.
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <torch/library.h>

#include <cstdlib>
#include <cstring>

#include "common/cuda_launch.cuh"
#include "common/cuda_mma.cuh"
#include "ops/occupancy_stem/occupancy_stem.h"

namespace priormotion {
namespace {

using cuda_mma::ldmatrix_x4;
using cuda_mma::mma_16816;
using cuda_mma::pack2;
using cuda_mma::relu_keep_nan;
using cuda_mma::rounded;

constexpr int kC = 32;                     // channels of both layers
constexpr int kTile = 16;                  // output tile kTile x kTile pixels
constexpr int kHalo = kTile + 2;           // x1 pixels a tile reads (18 x 18)
constexpr int kCells = kTile + 4;          // occupancy cells x1 reads (20 x 20)
constexpr int kXS = kC + 8;                // x1 pixel stride, in elements (80 bytes)
constexpr int kK = 9 * kC;                 // GEMM depth (288)
constexpr int kKS = kK + 8;                // w2 row stride, in elements (592 bytes)
constexpr int kWarps = 8, kThreads = 32 * kWarps;
constexpr int kMaxBins = 16;

struct Geometry {
  int frames, H, W, Z, tiles_x, tiles_y;
  int64_t bytes;  // of the whole grid: kPrefetch's chunks past its end are zero-filled
};

// kPrefetch: 16-byte chunks a raw cell row (20 cells of Z bytes from any 16-byte phase).
__host__ __device__ constexpr int raw_chunks(int Z) { return (15 + kCells * Z + 15) / 16; }

// Shared memory, in bytes from the start (all offsets 16-byte aligned).
struct Layout {
  int table, b1, b2, empty, w2, x1, mask, list, count, raw, total;
  __host__ __device__ Layout(int Z, bool prefetch) {
    table = 0;                                   // float [9][Z][kC]
    b1 = table + 9 * Z * kC * 4;                 // float [kC]
    b2 = b1 + kC * 4;                            // float [kC]
    empty = b2 + kC * 4;                         // T [kC]: x1 of a pixel with no voxel around it
    w2 = empty + kC * 2;                         // T [kC][kKS]
    x1 = w2 + kC * kKS * 2;                      // T [kHalo * kHalo][kXS]; reused for the output
    mask = x1 + kHalo * kHalo * kXS * 2;         // uint16 [kCells * kCells]
    list = mask + kCells * kCells * 2;           // uint16 [kHalo * kHalo]: pixels to sum
    count = list + kHalo * kHalo * 2;            // int: listed pixels
    raw = (count + 4 + 15) / 16 * 16;            // kPrefetch: uint8 [kCells][raw_chunks(Z) * 16]
    total = raw + (prefetch ? kCells * raw_chunks(Z) * 16 : 0);
  }
};



// The frame and origin of tile `tile` (frame-major, then tile rows).
__device__ __forceinline__ void tile_origin(const Geometry& g, int tile, int& f, int& y0, int& x0) {
  f = tile / (g.tiles_y * g.tiles_x);
  const int rem = tile % (g.tiles_y * g.tiles_x);
  y0 = (rem / g.tiles_x) * kTile;
  x0 = (rem % g.tiles_x) * kTile;
}

// Byte offset in the grid of cell (y, x0 - 2) of frame f: the start of a tile's cell row r =
// y - y0 + 2. Negative only for the first frame's first row at x0 = 0 (the cells left of the
// image); such bytes are never used.
__device__ __forceinline__ int64_t row_start(const Geometry& g, int f, int y, int x0) {
  return ((static_cast<int64_t>(f) * g.H + y) * g.W + (x0 - 2)) * g.Z;
}

// kPrefetch: tile `tile`'s cell rows inside the image as raw chunks into s_raw (one cp.async group
// a thread): row r holds the 16-byte chunks from row_start rounded down to 16, so cell c of it is
// at byte (row_start & 15) + c * Z. Chunks outside the grid are zero-filled (the bytes that are
// used always lie inside it).
__device__ __forceinline__ void issue_raw_rows(const uint8_t* bev, const Geometry& g, int tile,
                                               uint8_t* s_raw, int tid) {
  int f, y0, x0;
  tile_origin(g, tile, f, y0, x0);
  const int chunks = raw_chunks(g.Z);
  for (int i = tid; i < kCells * chunks; i += kThreads) {
    const int r = i / chunks, k = i % chunks, y = y0 - 2 + r;
    if (y < 0 || y >= g.H) continue;  // the row's masks are 0: nothing read
    const int64_t a = (row_start(g, f, y, x0) & ~int64_t{15}) + 16 * k;
    const int64_t left = g.bytes - a;
    const int valid = a < 0 ? 0 : static_cast<int>(left < 0 ? 0 : (left < 16 ? left : 16));
    cuda_mma::cp_async_16_partial(s_raw + (r * chunks + k) * 16, valid > 0 ? bev + a : bev, valid);
  }
  cuda_mma::cp_async_commit();
}

// x1 at halo pixel p = (r, c) of the tile, channels c0 .. c0 + 7, inside the image: bias, then the
// set voxels' weights tap-major and bin-ascending (occupancy_conv's order), ReLU, rounded to T.
template <typename T>
__device__ __forceinline__ uint4 x1_sum(const float* s_table, const float* s_b1,
                                        const uint16_t* s_mask, int Z, int r, int c, int c0) {
  float acc[8];
#pragma unroll
  for (int k = 0; k < 8; ++k) acc[k] = s_b1[c0 + k];
#pragma unroll
  for (int tap = 0; tap < 9; ++tap) {
    uint32_t m = s_mask[(r + tap / 3) * kCells + c + tap % 3];
    while (m) {  // ascending bins, as occupancy_conv
      const int z = __ffs(m) - 1;
      m &= m - 1;
      const float4* w = reinterpret_cast<const float4*>(s_table + (tap * Z + z) * kC + c0);
      const float4 a = w[0], b = w[1];
      acc[0] += a.x; acc[1] += a.y; acc[2] += a.z; acc[3] += a.w;
      acc[4] += b.x; acc[5] += b.y; acc[6] += b.z; acc[7] += b.w;
    }
  }
  return make_uint4(pack2<T>(relu_keep_nan(acc[0]), relu_keep_nan(acc[1])),
                    pack2<T>(relu_keep_nan(acc[2]), relu_keep_nan(acc[3])),
                    pack2<T>(relu_keep_nan(acc[4]), relu_keep_nan(acc[5])),
                    pack2<T>(relu_keep_nan(acc[6]), relu_keep_nan(acc[7])));
}

// w1 (32, Z, 3, 3) float32 contiguous; w2 (32, 3, 3, 32) = GEMM rows [n][tap*32 + cin] in T (the
// (32, 32, 3, 3) weight channels-last), 16-byte aligned; b1, b2: (32,) float32 or nullptr. Each
// CTA lays them out in shared memory (b2 rounded to T) once, so a call launches nothing but this
// kernel (the engines replay it in a CUDA graph).
// 3 CTAs an SM (shared memory allows 3): at most 85 registers a thread (the listed pass took 86).
template <typename T, bool kListed, bool kPrefetch>  // T: __half or __nv_bfloat16
__global__ void __launch_bounds__(kThreads, 3)
    occupancy_stem_kernel(const uint8_t* __restrict__ bev, const float* __restrict__ w1,
                          const float* __restrict__ b1, const T* __restrict__ w2,
                          const float* __restrict__ b2, T* __restrict__ out, Geometry g) {
  extern __shared__ __align__(16) unsigned char smem[];
  const Layout L(g.Z, kPrefetch);
  float* s_table = reinterpret_cast<float*>(smem + L.table);
  float* s_b1 = reinterpret_cast<float*>(smem + L.b1);
  float* s_b2 = reinterpret_cast<float*>(smem + L.b2);
  T* s_w2 = reinterpret_cast<T*>(smem + L.w2);
  T* s_empty = reinterpret_cast<T*>(smem + L.empty);
  T* s_x1 = reinterpret_cast<T*>(smem + L.x1);
  uint16_t* s_mask = reinterpret_cast<uint16_t*>(smem + L.mask);
  uint16_t* s_list = reinterpret_cast<uint16_t*>(smem + L.list);
  int* s_count = reinterpret_cast<int*>(smem + L.count);
  uint8_t* s_raw = smem + L.raw;
  const int tid = threadIdx.x, lane = tid % 32, warp = tid / 32;
  const int tiles = g.frames * g.tiles_y * g.tiles_x;
  // The first tile's cell rows travel while the weights are staged.
  if (kPrefetch && static_cast<int>(blockIdx.x) < tiles) issue_raw_rows(bev, g, blockIdx.x, s_raw, tid);

  // w1[c][z][tap] -> [(tap*Z + z)*C + c], in the table's order: consecutive threads store
  // consecutive words (conflict-free; in w1's order every thread of a warp hit one bank, and the
  // store wavefronts of this staging were most of the kernel's shared-memory traffic: ncu,
  // bench/results/nvidia-h100-80gb-hbm3.md, session 8) and read a strided gather from L2.
  #pragma unroll 4  // several loads in flight: each iteration waits on its global load
  for (int j = tid; j < 9 * g.Z * kC; j += kThreads) {
    const int c = j % kC, z = (j / kC) % g.Z, tap = j / (kC * g.Z);
    s_table[j] = w1[(c * g.Z + z) * 9 + tap];
  }
  if (tid < kC) {
    const float bias1 = b1 ? b1[tid] : 0.0f;
    s_b1[tid] = bias1;
    s_b2[tid] = b2 ? rounded(b2[tid], T{}) : 0.0f;
    // What x1_sum gives with no set voxel: relu(bias) rounded once (pack2's rounding).
    const uint32_t two = pack2<T>(relu_keep_nan(bias1), 0.0f);
    s_empty[tid] = *reinterpret_cast<const T*>(&two);
  }
  #pragma unroll 4  // several loads in flight: each iteration waits on its global load
  for (int i = tid; i < kC * kK / 8; i += kThreads) {  // rows of 288 -> stride kKS
    const int n = i / (kK / 8), k8 = i % (kK / 8);
    *reinterpret_cast<uint4*>(s_w2 + n * kKS + 8 * k8) =
        *reinterpret_cast<const uint4*>(w2 + n * kK + 8 * k8);
  }

  for (int tile = blockIdx.x; tile < tiles; tile += gridDim.x) {
    int f, y0, x0;
    tile_origin(g, tile, f, y0, x0);
    const uint8_t* frame = bev + static_cast<int64_t>(f) * g.H * g.W * g.Z;
    if constexpr (kPrefetch) cuda_mma::cp_async_wait<0>();  // this thread's chunks of this tile
    __syncthreads();  // the weights are staged; the previous tile's x1 and output are consumed;
                      // (kPrefetch) every thread's chunks of this tile have landed
    // 1. masks of cells (y0 - 2 + r, x0 - 2 + c)
    if (kListed && tid == 0) *s_count = 0;  // read after 2a's barrier below
    #pragma unroll 4  // several loads in flight: each iteration waits on its global load
    for (int i = tid; i < kCells * kCells; i += kThreads) {
      const int y = y0 - 2 + i / kCells, x = x0 - 2 + i % kCells;
      uint32_t m = 0;
      if (y >= 0 && y < g.H && x >= 0 && x < g.W) {
        const uint8_t* cell;
        if constexpr (kPrefetch)
          cell = s_raw + (i / kCells) * raw_chunks(g.Z) * 16 +
                 static_cast<int>(row_start(g, f, y, x0) & 15) + (i % kCells) * g.Z;
        else
          cell = frame + (static_cast<int64_t>(y) * g.W + x) * g.Z;
        #pragma unroll  // the (up to 16) byte loads issued together, not one latency each
        for (int z = 0; z < kMaxBins; ++z)
          if (z < g.Z) m |= uint32_t(cell[z] != 0) << z;
      }
      s_mask[i] = static_cast<uint16_t>(m);
    }
    __syncthreads();
    // The raw rows are consumed: the next tile's travel while this one is computed.
    if (kPrefetch && tile + static_cast<int>(gridDim.x) < tiles)
      issue_raw_rows(bev, g, tile + gridDim.x, s_raw, tid);
    // 2. x1 at halo pixels (y0 - 1 + r, x0 - 1 + c), 8 channels per item
    if constexpr (kListed) {
      // 2a. a pixel per thread: padding (zero) and voxel-free pixels (relu(b1)) are written here;
      // the others are listed (one shared atomic a warp). Every lane runs both rounds, so the
      // ballots see the full warp.
      for (int base = 0; base < kHalo * kHalo; base += kThreads) {
        const int p = base + tid, r = p / kHalo, c = p % kHalo;
        const int y = y0 - 1 + r, x = x0 - 1 + c;
        bool listed = false;
        if (p < kHalo * kHalo) {
          const bool inside = y >= 0 && y < g.H && x >= 0 && x < g.W;
          uint32_t any = 0;
#pragma unroll
          for (int tap = 0; tap < 9; ++tap) any |= s_mask[(r + tap / 3) * kCells + c + tap % 3];
          listed = inside && any != 0;
          if (!listed) {
            const uint4 zero = make_uint4(0, 0, 0, 0);
            const uint4* e = reinterpret_cast<const uint4*>(s_empty);
#pragma unroll
            for (int j = 0; j < kC / 8; ++j)
              *reinterpret_cast<uint4*>(s_x1 + p * kXS + 8 * j) = inside ? e[j] : zero;
          }
        }
        const uint32_t ballot = __ballot_sync(0xffffffffu, listed);
        if (ballot != 0) {
          const int leader = __ffs(ballot) - 1;
          int at = 0;
          if (lane == leader) at = atomicAdd(s_count, __popc(ballot));
          at = __shfl_sync(0xffffffffu, at, leader);
          if (listed) s_list[at + __popc(ballot & ((1u << lane) - 1))] = static_cast<uint16_t>(p);
        }
      }
      __syncthreads();
      // 2b. the listed pixels' sums, 4 items (channel groups) a pixel
      const int items = *s_count * (kC / 8);
      for (int i = tid; i < items; i += kThreads) {
        const int p = s_list[i / (kC / 8)], c0 = (i % (kC / 8)) * 8;
        *reinterpret_cast<uint4*>(s_x1 + p * kXS + c0) =
            x1_sum<T>(s_table, s_b1, s_mask, g.Z, p / kHalo, p % kHalo, c0);
      }
    } else {
      #pragma unroll 4  // several loads in flight: each iteration waits on its global load
      for (int i = tid; i < kHalo * kHalo * (kC / 8); i += kThreads) {
        const int p = i / (kC / 8), c0 = (i % (kC / 8)) * 8;
        const int r = p / kHalo, c = p % kHalo;
        const int y = y0 - 1 + r, x = x0 - 1 + c;
        uint4 packed = make_uint4(0, 0, 0, 0);  // outside the image: conv_pre_2's zero padding
        if (y >= 0 && y < g.H && x >= 0 && x < g.W)
          packed = x1_sum<T>(s_table, s_b1, s_mask, g.Z, r, c, c0);
        *reinterpret_cast<uint4*>(s_x1 + p * kXS + c0) = packed;
      }
    }
    __syncthreads();
    // 3. this warp's tile rows 2w and 2w + 1: acc[m][n] = rows of 16 pixels x 8 channels
    float acc[2][4][4] = {};
    const int a_row = lane % 8 + 8 * ((lane / 8) % 2), a_k = 8 * (lane / 16);  // ldmatrix roles
    const int b_n = lane % 8 + 8 * (lane / 16), b_k = 8 * ((lane / 8) % 2);
#pragma unroll
    for (int tap = 0; tap < 9; ++tap) {
      const int dy = tap / 3, dx = tap % 3;
#pragma unroll
      for (int kc = 0; kc < kC / 16; ++kc) {
        uint32_t a[2][4], b[2][4];
#pragma unroll
        for (int m = 0; m < 2; ++m)
          ldmatrix_x4(a[m], s_x1 + ((2 * warp + m + dy) * kHalo + a_row + dx) * kXS + 16 * kc + a_k);
#pragma unroll
        for (int nh = 0; nh < 2; ++nh)  // channels 16 nh .. 16 nh + 15: b[nh] = {b0, b1} x 2 tiles
          ldmatrix_x4(b[nh], s_w2 + (16 * nh + b_n) * kKS + tap * kC + 16 * kc + b_k);
#pragma unroll
        for (int m = 0; m < 2; ++m)
#pragma unroll
          for (int n = 0; n < 4; ++n)
            mma_16816<T>(acc[m][n], a[m], b[n / 2][2 * (n % 2)], b[n / 2][2 * (n % 2) + 1]);
      }
    }
    __syncthreads();  // every warp is done reading x1: its space takes the output rows
    // 4. epilogue: rows (2w + m) x 16 pixels x 32 channels, staged at stride kXS
    T* stage = s_x1 + warp * 2 * kTile * kXS;
    const int gq = lane / 4, q = lane % 4;
#pragma unroll
    for (int m = 0; m < 2; ++m)
#pragma unroll
      for (int n = 0; n < 4; ++n) {
        const int ch = 8 * n + 2 * q;
        const float bl = s_b2[ch], bh = s_b2[ch + 1];
        T* row0 = stage + (m * kTile + gq) * kXS + ch;
        *reinterpret_cast<uint32_t*>(row0) =
            pack2<T>(relu_keep_nan(acc[m][n][0] + bl), relu_keep_nan(acc[m][n][1] + bh));
        *reinterpret_cast<uint32_t*>(row0 + 8 * kXS) =
            pack2<T>(relu_keep_nan(acc[m][n][2] + bl), relu_keep_nan(acc[m][n][3] + bh));
      }
    __syncwarp();
    // 2 rows x 16 pixels x 64 bytes = 128 chunks of 16 bytes, 4 per lane
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      const int chunk = lane + 32 * j, px = chunk / 4, part = chunk % 4;
      const int m = px / kTile, x = x0 + px % kTile, y = y0 + 2 * warp + m;
      if (y < g.H && x < g.W)
        *reinterpret_cast<uint4*>(out + ((static_cast<int64_t>(f) * g.H + y) * g.W + x) * kC +
                                  8 * part) =
            *reinterpret_cast<const uint4*>(stage + px * kXS + 8 * part);
    }
  }
}

bool fused_applies(const at::Tensor& bev, const at::Tensor& w1, const at::Tensor& w2,
                   at::ScalarType dtype) {
  const int64_t frames = bev.size(0) * bev.size(1), H = bev.size(2), W = bev.size(3);
  const int64_t tiles = frames * ((H + kTile - 1) / kTile) * ((W + kTile - 1) / kTile);
  return (dtype == at::kHalf || dtype == at::kBFloat16) && w1.size(0) == kC && w2.size(0) == kC &&
         bev.size(4) <= kMaxBins && H < (1 << 24) && W < (1 << 24) && tiles < (int64_t{1} << 31);
}


// $PRIORMOTION_STEM_X1 (read at each launch, so a graph keeps the pass it captured): the listed pass
// (kListed: sums only the pixels with a set voxel around them) unless it is "dense". Listed is the
// default since session 19: the same bits, ~5% faster on an H100, memcheck and racecheck clean.
bool listed_x1() {
  const char* v = std::getenv("PRIORMOTION_STEM_X1");
  return v == nullptr || std::strcmp(v, "dense") != 0;
}

// $PRIORMOTION_STEM_PREFETCH (read at each launch, like $PRIORMOTION_STEM_X1): "1" stages each
// tile's cell rows by cp.async while the previous tile is computed (kPrefetch); anything else
// keeps the direct byte loads. Either way the same bits. A grid whose data is not 16-byte aligned
// (a view at an odd offset) always takes the direct loads: cp.async reads aligned chunks.
bool prefetch_rows(const at::Tensor& bev) {
  const char* v = std::getenv("PRIORMOTION_STEM_PREFETCH");
  return v != nullptr && std::strcmp(v, "1") == 0 && cuda_launch::is_aligned16(bev);
}

template <typename T, bool kListed, bool kPrefetch, typename Out>
void launch_pass(const at::Tensor& bev, const at::Tensor& w1, const std::optional<at::Tensor>& b1,
                 const at::Tensor& w2, const std::optional<at::Tensor>& b2, at::Tensor& out) {
  const int H = static_cast<int>(bev.size(2)), W = static_cast<int>(bev.size(3));
  Geometry g{static_cast<int>(bev.size(0) * bev.size(1)), H, W, static_cast<int>(bev.size(4)),
             (W + kTile - 1) / kTile, (H + kTile - 1) / kTile, bev.numel()};
  const Layout L(g.Z, kPrefetch);
  const void* kernel = reinterpret_cast<const void*>(occupancy_stem_kernel<T, kListed, kPrefetch>);
  const int dev = bev.device().index();
  cuda_launch::allow_dynamic_shared_memory(kernel, Layout(kMaxBins, kPrefetch).total, dev);
  const int blocks = cuda_launch::persistent_blocks(kernel, kThreads, L.total, dev,
                                                    int64_t(g.frames) * g.tiles_x * g.tiles_y);
  occupancy_stem_kernel<T, kListed, kPrefetch><<<blocks, kThreads, L.total, c10::cuda::getCurrentCUDAStream()>>>(
      reinterpret_cast<const uint8_t*>(bev.const_data_ptr()), w1.const_data_ptr<float>(),
      cuda_launch::ptr_or_null(b1), reinterpret_cast<const T*>(w2.const_data_ptr()), cuda_launch::ptr_or_null(b2),
      reinterpret_cast<T*>(out.mutable_data_ptr<Out>()), g);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T, typename Out>
void launch(const at::Tensor& bev, const at::Tensor& w1, const std::optional<at::Tensor>& b1,
            const at::Tensor& w2, const std::optional<at::Tensor>& b2, at::Tensor& out) {
  const bool listed = listed_x1(), prefetch = prefetch_rows(bev);
  if (listed && prefetch)
    launch_pass<T, true, true, Out>(bev, w1, b1, w2, b2, out);
  else if (listed)
    launch_pass<T, true, false, Out>(bev, w1, b1, w2, b2, out);
  else if (prefetch)
    launch_pass<T, false, true, Out>(bev, w1, b1, w2, b2, out);
  else
    launch_pass<T, false, false, Out>(bev, w1, b1, w2, b2, out);
}

at::Tensor occupancy_stem_cuda(const at::Tensor& bev_in, const at::Tensor& w1_in,
                               const std::optional<at::Tensor>& b1_in, const at::Tensor& w2_in,
                               const std::optional<at::Tensor>& b2_in, at::ScalarType dtype) {
  occupancy_stem_detail::check_inputs(bev_in, w1_in, b1_in, w2_in, b2_in, dtype);
  TORCH_CHECK(bev_in.is_cuda(), "bev must be a CUDA tensor here, got ", describe(bev_in));
  c10::cuda::CUDAGuard guard(bev_in.device());
  if (!fused_applies(bev_in, w1_in, w2_in, dtype))
    return occupancy_stem_detail::composite(bev_in, w1_in, b1_in, w2_in, b2_in, dtype);
  const at::Tensor bev = bev_in.contiguous();
  const int64_t frames = bev.size(0) * bev.size(1), H = bev.size(2), W = bev.size(3);
  at::Tensor out = at::empty({frames, kC, H, W}, bev.options().dtype(dtype),
                             at::MemoryFormat::ChannelsLast);
  if (out.numel() == 0) return out;
  // A contiguous float32 w1 and w2 in dtype, channels-last (the engine's), cost no kernel here.
  const at::Tensor w1 = w1_in.contiguous();
  const at::Tensor w2 =
      cuda_launch::aligned16(w2_in.to(dtype).contiguous(at::MemoryFormat::ChannelsLast));
  const std::optional<at::Tensor> b1 = cuda_launch::contiguous_or_none(b1_in),
                                  b2 = cuda_launch::contiguous_or_none(b2_in);
  if (dtype == at::kHalf)
    launch<__half, c10::Half>(bev, w1, b1, w2, b2, out);
  else
    launch<__nv_bfloat16, c10::BFloat16>(bev, w1, b1, w2, b2, out);
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("occupancy_stem", &occupancy_stem_cuda); }

}  // namespace priormotion
