// SPDX-License-Identifier: Apache-2.0
// motion_heads: schema and C++ entry. Kernels: cpu/ (the composite), cuda/ (fused, fp16/bf16).
// MotionNet's three heads (3x3 conv + BN + ReLU, then a 1x1 each; merged: one 3x3 to M channels
// and a block-diagonal 1x1) and their post-processing. The CUDA kernel keeps the M-channel map and
// the logits on chip and writes only the float32 outputs.
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include "ops/ops.h"

namespace priormotion::ops {

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> motion_heads(
    const at::Tensor& features, const at::Tensor& w1, const std::optional<at::Tensor>& b1,
    const at::Tensor& w2, const std::optional<at::Tensor>& b2, int64_t num_classes,
    double threshold) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::motion_heads", "")
                       .typed<decltype(motion_heads)>();
  return op.call(features, w1, b1, w2, b2, num_classes, threshold);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def(
      "motion_heads(Tensor features, Tensor w1, Tensor? b1, Tensor w2, Tensor? b2, int num_classes, "
      "float threshold=0.2) -> (Tensor increments, Tensor class_logits, Tensor state_logits, "
      "Tensor displacement, Tensor keep_mask)");
}

}  // namespace priormotion::ops

#if !PRIORMOTION_WITH_CUDA
// A build without CUDA has no captured graphs: no node is ever the fused kernel's
// (motion_heads_graph.h; the CUDA definitions are in cuda/motion_heads_kernel.cu).
#include <c10/util/Exception.h>

#include "ops/motion_heads/motion_heads_graph.h"

namespace priormotion::motion_heads_detail {
struct GraphNode::Impl {};
GraphNode::GraphNode(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
GraphNode::~GraphNode() = default;
std::unique_ptr<GraphNode> GraphNode::find(void*, void*) { return nullptr; }
const OutputPointers& GraphNode::captured() const {
  C10_THROW_ERROR(Error, "motion_heads graph nodes: this priormotion build has no CUDA");
}
void GraphNode::retarget(void*, const OutputPointers&) {
  TORCH_CHECK(false, "motion_heads graph nodes: this priormotion build has no CUDA");
}
}  // namespace priormotion::motion_heads_detail
#endif
