// SPDX-License-Identifier: Apache-2.0
// stable_topk: argument checks and the composite (ATen's stable sort), shared by every backend.
// Messages name the argument.
#pragma once

#include <ATen/core/Tensor.h>

#include <tuple>

#include "common/check.h"

namespace priormotion::stable_topk_detail {

// The CUDA kernel sorts a row in shared memory: rows of up to this many values (PriorMotion's
// 4,096 pattern cells at 256 x 256, 16,384 at 512 x 512). Longer rows take the composite.
constexpr int64_t kMaxKernelColumns = 16384;

// x (B, N) float32 with N >= 1, 0 <= k <= N.
inline void check_inputs(const at::Tensor& x, int64_t k) {
  TORCH_CHECK(x.dim() == 2 && x.scalar_type() == at::kFloat, "x must be (B, N) float32, got ",
              describe(x));
  TORCH_CHECK(x.size(1) >= 1, "x must have N >= 1 columns, got ", describe(x));
  TORCH_CHECK(k >= 0 && k <= x.size(1), "k must be in [0, N] = [0, ", x.size(1), "], got ", k);
}

// The first k of a stable ascending sort of -x (ties: lower index first; NaN last; -0.0 == +0.0,
// which ATen's CUDA radix sort would order, so zeros are made +0.0 first). stable_topk.cpp.
std::tuple<at::Tensor, at::Tensor> composite(const at::Tensor& x, int64_t k);

}  // namespace priormotion::stable_topk_detail
