// SPDX-License-Identifier: Apache-2.0
// lstm_final_state: schema and C++ entry. Kernels: cpu/lstm_final_state_kernel.cpp, cuda/.
// One nn.LSTM layer (gates i, f, g, o; zero initial state) over T steps, float32, returning only
// the last (h, c): PriorMotion's instance encoder runs it over the 64 instances' 20-step
// trajectories (N = 64 x B, T = 20, I = 15, H = 64). Step by step through cuBLAS that is 40 small
// GEMMs and 20 gate kernels (~0.14 ms of the H200 profile); the CUDA kernel runs all steps in one
// launch with each gate row's recurrent weights in registers.
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include "ops/ops.h"

namespace priormotion::ops {

std::tuple<at::Tensor, at::Tensor> lstm_final_state(const at::Tensor& x, const at::Tensor& w_ih,
                                                    const at::Tensor& w_hh, const at::Tensor& b_ih,
                                                    const at::Tensor& b_hh) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("priormotion::lstm_final_state", "")
                       .typed<decltype(lstm_final_state)>();
  return op.call(x, w_ih, w_hh, b_ih, b_hh);
}

TORCH_LIBRARY_FRAGMENT(priormotion, m) {
  m.def("lstm_final_state(Tensor x, Tensor w_ih, Tensor w_hh, Tensor b_ih, Tensor b_hh) -> "
        "(Tensor, Tensor)");
}

}  // namespace priormotion::ops
