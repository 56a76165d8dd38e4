// SPDX-License-Identifier: Apache-2.0
// lstm_final_state: argument checks shared by every backend. Messages name the argument.
#pragma once

#include <utility>

#include "common/check.h"

namespace priormotion::lstm_final_state_detail {

// x (N, T, I) float32; w_ih (4H, I), w_hh (4H, H), b_ih and b_hh (4H,) float32, all on x's device.
// Returns H.
inline int64_t check_inputs(const at::Tensor& x, const at::Tensor& w_ih, const at::Tensor& w_hh,
                            const at::Tensor& b_ih, const at::Tensor& b_hh) {
  TORCH_CHECK(x.dim() == 3, "x must be (N, T, I), got ", describe(x));
  TORCH_CHECK(w_hh.dim() == 2 && w_hh.size(0) >= 4 && w_hh.size(0) == 4 * w_hh.size(1),
              "w_hh must be (4H, H) with H >= 1, got ", describe(w_hh));
  const int64_t H = w_hh.size(1), I = x.size(2);
  TORCH_CHECK(w_ih.dim() == 2 && w_ih.size(0) == 4 * H && w_ih.size(1) == I,
              "w_ih must be (4H, I) = (", 4 * H, ", ", I, "), got ", describe(w_ih));
  for (auto [name, t] : {std::pair<const char*, const at::Tensor*>{"b_ih", &b_ih},
                         {"b_hh", &b_hh}}) {
    TORCH_CHECK(t->dim() == 1 && t->size(0) == 4 * H, name, " must be (4H,) = (", 4 * H, ",), got ",
                describe(*t));
  }
  for (auto [name, t] : {std::pair<const char*, const at::Tensor*>{"x", &x}, {"w_ih", &w_ih},
                         {"w_hh", &w_hh}, {"b_ih", &b_ih}, {"b_hh", &b_hh}}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device() == x.device(), name,
                " must be float32 on x's device (", x.device(), "), got ", describe(*t));
  }
  return H;
}

}  // namespace priormotion::lstm_final_state_detail
