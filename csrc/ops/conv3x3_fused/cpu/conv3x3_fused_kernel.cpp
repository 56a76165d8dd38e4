// SPDX-License-Identifier: Apache-2.0
// CPU kernel of conv3x3_fused: the composite (a float32 library convolution, then the epilogue in
// float32 and one rounding). The CPU engines run their convolutions through oneDNN with fused
// post-ops instead (engine/packed_conv.h); this is the op's portable definition.
#include <torch/library.h>

#include "ops/conv3x3_fused/conv3x3_fused.h"

namespace priormotion {
namespace {

at::Tensor conv3x3_fused_cpu(const at::Tensor& x, const at::Tensor& weight,
                             const std::optional<at::Tensor>& bias,
                             const std::optional<at::Tensor>& add, bool relu) {
  conv3x3_fused_detail::check_inputs(x, weight, bias, add);
  TORCH_CHECK(x.device().is_cpu(), "x must be a CPU tensor here, got ", describe(x));
  return conv3x3_fused_detail::composite(x, weight, bias, add, relu);
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("conv3x3_fused", &conv3x3_fused_cpu); }

}  // namespace priormotion
