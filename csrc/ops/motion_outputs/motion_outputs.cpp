// SPDX-License-Identifier: Apache-2.0
// motion_outputs: schema and C++ entry. Kernels: cpu/ (the composite), cuda/ (one pass).
// A frame's five float32 outputs from the heads' logits in any float dtype: float32 copies of the
// increments and the logits, and motion_postprocess of them. The engines end every CUDA frame
// whose heads are not motion_heads' fused kernel with it: one launch where there were three casts
// and motion_postprocess, and, captured in a CUDA graph, the launch that can write a fresh frame's
// tensors itself (motion_heads_graph.h), where they were clones of the graph's buffers.
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include "ops/ops.h"

namespace priormotion::ops {

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> motion_outputs(
    const at::Tensor& increments, const at::Tensor& class_logits, const at::Tensor& state_logits,
    double threshold) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::motion_outputs", "")
                       .typed<decltype(motion_outputs)>();
  return op.call(increments, class_logits, state_logits, threshold);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def(
      "motion_outputs(Tensor increments, Tensor class_logits, Tensor state_logits, "
      "float threshold=0.2) -> (Tensor increments_f32, Tensor class_logits_f32, "
      "Tensor state_logits_f32, Tensor displacement, Tensor keep_mask)");
}

}  // namespace priormotion::ops
