// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of conv3x3_fused: fp16/bf16 with C_in and C_out multiples of 32 (kernel_applies);
// other shapes and float32 run the composite (cuDNN in float32, TF32 off, then the epilogue).
//
// Implicit GEMM on tensor cores: M = output pixels, N = C_out, K = 9 taps x C_in, mma.m16n8k16 with
// fp32 accumulators. A CTA owns kRows x 32 output pixels of one image x BN output channels and
// walks C_in in chunks of 32 channels, two chunks in flight (cp.async):
//   halo     the (kRows + 2) x 34 input pixels around the tile, 32 channels each, zero outside the
//            image (the padding): loaded once a chunk and read by all 9 taps, a tap's A rows being
//            the halo rows shifted by it (loading A per tap would read every input 9 times);
//   weights  the chunk's 9 x BN rows of 32 channels, ordered [tap][n] so that the 8 rows one
//            ldmatrix reads are consecutive.
// Every shared row is 64 bytes whose four 16-byte parts are XOR-swizzled by bits 1-2 of the row:
// the 8 consecutive rows an ldmatrix reads then fall in 8 distinct bank groups, whatever row they
// start at (the taps shift the start by 0-2 and 34-70 rows).
// A warp computes one or two tile rows (two m16 halves of 16 pixels each) x 32 or 64 channels
// (four or eight n8 tiles): Shape.
// Split over C_in (few output tiles, long reductions): the CTAs of a cluster take contiguous
// shares of the chunks, and rank 0 adds the others' float32 sums from their shared memory.
// Epilogue: + bias + add (widened) in float32, ReLU keeping NaN, one rounding, the channel pairs
// stored as 32-bit words.
#include <ATen/core/Tensor.h>
#include <ATen/cuda/CUDAContext.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cooperative_groups.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <torch/library.h>

#include <cstdlib>
#include <cstring>

#include "common/cuda_launch.cuh"
#include "common/cuda_mma.cuh"
#include "ops/conv3x3_fused/conv3x3_fused.h"

namespace priormotion {
namespace {

using cuda_mma::cp_async_16;
using cuda_mma::cp_async_16_or_zero;
using cuda_mma::cp_async_commit;
using cuda_mma::cp_async_wait;
using cuda_mma::ldmatrix_x4;
using cuda_mma::mma_16816;
using cuda_mma::pack2;
using cuda_mma::relu_keep_nan;
using cuda_mma::unpack2;

constexpr int kTW = 32;       // tile width in pixels (two m16 halves)
constexpr int kHW = kTW + 2;  // halo width
constexpr int kChunk = 32;    // input channels a K chunk: one 64-byte shared row a pixel or weight

// Element offset of 16-byte part j (0-3) of shared row r.
__device__ __forceinline__ int swz(int r, int j) { return r * kChunk + ((j ^ ((r >> 1) & 3)) << 3); }

struct Params {
  const void* x;       // (B, H, W, C_in) channels-last
  const void* w;       // (C_out, 3, 3, C_in): the (C_out, C_in, 3, 3) weight channels-last
  const float* bias;   // (C_out,) or nullptr
  const void* add;     // (B, H, W, C_out) or nullptr
  void* out;           // (B, H, W, C_out)
  int H, W, Cin, Cout, tiles_x, tiles_y;
  int split;           // CTAs of a cluster (blockIdx.z) sharing one tile's C_in chunks (1: none)
  bool relu;
};

// A warp computes kWR tile rows x 32 pixels x kWN output channels: (1, 32) is four n8 tiles of
// one row; (1, 64) eight, which halves the A fragments' shared-memory reads an mma; (2, 32) two
// rows, which halves the B fragments' (each at twice the accumulators).
template <int kRows, int BN, int kWN, int kWR>
struct Shape {
  static_assert(BN % kWN == 0 && (kWN == 32 || kWN == 64), "a warp takes 32 or 64 of BN channels");
  static_assert(kRows % kWR == 0 && (kWR == 1 || kWR == 2), "a warp takes 1 or 2 of kRows rows");
  static constexpr int kRowWarps = kRows / kWR;  // warps along the tile's rows
  static constexpr int kWarps = kRowWarps * (BN / kWN), kThreads = 32 * kWarps;
  static constexpr int kNT = kWN / 8;            // n8 tiles a warp
  static constexpr int kMT = 2 * kWR;            // m16 tiles a warp
  static constexpr int kHaloRows = (kRows + 2) * kHW;
  static constexpr int kWRows = 9 * BN;
  static constexpr int kStageElems = (kHaloRows + kWRows) * kChunk;
  static constexpr int kSmemBytes = 2 * kStageElems * 2;  // two stages of 16-bit elements
  // A split CTA's float32 partial sums reuse the stages: kMT x kNT x 4 a thread.
  static_assert(kThreads * kMT * kNT * 4 * 4 <= kSmemBytes, "the partial sums fit the stages");
};

template <typename T, int kRows, int BN, int kWN, int kWR>
__global__ void __launch_bounds__(Shape<kRows, BN, kWN, kWR>::kThreads)
    conv3x3_fused_kernel(Params p) {
  using S = Shape<kRows, BN, kWN, kWR>;
  constexpr int kNT = S::kNT, kMT = S::kMT;
  extern __shared__ __align__(16) unsigned char smem[];
  T* const stages = reinterpret_cast<T*>(smem);
  const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;
  const int ty = (warp % S::kRowWarps) * kWR, wn = warp / S::kRowWarps;  // first tile row, N part
  int t = blockIdx.x;
  const int tx = t % p.tiles_x;
  t /= p.tiles_x;
  const int y0 = (t % p.tiles_y) * kRows, x0 = tx * kTW, n0 = blockIdx.y * BN;
  const int64_t img = int64_t(t / p.tiles_y) * p.H * p.W;  // the image's first pixel
  const T* x = static_cast<const T*>(p.x);
  const T* w = static_cast<const T*>(p.w);
  // This CTA's C_in chunks [lo, hi): all of them, or with a split over a cluster (rank =
  // blockIdx.z) a contiguous share; a rank past the end has none (its partial sums are zero).
  const int chunks = p.Cin / kChunk, per = (chunks + p.split - 1) / p.split;
  const int lo = min(chunks, int(blockIdx.z) * per), hi = min(chunks, lo + per);

  const auto load = [&](int slot, int kc) {
    T* sh = stages + slot * S::kStageElems;
    T* sw = sh + S::kHaloRows * kChunk;
    const int c0 = kc * kChunk;
    for (int i = tid; i < S::kHaloRows * 4; i += S::kThreads) {
      const int r = i >> 2, j = i & 3, hy = r / kHW, hx = r - hy * kHW;
      const int y = y0 - 1 + hy, xx = x0 - 1 + hx;
      const bool inside = y >= 0 && y < p.H && xx >= 0 && xx < p.W;
      const T* src = inside ? x + (img + int64_t(y) * p.W + xx) * p.Cin + c0 + 8 * j : x;
      cp_async_16_or_zero(sh + swz(r, j), src, inside);
    }
    for (int i = tid; i < S::kWRows * 4; i += S::kThreads) {
      const int r = i >> 2, j = i & 3, tap = r / BN, n = r - tap * BN;
      cp_async_16(sw + swz(r, j), w + (int64_t(n0 + n) * 9 + tap) * p.Cin + c0 + 8 * j);
    }
  };

  float acc[kMT][kNT][4];  // m16 tile 2r + h: row ty + r, pixels 16h..16h + 15
#pragma unroll
  for (int m = 0; m < kMT; ++m)
#pragma unroll
    for (int n = 0; n < kNT; ++n)
#pragma unroll
      for (int e = 0; e < 4; ++e) acc[m][n][e] = 0.0f;
  // ldmatrix roles (cuda_mma.cuh's fragment layouts): A matrices (rows 0-7 | 8-15) x (k 0-7 | 8-15),
  // B matrices n 0-7 (k 0-7, k 8-15), then n 8-15.
  const int a_row = (lane & 7) + 8 * ((lane >> 3) & 1), a_part = lane >> 4;
  const int b_row = (lane & 7) + 8 * (lane >> 4), b_part = (lane >> 3) & 1;

  if (lo < hi) load(0, lo);
  cp_async_commit();
  for (int kc = lo; kc < hi; ++kc) {
    if (kc + 1 < hi) load((kc + 1 - lo) & 1, kc + 1);
    cp_async_commit();  // (an empty group on the last chunk keeps the count uniform)
    cp_async_wait<1>();  // chunk kc has landed (only kc + 1 may still be in flight)
    __syncthreads();
    const T* sh = stages + ((kc - lo) & 1) * S::kStageElems;
    const T* sw = sh + S::kHaloRows * kChunk;
#pragma unroll
    for (int tap = 0; tap < 9; ++tap) {
      const int dy = tap / 3, dx = tap % 3;
#pragma unroll
      for (int ks = 0; ks < 2; ++ks) {  // the chunk's two k16 steps: parts 2ks, 2ks + 1
        uint32_t a[kMT][4], b[kNT / 2][4];
#pragma unroll
        for (int mt = 0; mt < kMT; ++mt)
          ldmatrix_x4(a[mt], sh + swz((ty + mt / 2 + dy) * kHW + 16 * (mt % 2) + a_row + dx, 2 * ks + a_part));
#pragma unroll
        for (int nh = 0; nh < kNT / 2; ++nh)
          ldmatrix_x4(b[nh], sw + swz(tap * BN + kWN * wn + 16 * nh + b_row, 2 * ks + b_part));
#pragma unroll
        for (int mt = 0; mt < kMT; ++mt)
#pragma unroll
          for (int n = 0; n < kNT; ++n)
            mma_16816<T>(acc[mt][n], a[mt], b[n / 2][2 * (n % 2)], b[n / 2][2 * (n % 2) + 1]);
      }
    }
    __syncthreads();  // every warp is done with this slot before the next load refills it
  }

  if (p.split > 1) {
    // Rank 0 adds the other ranks' partial sums, read from their shared memory (DSMEM), in rank
    // order (the same bits every run), then alone runs the epilogue. The second cluster barrier
    // keeps every rank's shared memory alive until rank 0 has read it.
    namespace cg = cooperative_groups;
    cg::cluster_group cluster = cg::this_cluster();
    cp_async_wait<0>();
    float* part = reinterpret_cast<float*>(smem);  // [(mt * kNT + n) * 4 + e][thread]
    const unsigned rank = cluster.block_rank();
    if (rank != 0) {
#pragma unroll
      for (int m = 0; m < kMT; ++m)
#pragma unroll
        for (int n = 0; n < kNT; ++n)
#pragma unroll
          for (int e = 0; e < 4; ++e) part[((m * kNT + n) * 4 + e) * S::kThreads + tid] = acc[m][n][e];
    }
    cluster.sync();
    if (rank == 0)
      for (int r = 1; r < p.split; ++r) {
        const float* rp = cluster.map_shared_rank(part, r);
#pragma unroll
        for (int m = 0; m < kMT; ++m)
#pragma unroll
          for (int n = 0; n < kNT; ++n)
#pragma unroll
            for (int e = 0; e < 4; ++e) acc[m][n][e] += rp[((m * kNT + n) * 4 + e) * S::kThreads + tid];
      }
    cluster.sync();
    if (rank != 0) return;
  }
  const int g = lane >> 2, q = lane & 3;
  T* out = static_cast<T*>(p.out);
  const T* add = static_cast<const T*>(p.add);
#pragma unroll
  for (int r = 0; r < kWR; ++r) {
    const int y = y0 + ty + r;
    if (y >= p.H) break;
#pragma unroll
    for (int n = 0; n < kNT; ++n) {
      const int ch = n0 + kWN * wn + 8 * n + 2 * q;
      const float bl = p.bias ? p.bias[ch] : 0.0f, bh = p.bias ? p.bias[ch + 1] : 0.0f;
#pragma unroll
      for (int mh = 0; mh < 2; ++mh)
#pragma unroll
        for (int h = 0; h < 2; ++h) {  // fragment rows g and g + 8
          const int xx = x0 + 16 * mh + g + 8 * h;
          if (xx >= p.W) continue;
          const int64_t o = (img + int64_t(y) * p.W + xx) * p.Cout + ch;
          const float* a = acc[2 * r + mh][n];
          float v0 = a[2 * h] + bl, v1 = a[2 * h + 1] + bh;
          if (add) {
            const float2 s = unpack2<T>(*reinterpret_cast<const uint32_t*>(add + o));
            v0 += s.x;
            v1 += s.y;
          }
          if (p.relu) {
            v0 = relu_keep_nan(v0);
            v1 = relu_keep_nan(v1);
          }
          *reinterpret_cast<uint32_t*>(out + o) = pack2<T>(v0, v1);
        }
    }
  }
}

// The device's SM count, from ATen's cached properties (the tile-rows and split choices of every
// launch read it; a driver query each time cost two calls a launch).
int sm_count(int device) { return at::cuda::getDeviceProperties(device)->multiProcessorCount; }

// $PRIORMOTION_CONV3X3_ROWS = 2 or 4 fixes the tile rows (tests, benchmarks); otherwise 4 where
// that still gives two CTAs a multiprocessor, else 2 (more, smaller tiles for small maps).
int tile_rows(int64_t images, int64_t H, int64_t W, int64_t n_tiles, int device) {
  const char* v = std::getenv("PRIORMOTION_CONV3X3_ROWS");
  if (v && std::strcmp(v, "2") == 0) return 2;
  if (v && std::strcmp(v, "4") == 0) return 4;
  const int sms = sm_count(device);
  const int64_t tiles4 = images * ((H + 3) / 4) * ((W + kTW - 1) / kTW) * n_tiles;
  return tiles4 >= 2 * int64_t(sms) ? 4 : 2;
}

// C_in split over a cluster of CTAs where a layer has few output tiles and a long reduction
// (MotionNet's conv5_1: 64 tiles of 2 x 32 pixels x 64 channels and 24 chunks of C_in).
// $PRIORMOTION_CONV3X3_SPLIT = 1-8 fixes it (tests, benchmarks); =auto takes the largest of 2 and
// 4 that keeps tiles x split within two CTAs an SM and 3+ chunks a rank, else 1. Unset: 1 (no
// split): its tests pass on an H200 and memcheck is clean (session 24), but even split the kernel
// is slower than cuDNN's fused conv on these layers (bench/results/nvidia-h200.md, session 24).
int split_of(int64_t ctas, int chunks, int device) {
  const char* v = std::getenv("PRIORMOTION_CONV3X3_SPLIT");
  if (!v) return 1;
  const int n = std::atoi(v);
  if (n >= 1 && n <= 8) return n;
  if (std::strcmp(v, "auto") != 0) return 1;
  const int sms = sm_count(device);
  for (int s : {4, 2})
    if (ctas * s <= 2 * int64_t(sms) && chunks >= 3 * s) return s;
  return 1;
}

template <typename T, int kRows, int BN, int kWN, int kWR>
void launch_shape(const at::Tensor& x, const at::Tensor& w, const std::optional<at::Tensor>& bias,
                  const std::optional<at::Tensor>& add, bool relu, at::Tensor& out) {
  using S = Shape<kRows, BN, kWN, kWR>;
  const int H = static_cast<int>(x.size(2)), W = static_cast<int>(x.size(3));
  Params p{x.const_data_ptr(), w.const_data_ptr(), cuda_launch::ptr_or_null(bias),
           add ? add->const_data_ptr() : nullptr, out.mutable_data_ptr(), H, W,
           static_cast<int>(x.size(1)), static_cast<int>(w.size(0)), (W + kTW - 1) / kTW,
           (H + kRows - 1) / kRows, 1, relu};
  const auto kernel = conv3x3_fused_kernel<T, kRows, BN, kWN, kWR>;
  const int device = x.device().index();
  cuda_launch::allow_dynamic_shared_memory(reinterpret_cast<const void*>(kernel), S::kSmemBytes, device);
  const int64_t ctas = x.size(0) * p.tiles_y * p.tiles_x * (p.Cout / BN);
  p.split = split_of(ctas, p.Cin / kChunk, device);
  cudaLaunchConfig_t cfg = {};
  cfg.gridDim = dim3(static_cast<unsigned>(x.size(0) * p.tiles_y * p.tiles_x),
                     static_cast<unsigned>(p.Cout / BN), static_cast<unsigned>(p.split));
  cfg.blockDim = dim3(S::kThreads);
  cfg.dynamicSmemBytes = S::kSmemBytes;
  cfg.stream = c10::cuda::getCurrentCUDAStream();
  cudaLaunchAttribute cluster[1];
  cluster[0].id = cudaLaunchAttributeClusterDimension;
  cluster[0].val.clusterDim.x = 1;
  cluster[0].val.clusterDim.y = 1;
  cluster[0].val.clusterDim.z = static_cast<unsigned>(p.split);
  cfg.attrs = cluster;
  cfg.numAttrs = p.split > 1 ? 1 : 0;
  C10_CUDA_CHECK(cudaLaunchKernelEx(&cfg, kernel, p));
}

// One tile configuration's launch for dtype T: tile rows 2 / 4, then the warp shape.
template <typename T, int BN, int kWN, int kWR>
void launch_rows(int rows, const at::Tensor& x, const at::Tensor& w, const std::optional<at::Tensor>& bias,
                 const std::optional<at::Tensor>& add, bool relu, at::Tensor& out) {
  rows == 4 ? launch_shape<T, 4, BN, kWN, kWR>(x, w, bias, add, relu, out)
            : launch_shape<T, 2, BN, kWN, kWR>(x, w, bias, add, relu, out);
}

template <typename T>
void launch(const at::Tensor& x, const at::Tensor& w, const std::optional<at::Tensor>& bias,
            const std::optional<at::Tensor>& add, bool relu, at::Tensor& out) {
  // 64-channel N tiles where C_out allows, unless $PRIORMOTION_CONV3X3_BN=32 (tests, benchmarks:
  // twice the CTAs of half the warps, for maps whose 64-channel tiles leave SMs idle).
  // The warp shape (Shape): $PRIORMOTION_CONV3X3_WARP=64 (all 64 channels of such a tile, one
  // row) or =2rows (two rows, 32 channels); otherwise one row x 32 channels, until measured.
  const char* bn = std::getenv("PRIORMOTION_CONV3X3_BN");
  const char* wv = std::getenv("PRIORMOTION_CONV3X3_WARP");
  const bool wide = w.size(0) % 64 == 0 && !(bn && std::strcmp(bn, "32") == 0);
  const bool warp64 = wide && wv && std::strcmp(wv, "64") == 0;
  const bool two_rows = wv && std::strcmp(wv, "2rows") == 0;
  const int rows = tile_rows(x.size(0), x.size(2), x.size(3), w.size(0) / (wide ? 64 : 32),
                             x.device().index());
  if (warp64)
    launch_rows<T, 64, 64, 1>(rows, x, w, bias, add, relu, out);
  else if (two_rows && wide)
    launch_rows<T, 64, 32, 2>(rows, x, w, bias, add, relu, out);
  else if (two_rows)
    launch_rows<T, 32, 32, 2>(rows, x, w, bias, add, relu, out);
  else if (wide)
    launch_rows<T, 64, 32, 1>(rows, x, w, bias, add, relu, out);
  else
    launch_rows<T, 32, 32, 1>(rows, x, w, bias, add, relu, out);
}

at::Tensor conv3x3_fused_cuda(const at::Tensor& x_in, const at::Tensor& weight,
                              const std::optional<at::Tensor>& bias_in,
                              const std::optional<at::Tensor>& add_in, bool relu) {
  conv3x3_fused_detail::check_inputs(x_in, weight, bias_in, add_in);
  TORCH_CHECK(x_in.is_cuda(), "x must be a CUDA tensor here, got ", describe(x_in));
  c10::cuda::CUDAGuard guard(x_in.device());
  if (!conv3x3_fused_detail::kernel_applies(x_in, weight))
    return conv3x3_fused_detail::composite(x_in, weight, bias_in, add_in, relu);
  constexpr auto kCL = at::MemoryFormat::ChannelsLast;
  // 16-byte cp.async reads: channels-last dense operands at aligned addresses (a free view for the
  // engine's activations and weights).
  const at::Tensor x = cuda_launch::aligned16(x_in.contiguous(kCL));
  const at::Tensor w = cuda_launch::aligned16(weight.contiguous(kCL));
  const std::optional<at::Tensor> bias =
      bias_in ? std::optional<at::Tensor>(bias_in->to(at::kFloat).contiguous()) : std::nullopt;
  const std::optional<at::Tensor> add =
      add_in ? std::optional<at::Tensor>(cuda_launch::aligned16(add_in->contiguous(kCL))) : std::nullopt;
  at::Tensor out = at::empty({x.size(0), w.size(0), x.size(2), x.size(3)}, x.options(), kCL);
  if (out.numel() == 0) return out;
  if (x.scalar_type() == at::kHalf)
    launch<__half>(x, w, bias, add, relu, out);
  else
    launch<__nv_bfloat16>(x, w, bias, add, relu, out);
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("conv3x3_fused", &conv3x3_fused_cuda); }

}  // namespace priormotion
