// SPDX-License-Identifier: Apache-2.0
// CPU kernel of motion_heads: the layers one after the other (oneDNN's convolutions, then
// motion_postprocess's AVX-512 pass). Fusing them pays on the GPU, where the heads' intermediate
// maps, the float32 casts and their launches are a large part of the frame.
#include <torch/library.h>

#include "ops/motion_heads/motion_heads.h"

namespace priormotion {
namespace {

motion_heads_detail::Outputs motion_heads_cpu(const at::Tensor& feats, const at::Tensor& w1,
                                              const std::optional<at::Tensor>& b1,
                                              const at::Tensor& w2,
                                              const std::optional<at::Tensor>& b2,
                                              int64_t num_classes, double threshold) {
  motion_heads_detail::check_inputs(feats, w1, b1, w2, b2, num_classes, threshold);
  TORCH_CHECK(feats.device().is_cpu(), "features must be a CPU tensor here, got ", describe(feats));
  return motion_heads_detail::composite(feats, w1, b1, w2, b2, num_classes, threshold);
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("motion_heads", &motion_heads_cpu); }

}  // namespace priormotion
