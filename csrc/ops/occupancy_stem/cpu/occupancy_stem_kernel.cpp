// SPDX-License-Identifier: Apache-2.0
// CPU kernel of occupancy_stem: the two layers one after the other (occupancy_conv's AVX-512 pass,
// then oneDNN's convolution). Fusing them pays on the GPU, where the intermediate's DRAM round trip
// and a launch are a large part of the layer; the CPU engine runs its own packed convolution.
#include <torch/library.h>

#include "ops/occupancy_stem/occupancy_stem.h"

namespace priormotion {
namespace {

at::Tensor occupancy_stem_cpu(const at::Tensor& bev, const at::Tensor& w1,
                              const std::optional<at::Tensor>& b1, const at::Tensor& w2,
                              const std::optional<at::Tensor>& b2, at::ScalarType dtype) {
  occupancy_stem_detail::check_inputs(bev, w1, b1, w2, b2, dtype);
  TORCH_CHECK(bev.device().is_cpu(), "bev must be a CPU tensor here, got ", describe(bev));
  return occupancy_stem_detail::composite(bev, w1, b1, w2, b2, dtype);
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("occupancy_stem", &occupancy_stem_cpu); }

}  // namespace priormotion
