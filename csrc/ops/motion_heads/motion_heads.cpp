// SPDX-License-Identifier: Apache-2.0
// motion_heads: schema and C++ entry. Kernels: cpu/ (the composite), cuda/ (fused, fp16/bf16).
// MotionNet's three heads (3x3 conv + BN + ReLU, then a 1x1 each; merged: one 3x3 to M channels
// and a block-diagonal 1x1) and their post-processing. The CUDA kernel keeps the M-channel map and
// the logits on chip and writes only the float32 outputs.
#include <ATen/core/dispatch/Dispatcher.h>
#include <c10/util/Exception.h>
#include <torch/library.h>

#include "ops/motion_heads/motion_heads_graph.h"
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

// motion_heads_graph.h: the capture scope (any build; only CUDA launches look at it).
namespace priormotion::motion_heads_detail {
namespace {
thread_local CapturedOutputs* t_capturing = nullptr;
}
CaptureOutputsScope::CaptureOutputsScope(CapturedOutputs* into) : previous_(t_capturing) {
  t_capturing = into;
}
CaptureOutputsScope::~CaptureOutputsScope() { t_capturing = previous_; }
CapturedOutputs* capturing_outputs() { return t_capturing; }
}  // namespace priormotion::motion_heads_detail

#if !PRIORMOTION_WITH_CUDA
// A build without CUDA has no captured graphs and no device tables (the CUDA definitions are in
// cuda/motion_heads_kernel.cu).
namespace priormotion::motion_heads_detail {
void point_outputs(void*, const OutputPointers&) {
  TORCH_CHECK(false, "motion_heads output tables: this priormotion build has no CUDA");
}
bool is_table_launch(void*) { return false; }
void register_table_kernel(const void*) {}
}  // namespace priormotion::motion_heads_detail
#endif
