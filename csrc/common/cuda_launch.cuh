// SPDX-License-Identifier: Apache-2.0
// Host helpers for launching the persistent, shared-memory-heavy CUDA kernels.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/cuda/CUDAException.h>
#include <cuda_runtime_api.h>

#include <algorithm>
#include <cstdint>
#include <mutex>
#include <optional>
#include <set>
#include <utility>

namespace priormotion::cuda_launch {

// More than 48 KB of dynamic shared memory needs an opt-in per kernel and device; set once each.
inline void allow_dynamic_shared_memory(const void* kernel, int bytes, int device) {
  static std::mutex mu;
  static std::set<std::pair<const void*, int>> done;
  std::lock_guard<std::mutex> lock(mu);
  if (!done.insert({kernel, device}).second) return;
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, bytes));
}

// The same opt-in where the caller has another route: false (the error cleared, so that it does
// not surface at a later launch check) where the device cannot give `bytes`.
inline bool try_allow_dynamic_shared_memory(const void* kernel, int bytes) {
  if (cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, bytes) == cudaSuccess)
    return true;
  (void)cudaGetLastError();
  return false;
}

// A persistent grid: as many CTAs as fit on the device at once, at most one per work item.
inline int persistent_blocks(const void* kernel, int threads, int smem_bytes, int device,
                             int64_t items) {
  int sms = 0, per_sm = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, device));
  C10_CUDA_CHECK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kernel, threads, smem_bytes));
  return static_cast<int>(std::min<int64_t>(items, int64_t(sms) * std::max(per_sm, 1)));
}

// A kernel argument: the optional float32 tensor's data, or nullptr.
inline const float* ptr_or_null(const std::optional<at::Tensor>& t) {
  return t.has_value() ? t->const_data_ptr<float>() : nullptr;
}

inline std::optional<at::Tensor> contiguous_or_none(const std::optional<at::Tensor>& t) {
  return t.has_value() ? std::optional<at::Tensor>(t->contiguous()) : std::nullopt;
}

// Whether the data starts on a 16-byte boundary, which the kernels' 128-bit vector loads need (a
// view at an odd offset does not).
inline bool is_aligned16(const void* p) { return reinterpret_cast<uintptr_t>(p) % 16 == 0; }
inline bool is_aligned16(const at::Tensor& t) { return is_aligned16(t.const_data_ptr()); }

// For kernels that read t with 16-byte loads: a view at an odd offset is copied first.
inline at::Tensor aligned16(const at::Tensor& t) {
  return is_aligned16(t) ? t : t.clone();
}

}  // namespace priormotion::cuda_launch
