// SPDX-License-Identifier: Apache-2.0
#pragma once

#include "common/check.h"

namespace priormotion::motion_postprocess_detail {

// One check for every backend. increments (B, T, 2, H, W), class_logits (B, C, H, W),
// state_logits (B, 2, H, W): one device, one float dtype, any strides.
inline void check_inputs(const at::Tensor& inc, const at::Tensor& cls, const at::Tensor& state,
                         double threshold) {
  TORCH_CHECK(inc.dim() == 5 && inc.size(2) == 2 && inc.size(1) >= 1,
              "increments must be (B, T, 2, H, W) with T >= 1, got ", describe(inc));
  TORCH_CHECK(is_float_type(inc.scalar_type()) || inc.scalar_type() == at::kDouble,
              "increments must be float64, float32, float16 or bfloat16, got ", describe(inc));
  const auto B = inc.size(0), H = inc.size(3), W = inc.size(4);
  TORCH_CHECK(cls.dim() == 4 && cls.size(0) == B && cls.size(1) >= 2 && cls.size(2) == H &&
                  cls.size(3) == W,
              "class_logits must be (B, C>=2, H, W) = (", B, ", C, ", H, ", ", W, "), got ",
              describe(cls));
  TORCH_CHECK(state.dim() == 4 && state.size(0) == B && state.size(1) == 2 && state.size(2) == H &&
                  state.size(3) == W,
              "state_logits must be (B, 2, H, W) = (", B, ", 2, ", H, ", ", W, "), got ",
              describe(state));
  TORCH_CHECK(cls.scalar_type() == inc.scalar_type() && state.scalar_type() == inc.scalar_type(),
              "increments, class_logits and state_logits must share one dtype, got ",
              inc.scalar_type(), ", ", cls.scalar_type(), ", ", state.scalar_type());
  TORCH_CHECK(cls.device() == inc.device() && state.device() == inc.device(),
              "increments, class_logits and state_logits must be on one device, got ", inc.device(),
              ", ", cls.device(), ", ", state.device());
  TORCH_CHECK(std::isfinite(threshold) && threshold >= 0, "threshold must be finite and >= 0, got ",
              threshold);
}

// The shapes and element strides every kernel of motion_postprocess (and motion_outputs) reads:
// increments (B, T, 2, H, W), class logits (B, C, H, W), state logits (B, 2, H, W). Plain data, so
// CUDA kernels take it by value.
struct Params {
  int64_t B, T, H, W, C;
  int64_t inc_s[5], cls_s[4], st_s[4];
  double threshold;
};

inline Params params_of(const at::Tensor& inc, const at::Tensor& cls, const at::Tensor& state,
                        double threshold) {
  Params p{inc.size(0), inc.size(1), inc.size(3), inc.size(4), cls.size(1), {}, {}, {}, threshold};
  for (int i = 0; i < 5; ++i) p.inc_s[i] = inc.stride(i);
  for (int i = 0; i < 4; ++i) p.cls_s[i] = cls.stride(i), p.st_s[i] = state.stride(i);
  return p;
}

}  // namespace priormotion::motion_postprocess_detail
