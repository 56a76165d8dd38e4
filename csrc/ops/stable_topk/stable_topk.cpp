// SPDX-License-Identifier: Apache-2.0
// stable_topk: schema, C++ entry and the composite. Kernels: cpu/ (the composite), cuda/ (a
// bitonic sort of each row in shared memory).
// The k largest values of each row in descending order, ties by the lower index first: what
// PriorMotion's instance selection takes (the 64 best peak scores of 4,096 cells a sample). ATen's
// stable sort of the whole row (a radix sort on CUDA) took 41.7 us on the critical path of an
// H100 frame for 64 of 4,096 values.
#include <ATen/TensorOperators.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/ops/sort.h>
#include <torch/library.h>

#include "ops/ops.h"
#include "ops/stable_topk/stable_topk.h"

namespace priormotion {
namespace stable_topk_detail {

std::tuple<at::Tensor, at::Tensor> composite(const at::Tensor& x, int64_t k) {
  // x + 0.0 turns -0.0 into +0.0 (IEEE: -0 + +0 = +0), so signed zeros tie on every backend.
  const at::Tensor key = -(x + 0.0);
  at::Tensor idx = std::get<1>(at::sort(key, /*stable=*/true, 1, false)).slice(1, 0, k).contiguous();
  return {x.gather(1, idx), idx};
}

}  // namespace stable_topk_detail

namespace ops {

std::tuple<at::Tensor, at::Tensor> stable_topk(const at::Tensor& x, int64_t k) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::stable_topk", "")
                       .typed<decltype(stable_topk)>();
  return op.call(x, k);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def("stable_topk(Tensor x, int k) -> (Tensor values, Tensor indices)");
}

}  // namespace ops
}  // namespace priormotion
