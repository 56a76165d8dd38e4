// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of motion_heads, fp16/bf16 with F = 32 feature channels, M = 96 (MotionNet's three
// 32-channel heads merged) and C + 2T + 2 <= 48 outputs; other shapes and float32 run the
// composite (cuDNN, then motion_postprocess).
//
// A CTA loops over 8 x 16 pixel tiles (persistent: the weights, given in T by the engine, are copied
// into shared memory once, so a call launches this kernel only):
//   1. the tile's features with a 1-pixel halo -> shared memory [pixel][32 + 8];
//   2. h = relu(conv3x3(x) + b1): each warp one tile row (M = 16 pixels) x 96 channels, K = 288 in
//      18 steps of mma.m16n8k16, fp32 accumulators; h rounded to T as the unfused heads store it;
//   3. y = h W2^T + b2: the accumulators of step 2 are, pair by pair, the A fragments of this GEMM
//      (K = 96 in 6 steps, N = 48), so h never leaves registers; y rounded to T, widened to float
//      and staged per pixel in shared memory;
//   4. post-processing as motion_postprocess (same float64 sums, norm and argmax rules: the same
//      bits given the same y): lane = pixel + 16 x component, the cumulative sum over the T steps
//      of its component, the two halves of the norm exchanged by a shuffle. Every float32 output
//      plane is written with 64-byte runs of consecutive pixels.
// What stays on chip: the 96-channel map (12.6 MB in fp16 at 256 x 256) and the 48-channel logits.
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

#include <algorithm>
#include <cstddef>
#include <mutex>
#include <vector>

#include "common/cuda_launch.cuh"
#include "common/cuda_mma.cuh"
#include "ops/motion_heads/motion_heads.h"
#include "ops/motion_heads/motion_heads_graph.h"

namespace priormotion {
namespace {

using cuda_mma::ldmatrix_x4;
using cuda_mma::mma_16816;
using cuda_mma::pack2;
using cuda_mma::relu_keep_nan;
using cuda_mma::rounded;

constexpr int kF = 32, kM = 96, kN2 = 48;  // features, merged 3x3 outputs, 1x1 outputs (padded)
constexpr int kTY = 8, kTX = 16;           // tile rows x pixels; warp w owns row w
constexpr int kHY = kTY + 2, kHX = kTX + 2;
constexpr int kXS = kF + 8;                // feature pixel stride (80 bytes: ldmatrix conflict-free)
constexpr int kK1 = 9 * kF, kK1S = kK1 + 8;  // conv3x3 GEMM depth 288, row stride 296 (592 bytes)
constexpr int kK2S = kM + 8;                 // 1x1 row stride 104 (208 bytes)
constexpr int kYS = kN2 + 1;                 // staged logits per pixel, floats
constexpr int kWarps = kTY, kThreads = 32 * kWarps;

struct Geometry {
  int B, H, W, C, T, cout, tiles_x, tiles_y;
  double threshold;
};

struct Outputs {
  float *inc, *cls, *state, *disp;
  bool* keep;
};
// A device table of motion_heads_detail::OutputPointers is read as one (motion_heads_graph.h).
static_assert(sizeof(Outputs) == sizeof(motion_heads_detail::OutputPointers) &&
                  offsetof(Outputs, disp) == 3 * sizeof(void*) && offsetof(Outputs, keep) == 4 * sizeof(void*),
              "Outputs is laid out as OutputPointers");

struct Layout {
  static constexpr int x = 0;                                 // T [kHY * kHX][kXS]
  static constexpr int w1 = x + kHY * kHX * kXS * 2;          // T [kM][kK1S]
  static constexpr int w2 = w1 + kM * kK1S * 2;               // T [kN2][kK2S]
  static constexpr int b1 = w2 + kN2 * kK2S * 2;              // float [kM]
  static constexpr int b2 = b1 + kM * 4;                      // float [kN2]
  static constexpr int y = b2 + kN2 * 4;                      // float [kWarps][kTX][kYS]
  static constexpr int total = y + kWarps * kTX * kYS * 4;
};
static_assert(Layout::w1 % 16 == 0 && Layout::w2 % 16 == 0 && Layout::b1 % 16 == 0,
              "16-byte aligned rows");


// torch's argmax over n staged floats: the first maximum, a NaN wins (motion_postprocess's rule).
__device__ __forceinline__ int argmax(const float* v, int n) {
  int best = 0;
  float bv = v[0];
  for (int i = 1; i < n && !isnan(bv); ++i)
    if (v[i] > bv || isnan(v[i])) bv = v[i], best = i;
  return best;
}

// w1: (96, 3, 3, 32) = GEMM rows [n][tap*32 + cin] in T (the (96, 32, 3, 3) weight channels-last);
// w2: (cout, 96) in T; both 16-byte aligned, copied into shared memory with 16-byte loads.
template <typename T>  // __half or __nv_bfloat16
__global__ void __launch_bounds__(kThreads, 2)  // 2 CTAs an SM (shared memory): <= 128 registers
    motion_heads_kernel(const T* __restrict__ feats, const T* __restrict__ w1,
                        const float* __restrict__ b1, const T* __restrict__ w2,
                        const float* __restrict__ b2, Outputs o_arg,
                        const Outputs* __restrict__ table, Geometry g) {
  extern __shared__ __align__(16) unsigned char smem[];
  T* s_x = reinterpret_cast<T*>(smem + Layout::x);
  T* s_w1 = reinterpret_cast<T*>(smem + Layout::w1);
  T* s_w2 = reinterpret_cast<T*>(smem + Layout::w2);
  float* s_b1 = reinterpret_cast<float*>(smem + Layout::b1);
  float* s_b2 = reinterpret_cast<float*>(smem + Layout::b2);
  const int tid = threadIdx.x, lane = tid % 32, warp = tid / 32;
  float* s_y = reinterpret_cast<float*>(smem + Layout::y) + warp * kTX * kYS;

  #pragma unroll 4  // several loads in flight: each iteration waits on its global load
  for (int i = tid; i < kM * kK1 / 8; i += kThreads) {  // rows of 288 -> stride kK1S
    const int n = i / (kK1 / 8), k8 = i % (kK1 / 8);
    *reinterpret_cast<uint4*>(s_w1 + n * kK1S + 8 * k8) =
        *reinterpret_cast<const uint4*>(w1 + n * kK1 + 8 * k8);
  }
  #pragma unroll 4  // several loads in flight: each iteration waits on its global load
  for (int i = tid; i < kN2 * kM / 8; i += kThreads) {  // rows of 96 -> stride kK2S, zero past cout
    const int n = i / (kM / 8), k8 = i % (kM / 8);
    *reinterpret_cast<uint4*>(s_w2 + n * kK2S + 8 * k8) =
        n < g.cout ? *reinterpret_cast<const uint4*>(w2 + n * kM + 8 * k8) : make_uint4(0, 0, 0, 0);
  }
  #pragma unroll 4  // several loads in flight: each iteration waits on its global load
  for (int i = tid; i < kM; i += kThreads) s_b1[i] = b1 ? rounded(b1[i], T{}) : 0.0f;
  #pragma unroll 4  // several loads in flight: each iteration waits on its global load
  for (int i = tid; i < kN2; i += kThreads) s_b2[i] = b2 && i < g.cout ? rounded(b2[i], T{}) : 0.0f;

  const int a_row = lane % 8 + 8 * ((lane / 8) % 2), a_k = 8 * (lane / 16);  // ldmatrix roles
  const int b_n = lane % 8 + 8 * (lane / 16), b_k = 8 * ((lane / 8) % 2);
  const int gq = lane / 4, q = lane % 4;
  const int64_t plane = int64_t(g.H) * g.W;
  const int tiles = g.B * g.tiles_y * g.tiles_x;
  for (int tile = blockIdx.x; tile < tiles; tile += gridDim.x) {
    const int b = tile / (g.tiles_y * g.tiles_x), rem = tile % (g.tiles_y * g.tiles_x);
    const int y0 = (rem / g.tiles_x) * kTY, x0 = (rem % g.tiles_x) * kTX;
    __syncthreads();  // weights staged; the previous tile's features are consumed
    // 1. features (b, y0 - 1 + r, x0 - 1 + c), zero outside the image (the 3x3's padding)
    #pragma unroll 4  // several loads in flight: each iteration waits on its global load
    for (int i = tid; i < kHY * kHX * (kF / 8); i += kThreads) {
      const int p = i / (kF / 8), part = i % (kF / 8);
      const int y = y0 - 1 + p / kHX, x = x0 - 1 + p % kHX;
      uint4 v = make_uint4(0, 0, 0, 0);
      if (y >= 0 && y < g.H && x >= 0 && x < g.W)
        v = *reinterpret_cast<const uint4*>(feats + ((int64_t(b) * g.H + y) * g.W + x) * kF + 8 * part);
      *reinterpret_cast<uint4*>(s_x + p * kXS + 8 * part) = v;
    }
    __syncthreads();
    // 2. conv3x3 -> acc[n]: 16 pixels x channels 8n .. 8n + 7
    float acc[kM / 8][4] = {};
#pragma unroll
    for (int tap = 0; tap < 9; ++tap) {
#pragma unroll
      for (int kc = 0; kc < kF / 16; ++kc) {
        uint32_t a[4];
        ldmatrix_x4(a, s_x + ((warp + tap / 3) * kHX + a_row + tap % 3) * kXS + 16 * kc + a_k);
#pragma unroll
        for (int nh = 0; nh < kM / 16; ++nh) {
          uint32_t w[4];
          ldmatrix_x4(w, s_w1 + (16 * nh + b_n) * kK1S + tap * kF + 16 * kc + b_k);
          mma_16816<T>(acc[2 * nh], a, w[0], w[1]);
          mma_16816<T>(acc[2 * nh + 1], a, w[2], w[3]);
        }
      }
    }
    // 3. h = relu_keep_nan(acc + b1) in T as the 1x1's A fragments: k chunk j = n-tiles 2j and 2j + 1
    uint32_t h[kM / 16][4];
#pragma unroll
    for (int j = 0; j < kM / 16; ++j) {
      const int c0 = 16 * j + 2 * q, c1 = c0 + 8;
      h[j][0] = pack2<T>(relu_keep_nan(acc[2 * j][0] + s_b1[c0]), relu_keep_nan(acc[2 * j][1] + s_b1[c0 + 1]));
      h[j][1] = pack2<T>(relu_keep_nan(acc[2 * j][2] + s_b1[c0]), relu_keep_nan(acc[2 * j][3] + s_b1[c0 + 1]));
      h[j][2] = pack2<T>(relu_keep_nan(acc[2 * j + 1][0] + s_b1[c1]), relu_keep_nan(acc[2 * j + 1][1] + s_b1[c1 + 1]));
      h[j][3] = pack2<T>(relu_keep_nan(acc[2 * j + 1][2] + s_b1[c1]), relu_keep_nan(acc[2 * j + 1][3] + s_b1[c1 + 1]));
    }
    float y[kN2 / 8][4] = {};
#pragma unroll
    for (int j = 0; j < kM / 16; ++j)
#pragma unroll
      for (int nh = 0; nh < kN2 / 16; ++nh) {
        uint32_t w[4];
        ldmatrix_x4(w, s_w2 + (16 * nh + b_n) * kK2S + 16 * j + b_k);
        mma_16816<T>(y[2 * nh], h[j], w[0], w[1]);
        mma_16816<T>(y[2 * nh + 1], h[j], w[2], w[3]);
      }
#pragma unroll
    for (int n = 0; n < kN2 / 8; ++n) {
      const int ch = 8 * n + 2 * q;
      s_y[gq * kYS + ch] = rounded(y[n][0] + s_b2[ch], T{});
      s_y[gq * kYS + ch + 1] = rounded(y[n][1] + s_b2[ch + 1], T{});
      s_y[(gq + 8) * kYS + ch] = rounded(y[n][2] + s_b2[ch], T{});
      s_y[(gq + 8) * kYS + ch + 1] = rounded(y[n][3] + s_b2[ch + 1], T{});
    }
    __syncwarp();
    // 4. post-processing: lane = pixel px + 16 x component d
    const int px = lane % 16, d = lane / 16;
    const float* v = s_y + px * kYS;
    const float* inc = v + g.C;
    double s = 0.0;
    for (int t = 0; t < g.T; ++t) s += static_cast<double>(inc[2 * t + d]);
    const double other = __shfl_xor_sync(0xffffffffu, s, 16);
    const double dx = d == 0 ? s : other, dy = d == 0 ? other : s;
    // NB: spelled-out rounding (no FMA contraction) as motion_postprocess, for the same bits.
    const double n2 = __dadd_rn(__dmul_rn(dx, dx), __dmul_rn(dy, dy));
    const bool kept = __dsqrt_rn(n2) > g.threshold && argmax(inc + 2 * g.T, 2) == 1 &&
                      argmax(v, g.C) != 0;
    const int yy = y0 + warp, xx = x0 + px;
    if (yy < g.H && xx < g.W) {
      // A launch captured with an output table writes where the table says at this replay.
      const Outputs o = table ? *table : o_arg;
      const int64_t pix = int64_t(yy) * g.W + xx;
      float* oi = o.inc + int64_t(b) * g.T * 2 * plane + d * plane + pix;
      float* od = o.disp + int64_t(b) * g.T * 2 * plane + d * plane + pix;
      double c = 0.0;
      for (int t = 0; t < g.T; ++t) {
        const float e = inc[2 * t + d];
        c += static_cast<double>(e);
        oi[2 * t * plane] = e;
        od[2 * t * plane] = kept ? static_cast<float>(c) : 0.0f;
      }
      if (d == 0) {
        o.keep[int64_t(b) * plane + pix] = kept;
        for (int k = 0; k < g.C; ++k) o.cls[(int64_t(b) * g.C + k) * plane + pix] = v[k];
      } else {
        for (int k = 0; k < 2; ++k) o.state[(int64_t(b) * 2 + k) * plane + pix] = inc[2 * g.T + k];
      }
    }
  }
}

bool fused_applies(const at::Tensor& feats, const at::Tensor& w1, const at::Tensor& w2) {
  const int64_t B = feats.size(0), H = feats.size(2), W = feats.size(3);
  const int64_t tiles = B * ((H + kTY - 1) / kTY) * ((W + kTX - 1) / kTX);
  return (feats.scalar_type() == at::kHalf || feats.scalar_type() == at::kBFloat16) &&
         feats.size(1) == kF && w1.size(0) == kM && w2.size(0) <= kN2 && H < (1 << 24) &&
         W < (1 << 24) && tiles < (int64_t{1} << 31);
}

motion_heads_detail::Outputs motion_heads_cuda(const at::Tensor& feats_in, const at::Tensor& w1_in,
                                               const std::optional<at::Tensor>& b1_in,
                                               const at::Tensor& w2_in,
                                               const std::optional<at::Tensor>& b2_in,
                                               int64_t num_classes, double threshold) {
  const int64_t steps =
      motion_heads_detail::check_inputs(feats_in, w1_in, b1_in, w2_in, b2_in, num_classes, threshold);
  TORCH_CHECK(feats_in.is_cuda(), "features must be a CUDA tensor here, got ", describe(feats_in));
  c10::cuda::CUDAGuard guard(feats_in.device());
  if (!fused_applies(feats_in, w1_in, w2_in))
    return motion_heads_detail::composite(feats_in, w1_in, b1_in, w2_in, b2_in, num_classes,
                                          threshold);
  // Channels-last features and the weights in their dtype, w1 channels-last (the engine's) cost no
  // kernel here; others are converted once per call.
  const auto cl = at::MemoryFormat::ChannelsLast;
  const at::Tensor feats = feats_in.contiguous(cl);
  const at::Tensor w1 = cuda_launch::aligned16(w1_in.to(feats.scalar_type()).contiguous(cl));
  const at::Tensor w2 = cuda_launch::aligned16(w2_in.to(feats.scalar_type()).contiguous());
  const std::optional<at::Tensor> b1 = cuda_launch::contiguous_or_none(b1_in),
                                  b2 = cuda_launch::contiguous_or_none(b2_in);
  const int64_t B = feats.size(0), H = feats.size(2), W = feats.size(3);
  const at::TensorOptions f32 = feats.options().dtype(at::kFloat);
  at::Tensor inc = at::empty({B, steps, 2, H, W}, f32), disp = at::empty({B, steps, 2, H, W}, f32);
  at::Tensor cls = at::empty({B, num_classes, H, W}, f32), state = at::empty({B, 2, H, W}, f32);
  at::Tensor keep = at::empty({B, H, W}, feats.options().dtype(at::kBool));
  if (B * H * W == 0) return {inc, cls, state, disp, keep};
  Geometry g{static_cast<int>(B), static_cast<int>(H), static_cast<int>(W),
             static_cast<int>(num_classes), static_cast<int>(steps),
             static_cast<int>(w2.size(0)), static_cast<int>((W + kTX - 1) / kTX),
             static_cast<int>((H + kTY - 1) / kTY), threshold};
  Outputs o{inc.mutable_data_ptr<float>(), cls.mutable_data_ptr<float>(),
            state.mutable_data_ptr<float>(), disp.mutable_data_ptr<float>(),
            keep.mutable_data_ptr<bool>()};
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const Outputs* table = nullptr;  // motion_heads_graph.h: captured under a CaptureOutputsScope
  if (motion_heads_detail::CapturedOutputs* c = motion_heads_detail::capturing_outputs()) {
    cudaStreamCaptureStatus status = cudaStreamCaptureStatusNone;
    C10_CUDA_CHECK(cudaStreamIsCapturing(stream, &status));
    if (status == cudaStreamCaptureStatusActive && c->launches++ == 0) {
      table = static_cast<const Outputs*>(c->table);
      c->captured = {o.inc, o.cls, o.state, o.disp, o.keep};
    }
  }
  const auto launch = [&](auto tag, const auto* data) {
    using T = decltype(tag);
    const void* kernel = reinterpret_cast<const void*>(motion_heads_kernel<T>);
    const int dev = feats.device().index();
    cuda_launch::allow_dynamic_shared_memory(kernel, Layout::total, dev);
    const int blocks = cuda_launch::persistent_blocks(kernel, kThreads, Layout::total, dev,
                                                      int64_t(g.B) * g.tiles_x * g.tiles_y);
    motion_heads_kernel<T><<<blocks, kThreads, Layout::total, stream>>>(
        reinterpret_cast<const T*>(data), reinterpret_cast<const T*>(w1.const_data_ptr()),
        cuda_launch::ptr_or_null(b1), reinterpret_cast<const T*>(w2.const_data_ptr()),
        cuda_launch::ptr_or_null(b2), o, table, g);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  if (feats.scalar_type() == at::kHalf)
    launch(__half{}, feats.const_data_ptr<c10::Half>());
  else
    launch(__nv_bfloat16{}, feats.const_data_ptr<c10::BFloat16>());
  return {inc, cls, state, disp, keep};
}

// Host stubs of the kernels that read the output table: motion_heads' own instantiations, then
// those registered by other ops (motion_outputs) at their first table capture.
std::mutex g_table_kernels_mutex;
std::vector<const void*>& table_kernels() {
  static std::vector<const void*> k{reinterpret_cast<const void*>(motion_heads_kernel<__half>),
                                    reinterpret_cast<const void*>(motion_heads_kernel<__nv_bfloat16>)};
  return k;
}

// The table kernel's host stub when a graph node's function is one of them: the runtime reports a
// <<<>>> launch by its host stub; the driver's handle of the same kernel is accepted too (and
// mapped back to the stub). nullptr otherwise.
const void* table_kernel_stub(const void* func) {
  std::vector<const void*> stubs;
  {
    std::lock_guard<std::mutex> lock(g_table_kernels_mutex);
    stubs = table_kernels();
  }
  for (const void* stub : stubs) {
    cudaFunction_t handle = nullptr;
    if (func == stub) return stub;
    if (cudaGetFuncBySymbol(&handle, stub) == cudaSuccess && func == static_cast<const void*>(handle))
      return stub;
    (void)cudaGetLastError();
  }
  return nullptr;
}

}  // namespace

namespace motion_heads_detail {

void point_outputs(void* table, const OutputPointers& to) {
  C10_CUDA_CHECK(cudaMemcpyAsync(table, to.data(), sizeof(OutputPointers), cudaMemcpyHostToDevice,
                                 c10::cuda::getCurrentCUDAStream()));
}

void register_table_kernel(const void* stub) {
  std::lock_guard<std::mutex> lock(g_table_kernels_mutex);
  std::vector<const void*>& k = table_kernels();
  if (std::find(k.begin(), k.end(), stub) == k.end()) k.push_back(stub);
}

bool is_table_launch(void* node) {
  cudaKernelNodeParams p{};
  if (cudaGraphKernelNodeGetParams(static_cast<cudaGraphNode_t>(node), &p) != cudaSuccess) {
    (void)cudaGetLastError();  // not a kernel node we can read: not ours
    return false;
  }
  return table_kernel_stub(p.func) != nullptr;
}

}  // namespace motion_heads_detail

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("motion_heads", &motion_heads_cuda); }

}  // namespace priormotion
