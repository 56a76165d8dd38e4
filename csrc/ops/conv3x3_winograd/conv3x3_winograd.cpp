// SPDX-License-Identifier: Apache-2.0
// conv3x3_winograd: schemas, C++ entries, argument checks and the CUDA registration. Kernels:
// cpu/ (Winograd F(4x4, 3x3) in float32). On CUDA the op convolves directly (the composite: cuDNN
// with TF32 off, then the epilogue): tensor cores make multiplies cheap there, and the engines run
// cuDNN's fused convolutions or conv3x3_fused instead.
//
// conv3x3_winograd(x, weight, bias, add, relu, weight_t): conv3x3_fused's function,
// act(conv3x3(x, weight, padding 1) + bias + add), channels-last in x's dtype. weight_t =
// conv3x3_winograd_weight(weight) (36, C_in, C_out) float32 skips the per-call transform.
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include "common/check.h"
#include "common/winograd_f32.h"
#include "ops/conv3x3_fused/conv3x3_fused.h"
#include "ops/conv3x3_winograd/conv3x3_winograd.h"
#include "ops/ops.h"

namespace priormotion {
namespace conv3x3_winograd_detail {

void check_inputs(const at::Tensor& x, const at::Tensor& weight, const std::optional<at::Tensor>& bias,
                  const std::optional<at::Tensor>& add, const std::optional<at::Tensor>& weight_t) {
  conv3x3_fused_detail::check_inputs(x, weight, bias, add);
  if (!weight_t.has_value()) return;
  const int64_t cin = weight.size(1), cout = weight.size(0);
  const at::Tensor& u = *weight_t;
  TORCH_CHECK(u.dim() == 3 && u.size(0) == winograd::F4::kF && u.size(1) == cin &&
                  u.size(2) == cout && u.scalar_type() == at::kFloat && u.device() == x.device(),
              "weight_t must be conv3x3_winograd_weight(weight): a float32 (36, C_in, C_out) = (36, ",
              cin, ", ", cout, ") tensor on x's device, got ", describe(u));
  if (!u.device().is_cpu() || cin == 0 || cout == 0) return;
  // A few filters transformed again, bit for bit: catches another layer's transform (or another
  // checkpoint's) at a cost of microseconds, where a full comparison would cost the transform.
  const int64_t pairs[4][2] = {{0, 0}, {cin - 1, cout - 1}, {cin / 2, cout / 3}, {cin / 3, cout / 2}};
  for (const auto& kn : pairs) {
    const at::Tensor g = weight.select(0, kn[1]).select(0, kn[0]).to(at::kDouble).contiguous();
    float want[winograd::F4::kF];
    const bool finite = winograd::transform_filter<winograd::F4>(g.const_data_ptr<double>(), want, 1);
    const at::Tensor got = u.select(1, kn[0]).select(1, kn[1]).contiguous();
    bool same = finite;
    for (int f = 0; f < winograd::F4::kF && same; ++f) same = got.const_data_ptr<float>()[f] == want[f];
    TORCH_CHECK(same, "weight_t is not conv3x3_winograd_weight(weight): the transform of filter (",
                kn[1], ", ", kn[0], ") differs (another layer's, or a stale transform?)");
  }
}

namespace {

// CUDA: the direct composite; weight_t checked (shape, dtype, device) and otherwise unused.
at::Tensor conv3x3_winograd_cuda(const at::Tensor& x, const at::Tensor& weight,
                                 const std::optional<at::Tensor>& bias,
                                 const std::optional<at::Tensor>& add, bool relu,
                                 const std::optional<at::Tensor>& weight_t) {
  check_inputs(x, weight, bias, add, weight_t);
  return conv3x3_fused_detail::composite(x, weight, bias, add, relu);
}

at::Tensor conv3x3_winograd_weight_cuda(const at::Tensor& weight) {
  return ops::conv3x3_winograd_weight(weight.cpu()).to(weight.device());
}

}  // namespace
}  // namespace conv3x3_winograd_detail

namespace ops {

at::Tensor conv3x3_winograd(const at::Tensor& x, const at::Tensor& weight,
                            const std::optional<at::Tensor>& bias,
                            const std::optional<at::Tensor>& add, bool relu,
                            const std::optional<at::Tensor>& weight_t) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::conv3x3_winograd", "")
                       .typed<decltype(conv3x3_winograd)>();
  return op.call(x, weight, bias, add, relu, weight_t);
}

at::Tensor conv3x3_winograd_weight(const at::Tensor& weight) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::conv3x3_winograd_weight", "")
                       .typed<decltype(conv3x3_winograd_weight)>();
  return op.call(weight);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def("conv3x3_winograd(Tensor x, Tensor weight, Tensor? bias=None, Tensor? add=None, "
        "bool relu=False, Tensor? weight_t=None) -> Tensor");
  m.def("conv3x3_winograd_weight(Tensor weight) -> Tensor");
}

}  // namespace ops

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) {
  m.impl("conv3x3_winograd", &conv3x3_winograd_detail::conv3x3_winograd_cuda);
  m.impl("conv3x3_winograd_weight", &conv3x3_winograd_detail::conv3x3_winograd_weight_cuda);
}

}  // namespace priormotion
