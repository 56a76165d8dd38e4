// SPDX-License-Identifier: Apache-2.0
// ATen's oneDNN convolution ops (the ones Inductor's freezing emits), looked up once in the
// dispatcher and shared by the SGRU kernel and the C++ engine (and, at the end, the linear ops):
//   mkldnn::_convolution_pointwise(.binary)  conv + fused unary / binary post-op
//   mkldnn::_reorder_convolution_weight       the weight in oneDNN's blocked layout for an input
// Absent (a torch without oneDNN) or unsupported dtypes: supports() is false and callers use ATen.
//
// Widening. oneDNN runs bf16 natively only with AVX512-BF16 or AMX; on other
// x86 CPUs (AVX2-only ones: AMD Zen 3, most laptops) it refuses them, and ATen's fallback is a
// scalar low-precision im2col: a MotionNet bf16 frame took 6.7 s on 2 Zen 3 cores against 0.32 s
// in fp32. There widens(t) is true and callers run the float32 primitive on the operands converted
// to float32 (exact), then round the result to t once. That is the arithmetic of oneDNN's native
// bf16 kernels too (products of bf16 values summed in float32, bias and post-ops in float32, one
// rounding), so the function stays the bf16 model's up to the summation order.
// PRIORMOTION_ONEDNN_WIDEN=1 widens where native support exists too (tests, measurements).
#pragma once

#include <cstdlib>
#include <cstring>

#include <ATen/core/List.h>
#include <ATen/core/Tensor.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/core/stack.h>

#include <optional>
#include <vector>

namespace priormotion::onednn {

using ConvBinaryFn = at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                const std::optional<at::Tensor>&, at::IntArrayRef, at::IntArrayRef,
                                at::IntArrayRef, int64_t, c10::string_view,
                                std::optional<at::Scalar>, std::optional<c10::string_view>,
                                c10::List<std::optional<at::Scalar>>,
                                std::optional<c10::string_view>);
using ConvUnaryFn = at::Tensor(const at::Tensor&, const at::Tensor&,
                               const std::optional<at::Tensor>&, at::IntArrayRef, at::IntArrayRef,
                               at::IntArrayRef, int64_t, c10::string_view,
                               c10::List<std::optional<at::Scalar>>,
                               std::optional<c10::string_view>);

struct Ops {
  std::optional<c10::TypedOperatorHandle<ConvBinaryFn>> conv_add;  // _convolution_pointwise.binary
  std::optional<c10::TypedOperatorHandle<ConvUnaryFn>> conv;        // _convolution_pointwise
  std::optional<c10::OperatorHandle> reorder;                       // _reorder_convolution_weight
  bool bf16 = false, fp16 = false;

  bool supports(at::ScalarType t) const {
    if (!conv_add || !conv || !reorder) return false;
    return t == at::kFloat || (t == at::kBFloat16 && bf16) || (t == at::kHalf && fp16);
  }
  // Read on every call (cheap), so that a test can switch it before building an engine.
  static bool widen_forced() {
    const char* v = std::getenv("PRIORMOTION_ONEDNN_WIDEN");
    return v != nullptr && std::strcmp(v, "1") == 0;
  }
  // The float32 primitive on widened operands serves t (see the header comment).
  // bf16 only: fp16 on a CPU is not one of the runtime's precisions (no kernel of ours is tuned
  // or tested for it there), so it keeps ATen's path as before.
  bool widens(at::ScalarType t) const {
    return t == at::kBFloat16 && supports(at::kFloat) && (!supports(t) || widen_forced());
  }
  // oneDNN runs t natively, or widened: the callers' test for taking oneDNN at all.
  bool serves(at::ScalarType t) const { return supports(t) || widens(t); }
  // The dtype the primitive computes in for activations of dtype t.
  at::ScalarType compute_type(at::ScalarType t) const { return widens(t) ? at::kFloat : t; }
};

inline bool boxed_flag(const char* name) {
  auto op = c10::Dispatcher::singleton().findSchema({name, ""});
  if (!op) return false;
  torch::jit::Stack stack;
  op->callBoxed(&stack);
  return !stack.empty() && stack.back().toBool();
}

inline const Ops& ops() {
  static const Ops o = [] {
    Ops r;
    auto& d = c10::Dispatcher::singleton();
    auto b = d.findSchema({"mkldnn::_convolution_pointwise", "binary"});
    auto u = d.findSchema({"mkldnn::_convolution_pointwise", ""});
    auto w = d.findSchema({"mkldnn::_reorder_convolution_weight", ""});
    if (b && u && w) {
      r.conv_add = b->typed<ConvBinaryFn>();
      r.conv = u->typed<ConvUnaryFn>();
      r.reorder = *w;
      r.bf16 = boxed_flag("mkldnn::_is_mkldnn_bf16_supported");
      r.fp16 = boxed_flag("mkldnn::_is_mkldnn_fp16_supported");
    }
    return r;
  }();
  return o;
}

// `weight` (dense, in the layout the convolution will see) reordered for an input of `input`
// sizes; groups 1. Needs ops().reorder.
inline at::Tensor reorder_weight(const at::Tensor& weight, std::vector<int64_t> padding,
                                 std::vector<int64_t> stride, std::vector<int64_t> dilation,
                                 std::vector<int64_t> input) {
  torch::jit::Stack stack;
  stack.emplace_back(weight);
  stack.emplace_back(std::move(padding));
  stack.emplace_back(std::move(stride));
  stack.emplace_back(std::move(dilation));
  stack.emplace_back(int64_t{1});
  stack.emplace_back(std::move(input));
  ops().reorder->callBoxed(&stack);
  return stack.back().toTensor();
}

using LinearFn = at::Tensor(const at::Tensor&, const at::Tensor&, const std::optional<at::Tensor>&,
                            c10::string_view, c10::List<std::optional<at::Scalar>>,
                            std::optional<c10::string_view>);
using LinearAddFn = at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                               const std::optional<at::Tensor>&, c10::string_view);
using LinearReorderFn = at::Tensor(const at::Tensor&, std::optional<int64_t>);

// The linears' ops, likewise: mkldnn::_linear_pointwise(.binary) and _reorder_linear_weight (the
// PriorMotion engine's prepacked linears; absent on a torch without oneDNN: ok() is false).
struct LinearOps {
  std::optional<c10::TypedOperatorHandle<LinearFn>> unary;
  std::optional<c10::TypedOperatorHandle<LinearAddFn>> binary;
  std::optional<c10::TypedOperatorHandle<LinearReorderFn>> reorder;
  bool ok() const { return unary && binary && reorder; }
};

inline const LinearOps& linear_ops() {
  static const LinearOps o = [] {
    LinearOps r;
    auto& d = c10::Dispatcher::singleton();
    auto u = d.findSchema({"mkldnn::_linear_pointwise", ""});
    auto b = d.findSchema({"mkldnn::_linear_pointwise", "binary"});
    auto w = d.findSchema({"mkldnn::_reorder_linear_weight", ""});
    if (u && b && w) {
      r.unary = u->typed<LinearFn>();
      r.binary = b->typed<LinearAddFn>();
      r.reorder = w->typed<LinearReorderFn>();
    }
    return r;
  }();
  return o;
}

}  // namespace priormotion::onednn
