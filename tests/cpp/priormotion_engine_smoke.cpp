// SPDX-License-Identifier: Apache-2.0
// The PriorMotion engine without Python: load a priormotion-rt checkpoint file (argv[1], what
// ckpt.save_priormotion writes) with libtorch's unpickler, run one random occupancy grid through
// run_frame on the CPU in float32 and bfloat16, check shapes, dtypes, finiteness and that a second
// run is identical. Exit 77 (ctest: skipped) when no checkpoint is given.
#include <ATen/ATen.h>

#include <fstream>
#include <iostream>

#include "engine/priormotion_engine.h"

int main(int argc, char** argv) {
  if (argc < 2 || !std::ifstream(argv[1]).good()) {
    std::cout << "priormotion_engine_smoke: no checkpoint file given; skipped\n";
    return 77;
  }
  using priormotion::engine::EngineOptions;
  using priormotion::engine::PriorMotionEngine;
  for (at::ScalarType dtype : {at::kFloat, at::kBFloat16}) {
    EngineOptions o;
    o.dtype = dtype;
    auto engine = PriorMotionEngine::from_file(argv[1], o);
    at::manual_seed(0);
    const at::Tensor bev = at::rand({1, 5, 64, 32, 13}) < 0.05;
    const auto f = engine->run_frame(bev);
    if (f.displacement.sizes() != at::IntArrayRef({1, 20, 2, 64, 32}) ||
        f.keep_mask.sizes() != at::IntArrayRef({1, 64, 32}) ||
        f.class_logits.sizes() != at::IntArrayRef({1, 5, 64, 32}) ||
        f.state_logits.sizes() != at::IntArrayRef({1, 2, 64, 32}) ||
        f.increments.scalar_type() != at::kFloat || f.keep_mask.scalar_type() != at::kBool) {
      std::cerr << "priormotion_engine_smoke: unexpected outputs " << f.displacement.sizes() << " "
                << f.keep_mask.sizes() << " " << f.class_logits.sizes() << "\n";
      return 1;
    }
    if (!at::isfinite(f.increments).all().item<bool>() ||
        !at::isfinite(f.class_logits).all().item<bool>() ||
        !at::isfinite(f.state_logits).all().item<bool>()) {
      std::cerr << "priormotion_engine_smoke: non-finite outputs\n";
      return 1;
    }
    auto [inc, cls, state] = engine->run(bev);
    if (inc.scalar_type() != dtype || !at::equal(inc.to(at::kFloat), f.increments)) {
      std::cerr << "priormotion_engine_smoke: run and run_frame differ\n";
      return 1;
    }
    std::cout << "priormotion_engine_smoke " << dtype << ": ok, |increments| max "
              << f.increments.abs().max().item<float>() << "\n";
  }
  return 0;
}
