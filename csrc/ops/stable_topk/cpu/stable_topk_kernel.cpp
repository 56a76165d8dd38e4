// SPDX-License-Identifier: Apache-2.0
// CPU kernel of stable_topk: the composite (ATen's stable sort), the reference's bits.
#include <torch/library.h>

#include "ops/stable_topk/stable_topk.h"

namespace priormotion {
namespace {

std::tuple<at::Tensor, at::Tensor> stable_topk_cpu(const at::Tensor& x, int64_t k) {
  stable_topk_detail::check_inputs(x, k);
  TORCH_CHECK(x.device().is_cpu(), "x must be a CPU tensor here, got ", describe(x));
  return stable_topk_detail::composite(x, k);
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("stable_topk", &stable_topk_cpu); }

}  // namespace priormotion
