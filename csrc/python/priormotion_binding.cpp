// SPDX-License-Identifier: Apache-2.0
// priormotion_rt._C.PriorMotionEngine: the C++ engine's PriorMotion (csrc/engine/priormotion_engine.h)
// from a checkpoint file or from (config dict, state dict). The GIL is released while it runs.
#include <torch/extension.h>

#include <map>
#include <memory>
#include <string>

#include "engine/priormotion_engine.h"
#include "python/frame_bindings.h"

namespace {

using priormotion::engine::EngineOptions;
using priormotion::engine::PriorMotionConfig;
using priormotion::engine::PriorMotionEngine;

// A config value (bool, int, float, str, list/tuple of those) as the IValue the unpickler would
// give, so that both constructors parse the config in one place (PriorMotionConfig::from_dict).
c10::IValue config_value(pybind11::handle v, const std::string& key) {
  if (pybind11::isinstance<pybind11::bool_>(v)) return c10::IValue(v.cast<bool>());
  if (pybind11::isinstance<pybind11::int_>(v)) return c10::IValue(v.cast<int64_t>());
  if (pybind11::isinstance<pybind11::float_>(v)) return c10::IValue(v.cast<double>());
  if (pybind11::isinstance<pybind11::str>(v)) return c10::IValue(v.cast<std::string>());
  if (pybind11::isinstance<pybind11::list>(v) || pybind11::isinstance<pybind11::tuple>(v)) {
    c10::impl::GenericList l(c10::AnyType::get());
    for (pybind11::handle e : v) l.push_back(config_value(e, key));
    return c10::IValue(l);
  }
  TORCH_CHECK(false, "config key '", key, "': unsupported value of type ",
              std::string(pybind11::str(pybind11::type::of(v).attr("__name__"))));
}

PriorMotionConfig config_from(const pybind11::dict& d) {
  c10::impl::GenericDict g(c10::StringType::get(), c10::AnyType::get());
  for (auto kv : d) {
    TORCH_CHECK(pybind11::isinstance<pybind11::str>(kv.first), "config keys must be strings");
    const std::string k = kv.first.cast<std::string>();
    g.insert(k, config_value(kv.second, k));
  }
  return PriorMotionConfig::from_dict(g, "config");
}

EngineOptions options(const std::string& precision, const std::string& device, bool cuda_graph,
                      double threshold) {
  EngineOptions o = priormotion::engine::engine_options(precision, device);
  o.cuda_graph = cuda_graph;
  o.threshold = threshold;
  return o;
}

}  // namespace

void bind_priormotion_engine(pybind11::module_& m) {
  auto engine = pybind11::class_<PriorMotionEngine>(
      m, "PriorMotionEngine",
      "The C++ engine's PriorMotion (csrc/engine/priormotion_engine.h), deterministic inference "
      "(Z0 = prior mean), on the CPU or a CUDA device. run(bev) -> refined (increments (B, 20, 2, "
      "H, W), class logits, state logits) in the engine dtype; run_frame(bev) -> (displacement, "
      "keep_mask, increments, class logits, state logits) float32, on CUDA one captured graph "
      "replay per frame. Thread-safe (serialised); the GIL is released while it runs.")
      .def(pybind11::init([](const std::string& path, const std::string& precision,
                             const std::string& device, bool cuda_graph, double threshold) {
             EngineOptions o = options(precision, device, cuda_graph, threshold);
             pybind11::gil_scoped_release nogil;
             return PriorMotionEngine::from_file(path, o);
           }),
           pybind11::arg("checkpoint"), pybind11::arg("precision") = "fp32",
           pybind11::arg("device") = "cpu", pybind11::arg("cuda_graph") = true,
           pybind11::arg("threshold") = 0.2,
           "Load the checkpoint file ckpt.save_priormotion writes, in C++.")
      .def(pybind11::init([](const pybind11::dict& config,
                             const std::map<std::string, at::Tensor>& state_dict,
                             const std::string& precision, const std::string& device,
                             bool cuda_graph, double threshold) {
             const PriorMotionConfig cfg = config_from(config);
             EngineOptions o = options(precision, device, cuda_graph, threshold);
             pybind11::gil_scoped_release nogil;
             return std::make_unique<PriorMotionEngine>(cfg, state_dict, o);
           }),
           pybind11::arg("config"), pybind11::arg("state_dict"), pybind11::arg("precision") = "fp32",
           pybind11::arg("device") = "cpu", pybind11::arg("cuda_graph") = true,
           pybind11::arg("threshold") = 0.2,
           "From PriorMotionConfig.to_dict() and the model's state dict.")
      .def("run", &PriorMotionEngine::run, pybind11::arg("bev"),
           pybind11::call_guard<pybind11::gil_scoped_release>())
      .def("report", &PriorMotionEngine::report,
           pybind11::call_guard<pybind11::gil_scoped_release>())
      .def_property_readonly("grid_multiple",
                             [](const PriorMotionEngine& e) { return e.config().grid_multiple(); })
      .def_property_readonly("device", [](const PriorMotionEngine& e) { return e.device().str(); })
      .def_property_readonly("dtype", [](const PriorMotionEngine& e) {
        return std::string(c10::toString(e.dtype()));
      });
  priormotion::python::def_frame_entries<PriorMotionEngine>(engine);
}
