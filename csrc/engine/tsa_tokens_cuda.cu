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

template <typename T>
__global__ void __launch_bounds__(kThreads)
    tokens_ln_kernel(const T* __restrict__ seq, int64_t s_n, int64_t s_t, int64_t s_c,
                     const float* __restrict__ w0, const float* __restrict__ w1,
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
    const T* s = seq + n * s_n + t * s_t;
    const float x0 = to_float(s[0]), x1 = to_float(s[s_c]);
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

std::pair<at::Tensor, at::Tensor> motion_tokens_ln_cuda(const at::Tensor& seq, const at::Tensor& weight_t,
                                                        const at::Tensor& bias, const at::Tensor& norm_weight,
                                                        const at::Tensor& norm_bias, double eps,
                                                        at::ScalarType dtype) {
  const int64_t N = seq.size(0), T = seq.size(1);
  TORCH_CHECK(seq.dim() == 3 && seq.size(2) == 2 && seq.scalar_type() == dtype && T >= 1 &&
                  weight_t.sizes() == at::IntArrayRef({2, kD}) && bias.sizes() == at::IntArrayRef({T, kD}) &&
                  norm_weight.numel() == kD && norm_bias.numel() == kD &&
                  tsa_tokens_cuda_supported(seq.device(), dtype, kD),
              "motion_tokens_ln_cuda: seq (N, T, 2) in dtype, weight_t (2, 64), bias (T, 64), norms (64,) on CUDA");
  for (const at::Tensor* p : {&weight_t, &bias, &norm_weight, &norm_bias})
    TORCH_CHECK(p->scalar_type() == at::kFloat && p->is_contiguous() && p->device() == seq.device(),
                "motion_tokens_ln_cuda: float32 contiguous parameters on seq's device");
  c10::cuda::CUDAGuard guard(seq.device());
  at::Tensor x = at::empty({N * T, kD}, seq.options()), ln = at::empty({N * T, kD}, seq.options());
  const int64_t rows = N * T;
  if (rows == 0) return {x, ln};
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, seq.device().index()));
  const int64_t per_block = kThreads / kLanes;
  const int blocks = static_cast<int>(std::min<int64_t>((rows + per_block - 1) / per_block, int64_t(sms) * 8));
  const auto go = [&](auto tag) {
    using T_ = decltype(tag);
    tokens_ln_kernel<T_><<<blocks, kThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
        reinterpret_cast<const T_*>(seq.const_data_ptr()), seq.stride(0), seq.stride(1), seq.stride(2),
        weight_t.const_data_ptr<float>(), weight_t.const_data_ptr<float>() + kD, bias.const_data_ptr<float>(),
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

}  // namespace priormotion::engine
