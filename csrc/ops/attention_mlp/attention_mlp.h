// SPDX-License-Identifier: Apache-2.0
// attention_mlp: argument checks, the composite (what every backend runs where no fused kernel
// applies, and the semantics the fused kernel reproduces) and which shapes the CUDA kernel takes.
// Messages name the argument.
#pragma once

#include <ATen/core/Tensor.h>

#include <cmath>
#include <initializer_list>
#include <tuple>

#include "common/check.h"

namespace priormotion::attention_mlp_detail {

// The fused CUDA kernel's shapes: fp16/bf16, C = 64 (PriorMotion's pattern channels), H a multiple
// of 64 up to 256 (TSA 128, Swin 256). The engine asks this before routing a block to the op.
constexpr int64_t kC = 64;
constexpr int64_t kMaxHidden = 256;
inline bool kernel_applies(at::ScalarType dtype, int64_t C, int64_t H) {
  return (dtype == at::kHalf || dtype == at::kBFloat16) && C == kC && H % 64 == 0 && H >= 64 &&
         H <= kMaxHidden;
}

// x (N, C) float32/bfloat16/float16; attn as x; proj_weight (C, C), proj_bias (C,), norm_weight,
// norm_bias (C,), fc1_weight (H, C), fc1_bias (H,), fc2_weight (C, H), fc2_bias (C,), each in x's
// dtype on x's device; eps finite >= 0. Returns H.
inline int64_t check_inputs(const at::Tensor& x, const at::Tensor& attn, const at::Tensor& proj_weight,
                            const at::Tensor& proj_bias, const at::Tensor& norm_weight,
                            const at::Tensor& norm_bias, const at::Tensor& fc1_weight,
                            const at::Tensor& fc1_bias, const at::Tensor& fc2_weight,
                            const at::Tensor& fc2_bias, double eps) {
  TORCH_CHECK(x.dim() == 2 && x.size(1) >= 1, "x must be (N, C) with C >= 1, got ", describe(x));
  TORCH_CHECK(is_float_type(x.scalar_type()), "x must be float32, bfloat16 or float16, got ",
              describe(x));
  TORCH_CHECK(attn.sizes() == x.sizes() && attn.scalar_type() == x.scalar_type() &&
                  attn.device() == x.device(),
              "attn must have x's shape ", x.sizes(), ", dtype ", x.scalar_type(), " and device ",
              x.device(), ", got ", describe(attn));
  const int64_t C = x.size(1);
  TORCH_CHECK(fc1_weight.dim() == 2 && fc1_weight.size(1) == C && fc1_weight.size(0) >= 1,
              "fc1_weight must be (H, C) = (H, ", C, ") with H >= 1, got ", describe(fc1_weight));
  const int64_t H = fc1_weight.size(0);
  struct Arg {
    const char* name;
    const at::Tensor* t;
    std::initializer_list<int64_t> shape;
    const char* form;
  };
  for (const Arg& a : {Arg{"proj_weight", &proj_weight, {C, C}, "(C, C)"},
                       Arg{"proj_bias", &proj_bias, {C}, "(C,)"},
                       Arg{"norm_weight", &norm_weight, {C}, "(C,)"},
                       Arg{"norm_bias", &norm_bias, {C}, "(C,)"},
                       Arg{"fc1_weight", &fc1_weight, {H, C}, "(H, C)"},
                       Arg{"fc1_bias", &fc1_bias, {H}, "(H,)"},
                       Arg{"fc2_weight", &fc2_weight, {C, H}, "(C, H)"},
                       Arg{"fc2_bias", &fc2_bias, {C}, "(C,)"}}) {
    TORCH_CHECK(a.t->sizes() == at::IntArrayRef(a.shape), a.name, " must be ", a.form, " = ",
                at::IntArrayRef(a.shape), ", got ", describe(*a.t));
    TORCH_CHECK(a.t->scalar_type() == x.scalar_type() && a.t->device() == x.device(), a.name,
                " must be in x's dtype (", x.scalar_type(), ") on x's device (", x.device(),
                "), got ", describe(*a.t));
  }
  TORCH_CHECK(std::isfinite(eps) && eps >= 0, "eps must be finite and >= 0, got ", eps);
  return H;
}

// The composite, op by op as ops/attention_mlp.py: attention_mlp_reference (each step rounded to
// x's dtype; the LayerNorm in float32, rounded once). attention_mlp.cpp.
at::Tensor composite(const at::Tensor& x, const at::Tensor& attn, const at::Tensor& proj_weight,
                     const at::Tensor& proj_bias, const at::Tensor& norm_weight,
                     const at::Tensor& norm_bias, const at::Tensor& fc1_weight,
                     const at::Tensor& fc1_bias, const at::Tensor& fc2_weight,
                     const at::Tensor& fc2_bias, double eps);

}  // namespace priormotion::attention_mlp_detail
