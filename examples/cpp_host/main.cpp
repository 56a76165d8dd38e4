// SPDX-License-Identifier: Apache-2.0
// A C++ host: raw LiDAR sweeps -> MotionNet or PriorMotion predictions with the PriorMotion-RT
// engines, no Python.
//
//   cpp_host <checkpoint.pth> <out.pt> <sweep0> ... <sweep4> [fp32|bf16|fp16|tf32] [cpu|cuda]
//
// The checkpoint is an official MotionNet file (or a MotionNet state dict) or a PriorMotion file of
// this project (`priormotion-rt init-priormotion`); engine::checkpoint_kind tells them apart.
// Sweeps are nuScenes .pcd.bin files (float32 x 5 per point: x, y, z, intensity, ring), oldest
// first, already in the current frame. One engine call per frame, run_points: the sweeps are
// voxelized (voxel_scatter, MotionNet's binning; on CUDA the host points packed into one pinned
// copy and binned on the device), then the model + motion_postprocess (on CUDA one CUDA-graph
// replay). out.pt holds a tuple (torch.load(path, weights_only=True)):
// (displacement, keep_mask, increments, class_logits, state_logits), float32 but the bool mask.
// A tuple, not a dict: libtorch tags a typed dict with a global that weights_only loading refuses.
#include <ATen/ATen.h>
#include <c10/util/Exception.h>
#include <torch/csrc/jit/serialization/pickle.h>

#include <chrono>
#include <fstream>
#include <iostream>
#include <string>
#include <vector>

#include "engine/host_malloc.h"
#include "engine/motionnet_engine.h"
#include "engine/priormotion_engine.h"

namespace {

at::Tensor read_pcd_bin(const std::string& path) {
  std::ifstream f(path, std::ios::binary | std::ios::ate);
  TORCH_CHECK(f.good(), path, ": cannot open the sweep file");
  const std::streamsize bytes = f.tellg();
  TORCH_CHECK(bytes % (5 * sizeof(float)) == 0, path, ": ", bytes,
              " bytes is not a whole number of nuScenes points (float32 x 5)");
  at::Tensor pts = at::empty({bytes / static_cast<std::streamsize>(5 * sizeof(float)), 5}, at::kFloat);
  f.seekg(0);
  f.read(reinterpret_cast<char*>(pts.data_ptr<float>()), bytes);
  return pts;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 8) {
    std::cerr << "usage: cpp_host <checkpoint.pth> <out.pt> <sweep0> ... <sweep4> "
                 "[fp32|bf16|fp16|tf32] [cpu|cuda]\n";
    return 2;
  }
  namespace eng = priormotion::engine;
  try {
    const std::string precision = argc > 8 ? argv[8] : "fp32";
    const std::string device = argc > 9 ? argv[9] : "cpu";
    const eng::EngineOptions options = eng::engine_options(precision, device);
    // A host running CPU frames keeps freed blocks in the process (engine/host_malloc.h: no page
    // faults a frame); a process-wide setting, so the host's choice, not the engine's.
    if (options.device.is_cpu()) eng::retain_host_memory();
    const std::string kind = eng::checkpoint_kind(argv[1]);
    std::unique_ptr<eng::MotionNetEngine> motionnet;
    std::unique_ptr<eng::PriorMotionEngine> priormotion;
    if (kind == "priormotion") priormotion = eng::PriorMotionEngine::from_file(argv[1], options);
    else motionnet = eng::MotionNetEngine::from_file(argv[1], options);
    std::vector<at::Tensor> sweeps;
    int64_t points = 0;
    for (int i = 3; i < 8; ++i) {
      sweeps.push_back(read_pcd_bin(argv[i]));
      points += sweeps.back().size(0);
    }

    const auto t0 = std::chrono::steady_clock::now();
    // MotionNet's grid (engine::VoxelGrid): 0.25 x 0.25 x 0.4 m voxels over [-32, 32] x
    // [-32, 32] x [-3, 2] m. One sample; a host batching frames passes several.
    const std::vector<eng::Sweeps> samples{sweeps};
    const eng::Frame f = priormotion ? priormotion->run_points(samples) : motionnet->run_points(samples);
    auto host = [](const at::Tensor& t) { return t.to(at::kCPU).contiguous(); };
    const c10::IValue out = c10::ivalue::Tuple::create(
        {host(f.displacement), host(f.keep_mask), host(f.increments), host(f.class_logits),
         host(f.state_logits)});  // .to(kCPU) waits for the GPU
    const double ms =
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    const std::vector<char> bytes = torch::jit::pickle_save(out);
    std::ofstream(argv[2], std::ios::binary).write(bytes.data(), bytes.size());
    std::cout << "cpp_host: " << kind << " " << precision << " on " << device << ", "
              << points << " points, "
              << f.keep_mask.sum().item<int64_t>() << " moving cells kept, " << ms
              << " ms (voxelize + model + post-processing, first frame)\n";
  } catch (const c10::Error& e) {
    std::cerr << "cpp_host: " << e.what_without_backtrace() << "\n";
    return 1;
  }
  return 0;
}
