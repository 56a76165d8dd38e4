// SPDX-License-Identifier: Apache-2.0
// conv3x3_fused: schema, C++ entry and the composite. Kernels: cpu/ (the composite), cuda/ (an
// implicit GEMM on tensor cores, fp16/bf16).
// act(conv3x3(x, weight, padding 1) + bias + add), rounded once: the STPN decoder's and DSpG's
// 3x3 convolutions with their epilogue. cuDNN runs several of them (MotionNet's conv7_2, conv8_1,
// conv8_2, DSpG's 192-channel bodies at 64 x 64) as sm80 kernels at 2-6x their tensor time on an
// H100 (bench/results/nvidia-h100-80gb-hbm3.md, sessions 8 and 19).
#include <ATen/TensorOperators.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/relu.h>
#include <torch/library.h>

#include "common/exact_conv.h"
#include "ops/conv3x3_fused/conv3x3_fused.h"
#include "ops/ops.h"

namespace priormotion {
namespace conv3x3_fused_detail {

at::Tensor composite(const at::Tensor& x, const at::Tensor& weight,
                     const std::optional<at::Tensor>& bias, const std::optional<at::Tensor>& add,
                     bool relu) {
  constexpr auto kCL = at::MemoryFormat::ChannelsLast;
  if (x.size(2) == 0 || x.size(3) == 0)  // no pixels: ATen's convolution refuses a 0-sized map
    return at::empty({x.size(0), weight.size(0), x.size(2), x.size(3)}, x.options().memory_format(kCL));
  at::Tensor y = exact_conv2d(x.to(at::kFloat).contiguous(kCL), weight.to(at::kFloat), std::nullopt, 1);
  if (bias.has_value()) y = y + bias->to(at::kFloat).view({1, -1, 1, 1});
  if (add.has_value()) y = y + add->to(at::kFloat);
  if (relu) y = at::relu(y);
  return y.to(x.scalar_type()).contiguous(kCL);
}

}  // namespace conv3x3_fused_detail

namespace ops {

at::Tensor conv3x3_fused(const at::Tensor& x, const at::Tensor& weight,
                         const std::optional<at::Tensor>& bias, const std::optional<at::Tensor>& add,
                         bool relu) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::conv3x3_fused", "")
                       .typed<decltype(conv3x3_fused)>();
  return op.call(x, weight, bias, add, relu);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def("conv3x3_fused(Tensor x, Tensor weight, Tensor? bias=None, Tensor? add=None, bool relu=False) "
        "-> Tensor");
}

}  // namespace ops
}  // namespace priormotion
