// SPDX-License-Identifier: Apache-2.0
// The PriorMotion engine's TSA front on CUDA: the motion-token embedding (Linear(2 -> 64) + the
// bias and time embedding) and TSA's first LayerNorm in one pass. ATen's route was a 2-column GEMM
// (cuBLAS' FFMA kernel, 16.5 us at 81,920 rows on an H100), a broadcast bias add (16.8 us, not
// vectorised) and layer_norm_rows (8.4 us) on the global branch's critical path; this pass reads
// the 2 values of a row and writes its 2 x 128 bytes once.
// 8 lanes a row (8 channels each, 16-byte stores), 4 rows a warp; the row's LayerNorm sums over
// the 8 lanes by shuffles. The token is the CPU pass's float32 expression (engine/tsa_tokens.cpp:
// fma(s1, w1, s0 * w0) + bias, rounded once), the LayerNorm layer_norm_rows' formula on the
// rounded tokens. The engine's CUDA default since session 32 ($PRIORMOTION_TSA_ATEN=1: ATen's
// ops); its test is test_engine_priormotion.py: test_cuda_tsa_tokens_pass_is_as_exact_as_atens_ops,
// memcheck- and racecheck-clean (sessions 20-25).
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <algorithm>
#include <cstdint>

#include "common/check.h"
#include "common/cuda_mma.cuh"
#include "engine/tsa_tokens.h"

namespace priormotion::engine {
namespace {

constexpr int kD = 64, kLanes = 8, kPer = kD / kLanes, kThreads = 256;

using cuda_mma::from_float;
using cuda_mma::to_float;

template <typename T>
struct alignas(16) Chunk {  // one lane's kPer channels
  T v[kPer];
};

// A row's two token inputs read from seq (N, T, 2), any strides.
template <typename T>
struct SeqSource {
  const T* seq;
  int64_t s_n, s_t, s_c;
  __device__ __forceinline__ float2 operator()(int64_t n, int t) const {
    const T* s = seq + n * s_n + t * s_t;
    return make_float2(to_float(s[0]), to_float(s[s_c]));
  }
};

// A row's two token inputs as ATen's avg_pool2d makes them from M0 (B, T, 2, H, W), any strides:
// cell n = (b * h + y) * w + x of the (H / down, W / down) grid (pooled.permute(0, 2, 3, 1)'s
// order), each of the two values the float32 sum of the down x down pixels in row-major order,
// divided by down^2 and rounded to T (ATen's CUDA avg_pool2d, NCHW and NHWC kernels alike:
// aveval += in[h][w] over h, then w; out = (scalar_t)(aveval / divide_factor)). So the tokens are
// those of SeqSource over ATen's pooled map, bit for bit. (Every lane of a row sums the window
// itself: the 8 lanes load the same words, one transaction a warp.)
template <typename T>
struct PooledSource {
  const T* m0;
  int64_t m_b, m_t, m_c, m_y, m_x;
  int h_low, w_low, down;
  __device__ __forceinline__ float2 operator()(int64_t n, int t) const {
    const int cell = static_cast<int>(n), cells = h_low * w_low;  // < 2^31 (the launcher checks)
    const int b = cell / cells, r = cell - b * cells, y = r / w_low, x = r - y * w_low;
    const T* base = m0 + int64_t(b) * m_b + t * m_t + int64_t(y) * down * m_y + int64_t(x) * down * m_x;
    float s0 = 0.0f, s1 = 0.0f;
    for (int i = 0; i < down; ++i)
      for (int j = 0; j < down; ++j) {
        const T* p = base + i * m_y + j * m_x;
        s0 = __fadd_rn(s0, to_float(p[0]));
        s1 = __fadd_rn(s1, to_float(p[m_c]));
      }
    const float div = static_cast<float>(down * down);
    return make_float2(to_float(from_float<T>(__fdiv_rn(s0, div))),
                       to_float(from_float<T>(__fdiv_rn(s1, div))));
  }
};

template <typename T, typename Source>
__global__ void __launch_bounds__(kThreads)
    tokens_ln_kernel(const Source src, const float* __restrict__ w0, const float* __restrict__ w1,
                     const float* __restrict__ bias, const float* __restrict__ nw,
                     const float* __restrict__ nb, T* __restrict__ x, T* __restrict__ ln, int64_t rows,
                     int steps, float eps) {
  const int sub = threadIdx.x % kLanes, c0 = sub * kPer;
  float a[kPer], b[kPer], g[kPer], h[kPer];
#pragma unroll
  for (int j = 0; j < kPer; ++j) {
    a[j] = w0[c0 + j];
    b[j] = w1[c0 + j];
    g[j] = nw[c0 + j];
    h[j] = nb[c0 + j];
  }
  const int64_t per_block = kThreads / kLanes;
  // Warp-uniform trip counts (the shuffles take every lane): a row past the end is computed on
  // row rows - 1's inputs and not stored.
  for (int64_t base = int64_t(blockIdx.x) * per_block; base < rows; base += int64_t(gridDim.x) * per_block) {
    const int64_t r = base + threadIdx.x / kLanes;
    const bool ok = r < rows;
    const int64_t rr = ok ? r : rows - 1;
    const int64_t n = rr / steps;
    const int t = static_cast<int>(rr - n * steps);
    const float2 in = src(n, t);
    const float x0 = in.x, x1 = in.y;
    const float* bt = bias + int64_t(t) * kD + c0;
    float v[kPer];
    float sum = 0.0f;
#pragma unroll
    for (int j = 0; j < kPer; ++j) {
      v[j] = to_float(from_float<T>(__fmaf_rn(x1, b[j], x0 * a[j]) + bt[j]));  // rounded to T
      sum += v[j];
    }
#pragma unroll
    for (int o = 1; o < kLanes; o <<= 1) sum += __shfl_xor_sync(0xffffffffu, sum, o);
    const float mean = sum * (1.0f / kD);
    float q = 0.0f;
#pragma unroll
    for (int j = 0; j < kPer; ++j) q = fmaf(v[j] - mean, v[j] - mean, q);
#pragma unroll
    for (int o = 1; o < kLanes; o <<= 1) q += __shfl_xor_sync(0xffffffffu, q, o);
    const float rstd = rsqrtf(q * (1.0f / kD) + eps);
    if (ok) {
      Chunk<T> cx, cl;
#pragma unroll
      for (int j = 0; j < kPer; ++j) {
        cx.v[j] = from_float<T>(v[j]);
        cl.v[j] = from_float<T>((v[j] - mean) * rstd * g[j] + h[j]);
      }
      *reinterpret_cast<Chunk<T>*>(x + r * kD + c0) = cx;
      *reinterpret_cast<Chunk<T>*>(ln + r * kD + c0) = cl;
    }
  }
}

}  // namespace

bool tsa_tokens_cuda_supported(c10::Device device, at::ScalarType dtype, int64_t d) {
  return device.is_cuda() && is_float_type(dtype) && d == kD;
}

namespace {

void check_parameters(const at::Tensor& like, int64_t T, const at::Tensor& weight_t, const at::Tensor& bias,
                      const at::Tensor& norm_weight, const at::Tensor& norm_bias, const char* who) {
  TORCH_CHECK(weight_t.sizes() == at::IntArrayRef({2, kD}) && bias.sizes() == at::IntArrayRef({T, kD}) &&
                  norm_weight.numel() == kD && norm_bias.numel() == kD,
              who, ": weight_t (2, 64), bias (T, 64) with T = ", T, ", norms (64,), got ",
              describe(weight_t), ", ", describe(bias), ", ", describe(norm_weight), ", ", describe(norm_bias));
  for (const at::Tensor* p : {&weight_t, &bias, &norm_weight, &norm_bias})
    TORCH_CHECK(p->scalar_type() == at::kFloat && p->is_contiguous() && p->device() == like.device(),
                who, ": float32 contiguous parameters on the input's device, got ", describe(*p));
}

// (x, LN(x)) of rows N * T whose two inputs `make_source(type tag)` reads.
template <typename MakeSource>
std::pair<at::Tensor, at::Tensor> launch_tokens_ln(const at::Tensor& like, int64_t N, int64_t T,
                                                   const at::Tensor& weight_t, const at::Tensor& bias,
                                                   const at::Tensor& norm_weight, const at::Tensor& norm_bias,
                                                   double eps, at::ScalarType dtype, MakeSource make_source) {
  c10::cuda::CUDAGuard guard(like.device());
  const auto opts = like.options().dtype(dtype);
  at::Tensor x = at::empty({N * T, kD}, opts), ln = at::empty({N * T, kD}, opts);
  const int64_t rows = N * T;
  if (rows == 0) return {x, ln};
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, like.device().index()));
  const int64_t per_block = kThreads / kLanes;
  const int blocks = static_cast<int>(std::min<int64_t>((rows + per_block - 1) / per_block, int64_t(sms) * 8));
  const auto go = [&](auto tag) {
    using T_ = decltype(tag);
    const auto src = make_source(tag);
    tokens_ln_kernel<T_, decltype(src)><<<blocks, kThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
        src, weight_t.const_data_ptr<float>(), weight_t.const_data_ptr<float>() + kD, bias.const_data_ptr<float>(),
        norm_weight.const_data_ptr<float>(), norm_bias.const_data_ptr<float>(),
        reinterpret_cast<T_*>(x.mutable_data_ptr()), reinterpret_cast<T_*>(ln.mutable_data_ptr()), rows,
        static_cast<int>(T), static_cast<float>(eps));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  if (dtype == at::kFloat)
    go(float{});
  else if (dtype == at::kHalf)
    go(__half{});
  else
    go(__nv_bfloat16{});
  return {x, ln};
}

}  // namespace

std::pair<at::Tensor, at::Tensor> motion_tokens_ln_cuda(const at::Tensor& seq, const at::Tensor& weight_t,
                                                        const at::Tensor& bias, const at::Tensor& norm_weight,
                                                        const at::Tensor& norm_bias, double eps,
                                                        at::ScalarType dtype) {
  TORCH_CHECK(seq.dim() == 3 && seq.size(2) == 2 && seq.scalar_type() == dtype && seq.size(1) >= 1 &&
                  tsa_tokens_cuda_supported(seq.device(), dtype, kD),
              "motion_tokens_ln_cuda: seq must be (N, T >= 1, 2) on CUDA in the engine dtype, got ",
              describe(seq));
  const int64_t N = seq.size(0), T = seq.size(1);
  check_parameters(seq, T, weight_t, bias, norm_weight, norm_bias, "motion_tokens_ln_cuda");
  return launch_tokens_ln(seq, N, T, weight_t, bias, norm_weight, norm_bias, eps, dtype, [&](auto tag) {
    using T_ = decltype(tag);
    return SeqSource<T_>{reinterpret_cast<const T_*>(seq.const_data_ptr()), seq.stride(0), seq.stride(1),
                         seq.stride(2)};
  });
}

std::pair<at::Tensor, at::Tensor> motion_tokens_ln_pooled_cuda(const at::Tensor& m0, int64_t down,
                                                               const at::Tensor& weight_t, const at::Tensor& bias,
                                                               const at::Tensor& norm_weight,
                                                               const at::Tensor& norm_bias, double eps) {
  const at::ScalarType dtype = m0.scalar_type();
  TORCH_CHECK(m0.dim() == 5 && m0.size(2) == 2 && m0.size(1) >= 1 &&
                  tsa_tokens_cuda_supported(m0.device(), dtype, kD),
              "motion_tokens_ln_pooled_cuda: m0 must be a (B, T >= 1, 2, H, W) float32/float16/bfloat16 CUDA "
              "tensor, got ", describe(m0));
  const int64_t B = m0.size(0), T = m0.size(1), H = m0.size(3), W = m0.size(4);
  TORCH_CHECK(down >= 1 && down <= 16 && H % down == 0 && W % down == 0,
              "motion_tokens_ln_pooled_cuda: down (", down, ") must divide H and W (", H, ", ", W, ")");
  TORCH_CHECK(B * (H / down) * (W / down) < (int64_t{1} << 31),
              "motion_tokens_ln_pooled_cuda: more than 2^31 - 1 pooled cells (", describe(m0), ")");
  check_parameters(m0, T, weight_t, bias, norm_weight, norm_bias, "motion_tokens_ln_pooled_cuda");
  const int h_low = static_cast<int>(H / down), w_low = static_cast<int>(W / down);
  return launch_tokens_ln(m0, B * h_low * w_low, T, weight_t, bias, norm_weight, norm_bias, eps, dtype,
                          [&](auto tag) {
                            using T_ = decltype(tag);
                            return PooledSource<T_>{reinterpret_cast<const T_*>(m0.const_data_ptr()),
                                                    m0.stride(0), m0.stride(1), m0.stride(2), m0.stride(3),
                                                    m0.stride(4), h_low, w_low, static_cast<int>(down)};
                          });
}

}  // namespace priormotion::engine
