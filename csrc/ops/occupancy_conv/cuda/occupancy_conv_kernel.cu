// SPDX-License-Identifier: Apache-2.0
// CUDA kernels of occupancy_conv. Both add, per output element, the bias and then the weight of
// every set voxel in tap-major, then bin order, in fp32, and round once to the output dtype, so the
// two give the same bits (tests/test_occupancy_conv.py; the CPU kernel sums in its own order).
//
// tiled_kernel (Cout % 8 == 0 and the weight table fits in shared memory; MotionNet's 13 -> 32):
// a block owns an 8 x 32 pixel tile of one frame. It turns the (tile + 1-pixel halo) cells' Z
// occupancy bytes into one 16-bit mask each in shared memory (the bytes of a grid row are
// contiguous, so these loads coalesce, and each cell is read once per tile rather than once per
// output element), stages the (9, Z, Cout) fp32 weight table, then each thread makes 8 channels of
// one pixel: for each tap, it walks the set bits of the neighbour's mask and adds those weight rows,
// so the ~99 % empty voxels of a LiDAR grid cost nothing. Consecutive threads make consecutive
// 8-channel groups of consecutive pixels: the channels-last stores are 16-byte and contiguous.
// On an H100 this replaces the grid's cast to fp16 (13 us), cuDNN's channel padding (6 us) and its
// 55 us 13-channel convolution with one ~10 us pass (bench/results/nvidia-h100-80gb-hbm3.md).
//
// naive_kernel (any other Cout): one thread per output element.
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <torch/library.h>

#include <algorithm>

#include "common/cuda_mma.cuh"
#include "ops/occupancy_conv/occupancy_conv.h"

namespace priormotion {
namespace {

constexpr auto kCL = at::MemoryFormat::ChannelsLast;

struct Geometry {
  int64_t frames, H, W, Z, C;
};

__device__ __forceinline__ float act(float acc, bool relu) {
  return relu ? cuda_mma::relu_keep_nan(acc) : acc;
}

template <typename T>
__global__ void naive_kernel(const uint8_t* __restrict__ bev,
                             const float* __restrict__ table,  // [(tap*Z + z)*C + c]
                             const float* __restrict__ bias, bool relu, T* __restrict__ out,
                             Geometry g, int64_t total) {
  for (int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; i < total;
       i += int64_t(gridDim.x) * blockDim.x) {
    const int64_t c = i % g.C, px = i / g.C;
    const int64_t x = px % g.W, y = (px / g.W) % g.H, f = px / (g.W * g.H);
    float acc = bias[c];
    for (int tap = 0; tap < 9; ++tap) {
      const int64_t yy = y + tap / 3 - 1, xx = x + tap % 3 - 1;
      if (yy < 0 || yy >= g.H || xx < 0 || xx >= g.W) continue;
      const uint8_t* cell = bev + ((f * g.H + yy) * g.W + xx) * g.Z;
      for (int64_t z = 0; z < g.Z; ++z)
        if (cell[z]) acc += table[(tap * g.Z + z) * g.C + c];
    }
    out[i] = static_cast<T>(act(acc, relu));
  }
}

constexpr int kTileY = 8, kTileX = 32, kThreads = 256;
constexpr int kMaxBins = static_cast<int>(occupancy_conv_detail::kMaxBins);
constexpr int kHaloY = kTileY + 2, kHaloX = kTileX + 2;
constexpr int kMaxTableBytes = 48 * 1024 - kHaloY * kHaloX * 2;  // default dynamic smem limit

// Eight fp32 sums -> the 16 or 32 bytes of eight output channels.
__device__ __forceinline__ void store8(float* dst, const float (&v)[8]) {
  reinterpret_cast<float4*>(dst)[0] = make_float4(v[0], v[1], v[2], v[3]);
  reinterpret_cast<float4*>(dst)[1] = make_float4(v[4], v[5], v[6], v[7]);
}
__device__ __forceinline__ void store8(c10::Half* dst, const float (&v)[8]) {
  uint4 u;
  __half2* h = reinterpret_cast<__half2*>(&u);
  for (int k = 0; k < 4; ++k) h[k] = __floats2half2_rn(v[2 * k], v[2 * k + 1]);
  *reinterpret_cast<uint4*>(dst) = u;
}
__device__ __forceinline__ void store8(c10::BFloat16* dst, const float (&v)[8]) {
  uint4 u;
  __nv_bfloat162* h = reinterpret_cast<__nv_bfloat162*>(&u);
  for (int k = 0; k < 4; ++k) h[k] = __floats2bfloat162_rn(v[2 * k], v[2 * k + 1]);
  *reinterpret_cast<uint4*>(dst) = u;
}

// weight: the caller's (Cout, Z, 3, 3) float32, contiguous; bias: (Cout,) or nullptr. They are
// laid out in shared memory here (no per-call layout kernels: the engines replay this in a graph).
template <typename T>
__global__ void __launch_bounds__(kThreads)
    tiled_kernel(const uint8_t* __restrict__ bev, const float* __restrict__ weight,
                 const float* __restrict__ bias_in, bool relu, T* __restrict__ out, Geometry g) {
  extern __shared__ float4 smem4[];  // float4: the table rows are read as float4
  float* s_table = reinterpret_cast<float*>(smem4);  // [(tap*Z + z)*C + c]
  const int Z = static_cast<int>(g.Z), C = static_cast<int>(g.C), groups = C / 8;
  const int table_len = 9 * Z * C;
  float* s_bias = s_table + table_len;
  uint16_t* s_mask = reinterpret_cast<uint16_t*>(s_bias + C);
  // In the table's order: conflict-free shared stores (in weight's order a warp's stores hit one
  // bank), a strided gather from L2 (as occupancy_stem_kernel's staging).
  #pragma unroll 4  // several loads in flight: each iteration waits on its global load
  for (int j = threadIdx.x; j < table_len; j += kThreads) {  // [(tap*Z + z)*C + c] <- weight[c][z][tap]
    const int c = j % C, z = (j / C) % Z, tap = j / (C * Z);
    s_table[j] = weight[(c * Z + z) * 9 + tap];
  }
  for (int c = threadIdx.x; c < C; c += kThreads) s_bias[c] = bias_in ? bias_in[c] : 0.0f;
  const float* bias = s_bias;

  const int64_t y0 = int64_t(blockIdx.y) * kTileY, x0 = int64_t(blockIdx.x) * kTileX;
  for (int64_t f = blockIdx.z; f < g.frames; f += gridDim.z) {
    __syncthreads();  // the previous frame's masks are read; the table is staged
    #pragma unroll 4  // several loads in flight: each iteration waits on its global load
    for (int i = threadIdx.x; i < kHaloY * kHaloX; i += kThreads) {
      const int64_t yy = y0 + i / kHaloX - 1, xx = x0 + i % kHaloX - 1;
      uint32_t m = 0;
      if (yy >= 0 && yy < g.H && xx >= 0 && xx < g.W) {
        const uint8_t* cell = bev + ((f * g.H + yy) * g.W + xx) * g.Z;
        #pragma unroll  // the (up to 16) byte loads issued together, not one latency each
        for (int z = 0; z < kMaxBins; ++z)
          if (z < Z) m |= uint32_t(cell[z] != 0) << z;
      }
      s_mask[i] = static_cast<uint16_t>(m);
    }
    __syncthreads();
    for (int item = threadIdx.x; item < kTileY * kTileX * groups; item += kThreads) {
      const int p = item / groups, c0 = (item % groups) * 8;
      const int py = p / kTileX, px = p % kTileX;
      const int64_t y = y0 + py, x = x0 + px;
      if (y >= g.H || x >= g.W) continue;
      float acc[8];
      for (int k = 0; k < 8; ++k) acc[k] = bias[c0 + k];
#pragma unroll
      for (int tap = 0; tap < 9; ++tap) {
        uint32_t m = s_mask[(py + tap / 3) * kHaloX + px + tap % 3];
        while (m) {  // ascending bins, as the other kernels
          const int z = __ffs(m) - 1;
          m &= m - 1;
          const float4* w = reinterpret_cast<const float4*>(s_table + (tap * Z + z) * C + c0);
          const float4 a = w[0], b = w[1];
          acc[0] += a.x; acc[1] += a.y; acc[2] += a.z; acc[3] += a.w;
          acc[4] += b.x; acc[5] += b.y; acc[6] += b.z; acc[7] += b.w;
        }
      }
      for (int k = 0; k < 8; ++k) acc[k] = act(acc[k], relu);
      store8(out + ((f * g.H + y) * g.W + x) * g.C + c0, acc);
    }
  }
}

int64_t tiled_smem_bytes(const Geometry& g) {
  return (9 * g.Z + 1) * g.C * int64_t(sizeof(float)) + kHaloY * kHaloX * int64_t(sizeof(uint16_t));
}

bool tiled_applies(const Geometry& g) {
  return g.C % 8 == 0 && (9 * g.Z + 1) * g.C * int64_t(sizeof(float)) <= kMaxTableBytes;
}

at::Tensor occupancy_conv_cuda(const at::Tensor& bev_in, const at::Tensor& weight,
                               const std::optional<at::Tensor>& bias_in, bool relu,
                               at::ScalarType dtype) {
  occupancy_conv_detail::check_inputs(bev_in, weight, bias_in, dtype);
  TORCH_CHECK(bev_in.is_cuda(), "bev must be a CUDA tensor here, got ", describe(bev_in));
  c10::cuda::CUDAGuard guard(bev_in.device());
  const at::Tensor bev = bev_in.contiguous();
  const int64_t B = bev.size(0), T = bev.size(1), H = bev.size(2), W = bev.size(3);
  Geometry g{B * T, H, W, bev.size(4), weight.size(0)};
  at::Tensor out = at::empty({g.frames, g.C, H, W}, bev.options().dtype(dtype), kCL);
  const int64_t total = out.numel();
  if (total == 0) return out;
  auto stream = c10::cuda::getCurrentCUDAStream();
  const auto* bev_p = reinterpret_cast<const uint8_t*>(bev.const_data_ptr());
  const bool tiled = tiled_applies(g) && (H + kTileY - 1) / kTileY <= 65535;
  // The tiled kernel lays the weights out itself: a contiguous weight costs no kernel here.
  const at::Tensor wc = weight.contiguous();
  const std::optional<at::Tensor> bc =
      bias_in.has_value() ? std::optional<at::Tensor>(bias_in->contiguous()) : std::nullopt;
  const auto launch = [&](auto tag) {
    using Out = decltype(tag);
    if (tiled) {
      const dim3 grid(static_cast<unsigned>((W + kTileX - 1) / kTileX),
                      static_cast<unsigned>((H + kTileY - 1) / kTileY),
                      static_cast<unsigned>(std::min<int64_t>(g.frames, 65535)));
      tiled_kernel<Out><<<grid, kThreads, tiled_smem_bytes(g), stream>>>(
          bev_p, wc.const_data_ptr<float>(), bc ? bc->const_data_ptr<float>() : nullptr, relu,
          out.mutable_data_ptr<Out>(), g);
    } else {
      const at::Tensor table = weight.permute({2, 3, 1, 0}).contiguous();
      const at::Tensor bias = bc ? *bc : at::zeros({g.C}, weight.options());
      const int threads = 256;
      const int blocks = static_cast<int>(std::min<int64_t>((total + threads - 1) / threads, 8192));
      naive_kernel<Out><<<blocks, threads, 0, stream>>>(bev_p, table.const_data_ptr<float>(),
                                                         bias.const_data_ptr<float>(), relu,
                                                         out.mutable_data_ptr<Out>(), g, total);
    }
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  switch (dtype) {
    case at::kFloat: launch(float{}); break;
    case at::kBFloat16: launch(c10::BFloat16{}); break;
    default: launch(c10::Half{}); break;  // the check admits float32, bfloat16 and float16 only
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("occupancy_conv", &occupancy_conv_cuda); }

}  // namespace priormotion
