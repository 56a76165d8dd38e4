// SPDX-License-Identifier: Apache-2.0
// The C++ engine without Python: load a MotionNet checkpoint file (argv[1]) with libtorch's
// unpickler, run one random occupancy grid through the frozen CPU plan, check shapes, finiteness
// and that a second run is identical. Exit 77 (ctest: skipped) when no checkpoint is given.
#include <ATen/ATen.h>

#include <cstdio>
#include <fstream>
#include <iostream>

#include "engine/motionnet_engine.h"

int main(int argc, char** argv) {
  if (argc < 2 || !std::ifstream(argv[1]).good()) {
    std::cout << "engine_smoke: no checkpoint file given; skipped\n";
    return 77;
  }
  using priormotion::engine::MotionNetEngine;
  for (at::ScalarType dtype : {at::kFloat, at::kBFloat16}) {
    auto engine = MotionNetEngine::from_file(argv[1], dtype);
    at::manual_seed(0);
    at::Tensor bev = at::rand({1, 5, 32, 48, 13}) < 0.05;
    auto [inc, cls, state] = engine->run(bev);
    if (inc.sizes() != at::IntArrayRef({1, 20, 2, 32, 48}) ||
        cls.sizes() != at::IntArrayRef({1, 5, 32, 48}) ||
        state.sizes() != at::IntArrayRef({1, 2, 32, 48}) || inc.scalar_type() != dtype) {
      std::cerr << "engine_smoke: unexpected outputs " << inc.sizes() << " " << cls.sizes() << " "
                << state.sizes() << "\n";
      return 1;
    }
    if (!at::isfinite(inc).all().item<bool>() || !at::isfinite(cls).all().item<bool>()) {
      std::cerr << "engine_smoke: non-finite outputs\n";
      return 1;
    }
    auto again = engine->run(bev);
    if (!at::equal(std::get<0>(again), inc)) {
      std::cerr << "engine_smoke: a second run differs\n";
      return 1;
    }
    std::cout << "engine_smoke " << dtype << ": ok, |increments| max "
              << inc.abs().max().item<float>() << "\n";
  }
  return 0;
}
