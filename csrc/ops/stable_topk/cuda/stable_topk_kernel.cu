// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of stable_topk: one block of 1024 threads a row, rows of up to 16,384 values (longer
// rows: the composite, ATen's stable sort).
//
// Each value has an order-preserving 32-bit code (NaN lowest, -0.0 coded as +0.0); the row's k
// largest under (code descending, index ascending) are the answer. Session 19's kernel sorted the
// whole row (a bitonic sort of 4,096 64-bit keys: 78 barrier-separated stages), 45 us in an H200
// frame (session 32) for 64 of them. This one selects first, then sorts only the k:
//   1. radix select of the k-th largest code V in four 8-bit passes: a 256-bin histogram of the
//      codes that match the digits chosen so far (warp-aggregated shared atomics: PriorMotion's
//      rows are mostly one repeated -1 key), then warp 0 finds the bin where the count from the
//      top reaches the k still wanted;
//   2. the keys with code > V are all taken (fewer than k); of those with code == V the lowest
//      indices are taken, as many as still wanted: a block-wide scan over the threads, each owning
//      a contiguous run of indices, ranks the ties in index order;
//   3. the taken keys, as 64-bit composites (code above the inverted index: all distinct, so no
//      stability is needed), bitonic-sorted in shared memory (k padded to a power of two with zero
//      keys, which sort below every real one) and decoded into (value, index).
// The same outputs as the sort of every key, by construction; test_stable_topk.py checks them bit
// for bit against the reference.
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>

#include "common/cuda_launch.cuh"
#include "ops/stable_topk/stable_topk.h"

namespace priormotion {
namespace {

constexpr int kThreads = 1024, kWarps = kThreads / 32;
constexpr int kMaxPer = static_cast<int>(stable_topk_detail::kMaxKernelColumns / kThreads);  // 16
static_assert(kMaxPer * kThreads == stable_topk_detail::kMaxKernelColumns, "whole runs a thread");

// An order-preserving map of float32 to uint32 (larger value, larger code): NaN 0, below -inf's
// 0x007FFFFF; -0.0 coded as +0.0.
__device__ __forceinline__ uint32_t ordered_bits(float v) {
  if (v != v) return 0u;
  if (v == 0.0f) v = 0.0f;
  const uint32_t b = __float_as_uint(v);
  return (b & 0x80000000u) ? ~b : (b | 0x80000000u);
}

struct Shared {
  unsigned hist[256];
  int warp_sums[kWarps];
  uint32_t prefix;  // the digits of V chosen so far
  int wanted;       // how many keys with the chosen digits are still to be taken
  int taken;        // the selection's fill counter
};

// thread t owns indices [t * per, min(n, (t + 1) * per)); codes kept in registers.
__global__ void __launch_bounds__(kThreads)
    stable_topk_kernel(const float* __restrict__ x, int64_t row_stride, int n, int per, int padded_k,
                       int k, float* __restrict__ values, int64_t* __restrict__ indices) {
  extern __shared__ unsigned long long sel[];  // [padded_k]
  __shared__ Shared sh;
  const float* xr = x + static_cast<int64_t>(blockIdx.x) * row_stride;
  const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;
  const int first = tid * per;
  uint32_t code[kMaxPer];
#pragma unroll
  for (int j = 0; j < kMaxPer; ++j) code[j] = j < per && first + j < n ? ordered_bits(xr[first + j]) : 0u;
  for (int i = tid; i < padded_k; i += kThreads) sel[i] = 0ull;
  if (tid == 0) {
    sh.prefix = 0u;
    sh.wanted = k;
    sh.taken = 0;
  }

  // 1. Radix select: V's digits from the top, 8 bits a pass.
  uint32_t mask = 0u;
#pragma unroll 1
  for (int shift = 24; shift >= 0; shift -= 8) {
    for (int i = tid; i < 256; i += kThreads) sh.hist[i] = 0u;
    __syncthreads();
    const uint32_t prefix = sh.prefix;  // (published by the previous pass's last barrier)
#pragma unroll
    for (int j = 0; j < kMaxPer; ++j) {
      if (j >= per) break;  // block-uniform
      const bool in = first + j < n && (code[j] & mask) == prefix;
      const int digit = in ? static_cast<int>((code[j] >> shift) & 255u) : -1;
      const unsigned peers = __match_any_sync(0xffffffffu, digit);
      if (digit >= 0 && lane == __ffs(peers) - 1) atomicAdd(&sh.hist[digit], __popc(peers));
    }
    __syncthreads();
    if (warp == 0) {  // lane l holds bins 255 - 8l down to 248 - 8l: counts from the top
      const int wanted = sh.wanted;
      unsigned c[8], sum = 0;
#pragma unroll
      for (int b = 0; b < 8; ++b) {
        c[b] = sh.hist[255 - 8 * lane - b];
        sum += c[b];
      }
      unsigned incl = sum;
#pragma unroll
      for (int o = 1; o < 32; o <<= 1) {
        const unsigned v = __shfl_up_sync(0xffffffffu, incl, o);
        if (lane >= o) incl += v;
      }
      const unsigned reach = __ballot_sync(0xffffffffu, incl >= static_cast<unsigned>(wanted));
      const int owner = __ffs(reach) - 1;  // wanted <= the matching keys, so some lane reaches it
      if (lane == owner) {
        unsigned above = incl - sum;  // keys in higher bins
        int b = 0;
        while (above + c[b] < static_cast<unsigned>(wanted)) above += c[b++];
        sh.prefix = prefix | (static_cast<uint32_t>(255 - 8 * lane - b) << shift);
        sh.wanted = wanted - static_cast<int>(above);
      }
    }
    mask |= 255u << shift;
    __syncthreads();  // warp 0's reads of the bins before the next pass clears them; its writes
  }
  const uint32_t v = sh.prefix;
  const int ties_wanted = sh.wanted;  // of the keys with code == V, the lowest indices

  // 2. Rank this thread's ties in index order: an exclusive scan of the per-thread tie counts.
  int mine = 0;
#pragma unroll
  for (int j = 0; j < kMaxPer; ++j)
    if (j < per && first + j < n && code[j] == v) ++mine;
  int incl = mine;
#pragma unroll
  for (int o = 1; o < 32; o <<= 1) {
    const int t = __shfl_up_sync(0xffffffffu, incl, o);
    if (lane >= o) incl += t;
  }
  if (lane == 31) sh.warp_sums[warp] = incl;
  __syncthreads();
  if (warp == 0) {
    const int w = sh.warp_sums[lane];
    int wi = w;
#pragma unroll
    for (int o = 1; o < 32; o <<= 1) {
      const int t = __shfl_up_sync(0xffffffffu, wi, o);
      if (lane >= o) wi += t;
    }
    sh.warp_sums[lane] = wi - w;  // exclusive
  }
  __syncthreads();
  int rank = sh.warp_sums[warp] + incl - mine;

  // 3. Take the keys above V and the first ties; sort the k taken keys.
#pragma unroll
  for (int j = 0; j < kMaxPer; ++j) {
    if (j >= per) break;
    const int i = first + j;
    if (i >= n) break;
    bool take = code[j] > v;
    if (code[j] == v) take = rank++ < ties_wanted;
    if (take)
      sel[atomicAdd(&sh.taken, 1)] =
          (static_cast<unsigned long long>(code[j]) << 32) | (0xFFFFFFFFu - static_cast<uint32_t>(i));
  }
  __syncthreads();
  for (int size = 2; size <= padded_k; size <<= 1) {  // bitonic, descending overall
    for (int stride = size >> 1; stride > 0; stride >>= 1) {
      for (int t = tid; t < padded_k / 2; t += kThreads) {
        const int i = 2 * t - (t & (stride - 1));  // t with a zero bit inserted at log2(stride)
        const int j = i + stride;
        const bool descending = (i & size) == 0;
        const unsigned long long a = sel[i], b = sel[j];
        if ((a < b) == descending) {
          sel[i] = b;
          sel[j] = a;
        }
      }
      __syncthreads();
    }
  }
  const int64_t out = static_cast<int64_t>(blockIdx.x) * k;
  for (int i = tid; i < k; i += kThreads) {
    const int col = static_cast<int>(0xFFFFFFFFu - static_cast<uint32_t>(sel[i]));
    indices[out + i] = col;
    values[out + i] = xr[col];  // the value as given (-0.0 stays -0.0)
  }
}

std::tuple<at::Tensor, at::Tensor> stable_topk_cuda(const at::Tensor& x_in, int64_t k) {
  stable_topk_detail::check_inputs(x_in, k);
  TORCH_CHECK(x_in.is_cuda(), "x must be a CUDA tensor here, got ", describe(x_in));
  c10::cuda::CUDAGuard guard(x_in.device());
  const int64_t rows = x_in.size(0), n = x_in.size(1);
  if (n > stable_topk_detail::kMaxKernelColumns) return stable_topk_detail::composite(x_in, k);
  at::Tensor values = at::empty({rows, k}, x_in.options());
  at::Tensor indices = at::empty({rows, k}, x_in.options().dtype(at::kLong));
  if (rows == 0 || k == 0) return {values, indices};
  TORCH_CHECK(rows <= 0x7FFFFFFF, "x must have at most 2^31 - 1 rows here, got ", rows);
  const at::Tensor x = x_in.stride(1) == 1 ? x_in : x_in.contiguous();
  int padded_k = 1;
  while (padded_k < k) padded_k <<= 1;
  const int per = static_cast<int>((n + kThreads - 1) / kThreads);
  const int smem = padded_k * static_cast<int>(sizeof(unsigned long long));
  const void* kernel = reinterpret_cast<const void*>(stable_topk_kernel);
  cuda_launch::allow_dynamic_shared_memory(
      kernel, static_cast<int>(stable_topk_detail::kMaxKernelColumns * sizeof(unsigned long long)),
      x.device().index());
  stable_topk_kernel<<<static_cast<unsigned>(rows), kThreads, smem, c10::cuda::getCurrentCUDAStream()>>>(
      x.const_data_ptr<float>(), x.stride(0), static_cast<int>(n), per, padded_k, static_cast<int>(k),
      values.mutable_data_ptr<float>(), indices.mutable_data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {values, indices};
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("stable_topk", &stable_topk_cuda); }

}  // namespace priormotion
