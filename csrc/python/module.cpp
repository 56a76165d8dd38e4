// SPDX-License-Identifier: Apache-2.0
// The pybind11 module priormotion_rt._C. Importing it also loads the op registrations
// (TORCH_LIBRARY_FRAGMENT / TORCH_LIBRARY_IMPL in csrc/ops), which live in the same shared object.
#include <torch/extension.h>

#include <map>
#include <memory>
#include <optional>
#include <string>

#if defined(__x86_64__)
#include "common/avx2_vec.h"
#include "common/avx512_load.h"
#endif
#include "engine/host_malloc.h"
#include "engine/motionnet_engine.h"
#include "ops/conv3x3_winograd/conv3x3_winograd.h"
#include "python/frame_bindings.h"

void bind_priormotion_engine(pybind11::module_& m);  // priormotion_binding.cpp
void bind_engine_passes(pybind11::module_& m);       // engine_pass_bindings.cpp (test hooks)

namespace {

std::string cpu_isa_compiled() {
#if defined(__AVX512F__)
  return "avx512";
#elif defined(__AVX2__)
  return "avx2";
#elif defined(__aarch64__)
  return "aarch64";
#else
  return "baseline";
#endif
}

// The vector width the CPU kernels take at run time (their own supported() checks: the CPU's flags
// and ATen's CPU capability), which ATEN_CPU_CAPABILITY can narrow.
std::string cpu_kernels_isa() {
#if defined(__x86_64__)
  if (priormotion::avx512::supported()) return "avx512";
  if (priormotion::avx2::supported()) return "avx2";
#endif
  return "portable";
}

pybind11::dict build_info() {
  pybind11::dict d;
  d["with_cuda"] = static_cast<bool>(PRIORMOTION_WITH_CUDA);
  d["torch_version_built"] = std::string(TORCH_VERSION);
  d["compiler"] = std::string(__VERSION__);
  d["cpu_isa_compiled"] = cpu_isa_compiled();
  d["cpu_kernels_isa"] = cpu_kernels_isa();
  d["openmp"] =
#if defined(_OPENMP)
      true;
#else
      false;
#endif
  return d;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "PriorMotion-RT native core: build information (ops register via torch.library)";
  m.def("build_info", &build_info, "How this extension was built: CUDA, compiler, ISA, OpenMP.");
  m.def("retain_host_memory", &priormotion::engine::retain_host_memory,
        "glibc malloc keeps freed blocks in the process (no page faults a CPU frame); "
        "process-wide, idempotent; False where not glibc. See engine/host_malloc.h.");
  m.def("host_malloc_state", &priormotion::engine::host_malloc_state,
        "'retain (...)' once retain_host_memory() applied its settings, else 'system (...)'.");

  m.def("conv3x3_winograd_route", &priormotion::conv3x3_winograd_detail::engine_route,
        pybind11::arg("dtype"), pybind11::arg("cin"), pybind11::arg("cout"),
        "Whether the CPU plans run a 3x3 stride-1 convolution of this dtype and channels as "
        "conv3x3_winograd ($PRIORMOTION_CONV3X3_WINOGRAD; the C++ engines' rule).");

  using priormotion::engine::EngineOptions;
  using priormotion::engine::MotionNetEngine;
  auto options = [](const std::string& precision, const std::string& device,
                    std::optional<bool> phase_decoder, bool cuda_graph, double threshold) {
    EngineOptions o = priormotion::engine::engine_options(precision, device);
    o.phase_decoder = phase_decoder;
    o.cuda_graph = cuda_graph;
    o.threshold = threshold;
    return o;
  };
  auto engine = pybind11::class_<MotionNetEngine>(
      m, "MotionNetEngine",
      "The C++ engine's frozen MotionNet plan (csrc/engine/motionnet_engine.h) on the CPU or a CUDA "
      "device. run(bev) -> (increments (B, 20, 2, H, W), class logits, state logits); "
      "run_frame(bev) -> (displacement, keep_mask, increments, class logits, state logits), on CUDA "
      "one captured graph replay per frame. Thread-safe (serialised); the GIL is released while it "
      "runs.")
      .def(pybind11::init([options](const std::string& path, const std::string& precision,
                                    const std::string& device, std::optional<bool> phase_decoder,
                                    bool cuda_graph, double threshold) {
             return MotionNetEngine::from_file(
                 path, options(precision, device, phase_decoder, cuda_graph, threshold));
           }),
           pybind11::arg("checkpoint"), pybind11::arg("precision") = "fp32",
           pybind11::arg("device") = "cpu", pybind11::arg("phase_decoder") = std::nullopt,
           pybind11::arg("cuda_graph") = true, pybind11::arg("threshold") = 0.2,
           "Load a MotionNet checkpoint file (official training dict or state dict) in C++.")
      .def(pybind11::init([options](const std::map<std::string, at::Tensor>& state_dict,
                                    const std::string& precision, const std::string& device,
                                    std::optional<bool> phase_decoder, bool cuda_graph,
                                    double threshold) {
             return std::make_unique<MotionNetEngine>(
                 state_dict, options(precision, device, phase_decoder, cuda_graph, threshold));
           }),
           pybind11::arg("state_dict"), pybind11::arg("precision") = "fp32",
           pybind11::arg("device") = "cpu", pybind11::arg("phase_decoder") = std::nullopt,
           pybind11::arg("cuda_graph") = true, pybind11::arg("threshold") = 0.2)
      .def("run", &MotionNetEngine::run, pybind11::arg("bev"),
           pybind11::call_guard<pybind11::gil_scoped_release>())
      .def("features", &MotionNetEngine::features, pybind11::arg("bev"),
           pybind11::call_guard<pybind11::gil_scoped_release>())
      .def("run_with_features", &MotionNetEngine::run_with_features, pybind11::arg("bev"),
           pybind11::call_guard<pybind11::gil_scoped_release>())
      .def("report", &MotionNetEngine::report,
           pybind11::call_guard<pybind11::gil_scoped_release>())
      .def_property_readonly("device", [](const MotionNetEngine& e) { return e.device().str(); })
      .def_property_readonly("dtype", [](const MotionNetEngine& e) {
        return std::string(c10::toString(e.dtype()));
      });
  priormotion::python::def_frame_entries<MotionNetEngine>(engine);
  bind_priormotion_engine(m);
  bind_engine_passes(m);
}
