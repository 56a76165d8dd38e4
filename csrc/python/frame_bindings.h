// SPDX-License-Identifier: Apache-2.0
// The frame entries both engines bind the same way: run_frame (a grid), voxelize and run_points
// (raw points, engine/point_staging.h). The frame runs on the caller's current stream
// (torch.cuda.stream(...) in Python); the GIL is released while it runs.
#pragma once

#include <torch/extension.h>

#include <optional>
#include <tuple>
#include <vector>

#include "engine/motionnet_engine.h"

namespace priormotion::python {

inline auto frame_tuple(const engine::Frame& f) {
  return std::make_tuple(f.displacement, f.keep_mask, f.increments, f.class_logits, f.state_logits);
}

template <class Engine, class PyClass>
void def_frame_entries(PyClass& c) {
  using Samples = std::vector<engine::Sweeps>;
  c.def(
       "run_frame",
       [](Engine& e, const at::Tensor& bev, bool copy_outputs) {
         return frame_tuple(e.run_frame(bev, std::nullopt, copy_outputs));
       },
       pybind11::arg("bev"), pybind11::arg("copy_outputs") = true,
       pybind11::call_guard<pybind11::gil_scoped_release>(),
       "bev -> (displacement, keep_mask, increments, class logits, state logits), float32")
      .def(
          "voxelize",
          [](Engine& e, const Samples& samples, const std::optional<at::Tensor>& transforms) {
            return e.voxelize(samples, transforms);
          },
          pybind11::arg("samples"), pybind11::arg("transforms") = std::nullopt,
          pybind11::call_guard<pybind11::gil_scoped_release>(),
          "B lists of 5 (N, >=3) float32 point tensors (CPU or the engine's device) [, (B, 5, 4, "
          "4) poses] -> the (B, 5, 256, 256, 13) uint8 grid on the engine's device")
      .def(
          "run_points",
          [](Engine& e, const Samples& samples, const std::optional<at::Tensor>& transforms,
             bool copy_outputs) {
            return frame_tuple(e.run_points(samples, transforms, std::nullopt, copy_outputs));
          },
          pybind11::arg("samples"), pybind11::arg("transforms") = std::nullopt,
          pybind11::arg("copy_outputs") = true,
          pybind11::call_guard<pybind11::gil_scoped_release>(),
          "voxelize + run_frame in one call: raw points -> (displacement, keep_mask, increments, "
          "class logits, state logits)");
}

}  // namespace priormotion::python
