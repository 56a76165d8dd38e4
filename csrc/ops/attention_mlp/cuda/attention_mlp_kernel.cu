// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of attention_mlp for fp16/bf16 at C = 64, H a multiple of 64 up to 256 (PriorMotion's
// TSA: 81,920 rows, H 128; its Swin blocks: 4,096 rows, H 256). Other shapes and float32 run the
// composite (attention_mlp.h).
//
// As ATen ops the block tail is 7 launches (proj, add, LayerNorm, fc1, GELU, fc2, add) and six
// round trips of an (N, 64) or (N, H) map: 63 us of TSA's frame on an H100 (session 19 profile).
// Here a warp owns 16 rows at a time and keeps them in registers from the attention output to
// the block's output; the CTA's 4 warps share the three weights, staged once in shared memory
// (persistent CTAs). Per 16-row tile:
//   1. the attn and x rows into the warp's shared tile (16-byte loads, zeros past the last row);
//   2. proj: mma.sync m16n8k16 (fp32 accumulators), A = attn by ldmatrix, B = proj_weight rows
//      ([n][k], which is the col-major B the mma takes); + bias, rounded to T, + x, rounded: y;
//   3. LayerNorm of y's rows: each lane holds 16 of a row's 64 values, the quad (4 lanes) sums by
//      shuffles; two passes (mean, centred variance) in float32, as layer_norm_rows; rounded to T,
//      the LN rows become fc1's A fragments directly (an m16n8 accumulator pair of n-tiles 2k,
//      2k+1 is the A fragment of k-step k);
//   4. per 64 hidden units: fc1 (+ bias, rounded), exact GELU (rounded), the GELU values again
//      reused in registers as fc2's A fragments, fc2 accumulated over the chunks in fp32;
//   5. + fc2's bias (rounded), + y (rounded), staged through the shared tile and stored as
//      16-byte rows.
// Each rounding of the composite is reproduced (T between every two ops), so the kernel's error
// is the composite's; only the GEMMs' summation order differs from cuBLAS'. Rows are independent
// (a NaN stays in its row). Reads x and attn once and writes out once: 31 MB at TSA's shape.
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

#include <cstdint>

#include "common/cuda_launch.cuh"
#include "common/cuda_mma.cuh"
#include "ops/attention_mlp/attention_mlp.h"

namespace priormotion {
namespace {

using cuda_mma::ldmatrix_x4;
using cuda_mma::mma_16816;
using cuda_mma::pack2;
using cuda_mma::rounded;
using cuda_mma::to_float;
using cuda_mma::unpack2;

constexpr int kC = static_cast<int>(attention_mlp_detail::kC);  // 64
constexpr int kS = kC + 8;       // stride of a 64-wide shared row, in elements (144 bytes: the 8 rows
                                 // an ldmatrix reads, and a quad's 4-byte accesses, in distinct banks)
constexpr int kRows = 16;        // rows a warp tile (the mma's M)
constexpr int kWarps = 4, kThreads = 32 * kWarps;

// Shared memory, in bytes (every offset 16-byte aligned for H a multiple of 64).
struct Layout {
  int wp, w1, w2, bias, tiles, total;
  __host__ __device__ explicit Layout(int H) {
    wp = 0;                             // T [kC][kS]      proj_weight
    w1 = wp + kC * kS * 2;              // T [H][kS]       fc1_weight
    w2 = w1 + H * kS * 2;               // T [kC][H + 8]   fc2_weight
    bias = w2 + kC * (H + 8) * 2;       // float: proj_bias, norm_weight, norm_bias, fc2_bias [kC]; fc1_bias [H]
    tiles = bias + (4 * kC + H) * 4;    // per warp: T attn [kRows][kS], T x (then out) [kRows][kS]
    total = tiles + kWarps * 2 * kRows * kS * 2;
  }
};

__device__ __forceinline__ float gelu_erf(float v) {  // F.gelu's default (erf) form, in float32
  return v * 0.5f * (1.0f + erff(v * 0.70710678118654752440f));
}

// Rows of `cols` elements (a multiple of 8) from global (row-major, contiguous) into shared rows of
// `stride` elements, 16 bytes at a time, by the whole CTA.
template <typename T>
__device__ __forceinline__ void stage_rows(T* dst, int stride, const T* src, int rows, int cols) {
  const int chunks = cols / 8;
  for (int i = threadIdx.x; i < rows * chunks; i += kThreads) {
    const int r = i / chunks, c = (i - r * chunks) * 8;
    *reinterpret_cast<uint4*>(dst + r * stride + c) = *reinterpret_cast<const uint4*>(src + int64_t(r) * cols + c);
  }
}

// acc (16 x 8, fp32) += A (16 rows x 64 k, four k-steps of fragments) x B, whose 8 columns are the
// rows `b` .. b + 7 (64 k-values each, `stride` elements apart) of a [n][k] weight in shared memory.
template <typename T>
__device__ __forceinline__ void mma_k64(float (&acc)[4], const uint32_t (&a)[4][4], const T* b, int stride) {
  const int lane = threadIdx.x & 31;
#pragma unroll
  for (int kp = 0; kp < 2; ++kp) {  // one ldmatrix.x4: B of k-steps 2kp and 2kp + 1
    uint32_t f[4];
    ldmatrix_x4(f, b + (lane & 7) * stride + 32 * kp + 8 * (lane >> 3));
    mma_16816<T>(acc, a[2 * kp], f[0], f[1]);
    mma_16816<T>(acc, a[2 * kp + 1], f[2], f[3]);
  }
}

template <typename T>
__global__ void __launch_bounds__(kThreads, 2)
    attention_mlp_kernel(const T* __restrict__ x, const T* __restrict__ attn, const T* __restrict__ pw,
                         const T* __restrict__ pb, const T* __restrict__ nw, const T* __restrict__ nb,
                         const T* __restrict__ w1, const T* __restrict__ b1, const T* __restrict__ w2,
                         const T* __restrict__ b2, T* __restrict__ out, int64_t rows, int H, float eps) {
  extern __shared__ __align__(16) unsigned char smem[];
  const Layout L(H);
  T* s_wp = reinterpret_cast<T*>(smem + L.wp);
  T* s_w1 = reinterpret_cast<T*>(smem + L.w1);
  T* s_w2 = reinterpret_cast<T*>(smem + L.w2);
  float* s_pb = reinterpret_cast<float*>(smem + L.bias);
  float* s_nw = s_pb + kC;
  float* s_nb = s_nw + kC;
  float* s_b2 = s_nb + kC;
  float* s_b1 = s_b2 + kC;
  const int H8 = H + 8;
  stage_rows(s_wp, kS, pw, kC, kC);
  stage_rows(s_w1, kS, w1, H, kC);
  stage_rows(s_w2, H8, w2, kC, H);
  for (int i = threadIdx.x; i < kC; i += kThreads) {
    s_pb[i] = to_float(pb[i]);
    s_nw[i] = to_float(nw[i]);
    s_nb[i] = to_float(nb[i]);
    s_b2[i] = to_float(b2[i]);
  }
  for (int i = threadIdx.x; i < H; i += kThreads) s_b1[i] = to_float(b1[i]);
  __syncthreads();  // the only CTA-wide barrier: from here on every warp works alone

  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, g = lane >> 2, q = lane & 3;
  T* s_a = reinterpret_cast<T*>(smem + L.tiles) + warp * 2 * kRows * kS;
  T* s_x = s_a + kRows * kS;
  // A's ldmatrix address: lane l names row (l & 7) of matrix (l >> 3) of a 16 x 16 k-step.
  const int a_row = (lane & 7) + 8 * ((lane >> 3) & 1), a_col = 8 * (lane >> 4);
  const float inv_c = 1.0f / kC;
  const int64_t tiles = (rows + kRows - 1) / kRows;
  for (int64_t tile = int64_t(blockIdx.x) * kWarps + warp; tile < tiles; tile += int64_t(gridDim.x) * kWarps) {
    const int64_t r0 = tile * kRows;
    // 1. 16 rows of attn and x: 128 16-byte chunks each, 4 a lane.
#pragma unroll
    for (int k = 0; k < 4; ++k) {
      const int c = lane + 32 * k, r = c >> 3, col = (c & 7) * 8;
      uint4 va = make_uint4(0, 0, 0, 0), vx = va;
      if (r0 + r < rows) {
        va = *reinterpret_cast<const uint4*>(attn + (r0 + r) * kC + col);
        vx = *reinterpret_cast<const uint4*>(x + (r0 + r) * kC + col);
      }
      *reinterpret_cast<uint4*>(s_a + r * kS + col) = va;
      *reinterpret_cast<uint4*>(s_x + r * kS + col) = vx;
    }
    __syncwarp();

    // 2. y = x + round(attn proj^T + b), rounded; yf[n] = (row g: cols 8n+2q, +1; row g+8: the same).
    uint32_t a[4][4];
#pragma unroll
    for (int kk = 0; kk < 4; ++kk) ldmatrix_x4(a[kk], s_a + a_row * kS + 16 * kk + a_col);
    float yf[8][4];
#pragma unroll
    for (int n = 0; n < 8; ++n) {
      float acc[4] = {0.0f, 0.0f, 0.0f, 0.0f};
      mma_k64<T>(acc, a, s_wp + 8 * n * kS, kS);
      const int col = 8 * n + 2 * q;
      const float2 x0 = unpack2<T>(*reinterpret_cast<const uint32_t*>(s_x + g * kS + col));
      const float2 x1 = unpack2<T>(*reinterpret_cast<const uint32_t*>(s_x + (g + 8) * kS + col));
      yf[n][0] = rounded(x0.x + rounded(acc[0] + s_pb[col], T{}), T{});
      yf[n][1] = rounded(x0.y + rounded(acc[1] + s_pb[col + 1], T{}), T{});
      yf[n][2] = rounded(x1.x + rounded(acc[2] + s_pb[col], T{}), T{});
      yf[n][3] = rounded(x1.y + rounded(acc[3] + s_pb[col + 1], T{}), T{});
    }

    // 3. LayerNorm of rows g and g + 8 (the quad holds a row: lanes 4g .. 4g+3).
    float s0 = 0.0f, s1 = 0.0f;
#pragma unroll
    for (int n = 0; n < 8; ++n) {
      s0 += yf[n][0] + yf[n][1];
      s1 += yf[n][2] + yf[n][3];
    }
#pragma unroll
    for (int o = 1; o < 4; o <<= 1) {
      s0 += __shfl_xor_sync(0xffffffffu, s0, o);
      s1 += __shfl_xor_sync(0xffffffffu, s1, o);
    }
    const float m0 = s0 * inv_c, m1 = s1 * inv_c;
    float v0 = 0.0f, v1 = 0.0f;
#pragma unroll
    for (int n = 0; n < 8; ++n) {
      v0 = fmaf(yf[n][0] - m0, yf[n][0] - m0, v0);
      v0 = fmaf(yf[n][1] - m0, yf[n][1] - m0, v0);
      v1 = fmaf(yf[n][2] - m1, yf[n][2] - m1, v1);
      v1 = fmaf(yf[n][3] - m1, yf[n][3] - m1, v1);
    }
#pragma unroll
    for (int o = 1; o < 4; o <<= 1) {
      v0 += __shfl_xor_sync(0xffffffffu, v0, o);
      v1 += __shfl_xor_sync(0xffffffffu, v1, o);
    }
    const float r0s = rsqrtf(v0 * inv_c + eps), r1s = rsqrtf(v1 * inv_c + eps);
    uint32_t an[4][4];  // LN(y) rounded to T, as fc1's A fragments
#pragma unroll
    for (int kk = 0; kk < 4; ++kk) {
#pragma unroll
      for (int h = 0; h < 2; ++h) {  // n-tile 2kk + h: A registers h*2 (row g) and h*2 + 1 (row g+8)
        const int n = 2 * kk + h, col = 8 * n + 2 * q;
        an[kk][2 * h] = pack2<T>((yf[n][0] - m0) * r0s * s_nw[col] + s_nb[col],
                                 (yf[n][1] - m0) * r0s * s_nw[col + 1] + s_nb[col + 1]);
        an[kk][2 * h + 1] = pack2<T>((yf[n][2] - m1) * r1s * s_nw[col] + s_nb[col],
                                     (yf[n][3] - m1) * r1s * s_nw[col + 1] + s_nb[col + 1]);
      }
    }

    // 4. fc1 + GELU + fc2, 64 hidden units at a time.
    float o[8][4];
#pragma unroll
    for (int n = 0; n < 8; ++n) o[n][0] = o[n][1] = o[n][2] = o[n][3] = 0.0f;
    for (int hc = 0; hc < H; hc += 64) {
      uint32_t ag[4][4];  // GELU(fc1) of this chunk rounded to T, as fc2's A fragments
#pragma unroll
      for (int n = 0; n < 8; ++n) {
        float acc[4] = {0.0f, 0.0f, 0.0f, 0.0f};
        mma_k64<T>(acc, an, s_w1 + (hc + 8 * n) * kS, kS);
        const int col = hc + 8 * n + 2 * q;
        const int kk = n >> 1, h = n & 1;
        ag[kk][2 * h] = pack2<T>(gelu_erf(rounded(acc[0] + s_b1[col], T{})),
                                 gelu_erf(rounded(acc[1] + s_b1[col + 1], T{})));
        ag[kk][2 * h + 1] = pack2<T>(gelu_erf(rounded(acc[2] + s_b1[col], T{})),
                                     gelu_erf(rounded(acc[3] + s_b1[col + 1], T{})));
      }
#pragma unroll
      for (int n = 0; n < 8; ++n) mma_k64<T>(o[n], ag, s_w2 + 8 * n * H8 + hc, H8);
    }

    // 5. out = y + round(fc2 + b), rounded; staged in s_x (this lane's x values are all read), then
    // 16-byte rows.
#pragma unroll
    for (int n = 0; n < 8; ++n) {
      const int col = 8 * n + 2 * q;
      *reinterpret_cast<uint32_t*>(s_x + g * kS + col) =
          pack2<T>(yf[n][0] + rounded(o[n][0] + s_b2[col], T{}), yf[n][1] + rounded(o[n][1] + s_b2[col + 1], T{}));
      *reinterpret_cast<uint32_t*>(s_x + (g + 8) * kS + col) =
          pack2<T>(yf[n][2] + rounded(o[n][2] + s_b2[col], T{}), yf[n][3] + rounded(o[n][3] + s_b2[col + 1], T{}));
    }
    __syncwarp();
#pragma unroll
    for (int k = 0; k < 4; ++k) {
      const int c = lane + 32 * k, r = c >> 3, col = (c & 7) * 8;
      if (r0 + r < rows)
        *reinterpret_cast<uint4*>(out + (r0 + r) * kC + col) = *reinterpret_cast<const uint4*>(s_x + r * kS + col);
    }
    __syncwarp();  // the next tile's loads overwrite s_a and s_x
  }
}

template <typename T>
const T* dev_ptr(const at::Tensor& t) {
  return reinterpret_cast<const T*>(t.const_data_ptr());
}

at::Tensor attention_mlp_cuda(const at::Tensor& x_in, const at::Tensor& attn_in, const at::Tensor& proj_weight,
                              const at::Tensor& proj_bias, const at::Tensor& norm_weight,
                              const at::Tensor& norm_bias, const at::Tensor& fc1_weight,
                              const at::Tensor& fc1_bias, const at::Tensor& fc2_weight,
                              const at::Tensor& fc2_bias, double eps) {
  const int64_t H = attention_mlp_detail::check_inputs(x_in, attn_in, proj_weight, proj_bias, norm_weight,
                                                       norm_bias, fc1_weight, fc1_bias, fc2_weight,
                                                       fc2_bias, eps);
  TORCH_CHECK(x_in.is_cuda(), "x must be a CUDA tensor here, got ", describe(x_in));
  c10::cuda::CUDAGuard guard(x_in.device());
  if (!attention_mlp_detail::kernel_applies(x_in.scalar_type(), x_in.size(1), H))
    return attention_mlp_detail::composite(x_in, attn_in, proj_weight, proj_bias, norm_weight, norm_bias,
                                           fc1_weight, fc1_bias, fc2_weight, fc2_bias, eps);
  // 16-byte loads everywhere: contiguous, 16-byte aligned (a view at an odd offset is copied).
  const auto prep = [](const at::Tensor& t) { return cuda_launch::aligned16(t.contiguous()); };
  const at::Tensor x = prep(x_in), attn = prep(attn_in), pw = prep(proj_weight), w1 = prep(fc1_weight),
                   w2 = prep(fc2_weight);
  const at::Tensor pb = proj_bias.contiguous(), nw = norm_weight.contiguous(), nb = norm_bias.contiguous(),
                   b1 = fc1_bias.contiguous(), b2 = fc2_bias.contiguous();
  const int64_t rows = x.size(0);
  at::Tensor out = at::empty({rows, kC}, x.options());
  if (rows == 0) return out;
  const int dev = x.device().index();
  const Layout L(static_cast<int>(H));
  const auto go = [&](auto tag) {
    using T = decltype(tag);
    const void* kernel = reinterpret_cast<const void*>(attention_mlp_kernel<T>);
    cuda_launch::allow_dynamic_shared_memory(kernel, Layout(static_cast<int>(attention_mlp_detail::kMaxHidden)).total, dev);
    const int64_t warp_tiles = (rows + kRows - 1) / kRows;
    const int blocks = cuda_launch::persistent_blocks(kernel, kThreads, L.total, dev, (warp_tiles + kWarps - 1) / kWarps);
    attention_mlp_kernel<T><<<blocks, kThreads, L.total, c10::cuda::getCurrentCUDAStream()>>>(
        dev_ptr<T>(x), dev_ptr<T>(attn), dev_ptr<T>(pw), dev_ptr<T>(pb), dev_ptr<T>(nw), dev_ptr<T>(nb),
        dev_ptr<T>(w1), dev_ptr<T>(b1), dev_ptr<T>(w2), dev_ptr<T>(b2),
        reinterpret_cast<T*>(out.mutable_data_ptr()), rows, static_cast<int>(H), static_cast<float>(eps));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  if (x.scalar_type() == at::kHalf)
    go(__half{});
  else
    go(__nv_bfloat16{});
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("attention_mlp", &attention_mlp_cuda); }

}  // namespace priormotion
