// SPDX-License-Identifier: Apache-2.0
// CPU kernel of lstm_final_state: ATen's one-layer LSTM from the zero state, keeping (h_T, c_T).
#include <ATen/core/Tensor.h>
#include <ATen/ops/lstm.h>
#include <ATen/ops/zeros.h>
#include <ATen/ops/zeros_like.h>
#include <torch/library.h>

#include "ops/lstm_final_state/lstm_final_state.h"

namespace priormotion {
namespace {

std::tuple<at::Tensor, at::Tensor> lstm_final_state_cpu(const at::Tensor& x,
                                                        const at::Tensor& w_ih,
                                                        const at::Tensor& w_hh,
                                                        const at::Tensor& b_ih,
                                                        const at::Tensor& b_hh) {
  const int64_t H = lstm_final_state_detail::check_inputs(x, w_ih, w_hh, b_ih, b_hh);
  TORCH_CHECK(x.device().is_cpu(), "x must be a CPU tensor here, got ", describe(x));
  const int64_t n = x.size(0), t = x.size(1);
  if (n == 0 || t == 0) {
    at::Tensor h = at::zeros({n, H}, x.options());
    return {h, at::zeros_like(h)};
  }
  // ATen's LSTM layer (oneDNN's where available): nn.LSTM itself, and 2.3x faster here than the
  // step loop of one addmm + gate math a step at PriorMotion's size (bench lstm_final_state).
  const at::Tensor h0 = at::zeros({1, n, H}, x.options());
  auto out = at::lstm(x.contiguous(), {h0, h0}, {w_ih, w_hh, b_ih, b_hh}, /*has_biases=*/true,
                      /*num_layers=*/1, /*dropout=*/0.0, /*train=*/false, /*bidirectional=*/false,
                      /*batch_first=*/true);
  return {std::get<1>(out).select(0, 0).contiguous(), std::get<2>(out).select(0, 0).contiguous()};
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("lstm_final_state", &lstm_final_state_cpu); }

}  // namespace priormotion
