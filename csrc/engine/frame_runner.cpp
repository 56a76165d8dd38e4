// SPDX-License-Identifier: Apache-2.0
// FrameRunner (declared in engine/motionnet_engine.h): what MotionNetEngine::run_frame and
// PriorMotionEngine::run_frame share.
#include <ATen/ops/empty.h>
#include <ATen/ops/isfinite.h>
#include <c10/core/StreamGuard.h>
#include <c10/util/Exception.h>

#include <array>
#include <cstdlib>
#include <cstring>
#include <sstream>

#include "engine/motionnet_engine.h"
#include "ops/motion_heads/motion_heads_graph.h"

namespace priormotion::engine {
namespace {

// Makes the caller's stream current for the guard's scope (none: the current stream stays).
// StreamGuard cannot move, so the caller owns the optional.
void enter_callers_stream(std::optional<c10::StreamGuard>& guard, const EngineOptions& opt,
                          const std::optional<c10::Stream>& stream) {
  if (!stream) return;
  TORCH_CHECK(stream->device() == opt.device, "stream is on ", stream->device(),
              " but the engine runs on ", opt.device);
  guard.emplace(*stream);
}

// The graphs_ key of an input.
std::string key_of(at::IntArrayRef sizes, at::ScalarType dtype) {
  std::ostringstream k;
  k << sizes << " " << dtype;
  return k.str();
}

// Frame order (displacement, keep, increments, class, state) -> motion_heads' output order
// (increments, class, state, displacement, keep).
constexpr std::array<int, 5> kHeadsSlot{3, 4, 0, 1, 2};

// The launch that writes all five outputs of a captured frame, when it is motion_heads' fused
// kernel and nothing in the graph runs after it; else none (the frame's outputs are cloned).
// Only with PRIORMOTION_GRAPH_OUTPUTS=write (read at each capture): the retarget is not proven.
// On an H100 (session 11, bench/results/nvidia-h100-80gb-hbm3.md) the fresh tensors came back
// unwritten after cudaGraphExecKernelNodeSetParams; tools/gpu_graph_outputs_probe.py tries the
// other ways (PRIORMOTION_GRAPH_RETARGET). Until one passes there, frames clone.
std::shared_ptr<motion_heads_detail::GraphNode> find_heads(const CudaGraphRunner& graph) {
#if PRIORMOTION_WITH_CUDA
  const char* env = std::getenv("PRIORMOTION_GRAPH_OUTPUTS");
  if (!(env && std::strcmp(env, "write") == 0)) return nullptr;
  const std::vector<at::Tensor>& o = graph.outputs();
  if (o.size() != kHeadsSlot.size()) return nullptr;
  for (void* node : graph.final_kernel_nodes()) {
    std::unique_ptr<motion_heads_detail::GraphNode> heads = motion_heads_detail::GraphNode::find(graph.graph(), node);
    if (!heads) continue;
    bool writes_all = true;
    for (size_t i = 0; i < o.size(); ++i)
      writes_all = writes_all && o[i].is_contiguous() && o[i].storage_offset() == 0 &&
                   heads->captured()[kHeadsSlot[i]] == o[i].data_ptr();
    if (writes_all) return std::shared_ptr<motion_heads_detail::GraphNode>(std::move(heads));
  }
#else
  (void)graph;
#endif
  return nullptr;
}

}  // namespace

void FrameRunner::to_device(at::Tensor& dst, const at::Tensor& src) {
  if (src.device().is_cpu()) {
    if (!staging_) staging_ = std::make_unique<PinnedStaging>();
    staging_->copy(dst, src);
  } else {
    dst.copy_(src, /*non_blocking=*/true);
  }
}

at::Tensor FrameRunner::voxelize(const EngineOptions& opt, const std::vector<Sweeps>& samples,
                                 const std::optional<at::Tensor>& transforms,
                                 std::optional<c10::Stream> stream, bool for_run) {
  for (size_t b = 0; b < samples.size(); ++b)
    TORCH_CHECK(samples[b].size() == 5, "each sample must hold 5 sweeps (oldest first), samples[",
                b, "] holds ", samples[b].size());
  std::optional<c10::StreamGuard> on_stream;
  enter_callers_stream(on_stream, opt, stream);
  if (!points_) points_ = std::make_unique<PointStaging>();
  at::Tensor into;  // run_points hands the grid over as bool (motionnet_engine.cpp)
  if (for_run && opt.device.is_cuda() && opt.cuda_graph) {
    const VoxelGrid grid;
    const auto it = graphs_.find(
        key_of(grid_shape(static_cast<int64_t>(samples.size()), 5, grid), at::kBool));
    if (it != graphs_.end()) into = it->second.input;
  }
  return points_->voxelize(samples, transforms, opt.device, VoxelGrid{}, into);
}

Frame FrameRunner::run(const EngineOptions& opt, const at::Tensor& bev,
                       std::optional<c10::Stream> stream, bool copy_outputs, const Body& body,
                       const std::string& pipeline) {
  std::optional<c10::StreamGuard> on_stream;
  enter_callers_stream(on_stream, opt, stream);
  if (bev.device().is_cpu() && bev.is_floating_point())  // host data: checked without a GPU sync
    TORCH_CHECK(at::isfinite(bev).all().item<bool>(), "bev contains NaN or infinite values");
  if (!opt.device.is_cuda()) return body(bev);
  if (!opt.cuda_graph) {
    at::Tensor x = bev;
    if (bev.device().is_cpu()) {
      x = at::empty(bev.sizes(), bev.options().device(opt.device));
      to_device(x, bev);
    }
    return body(x);
  }
  const std::string key = key_of(bev.sizes(), bev.scalar_type());
  auto it = graphs_.find(key);
  if (it == graphs_.end()) {
    Graphed g;
    g.input = at::empty(bev.sizes(), bev.options().device(opt.device));
    to_device(g.input, bev);
    CudnnBenchmarkScope benchmark(opt.cudnn_benchmark);  // each shape searched before the capture
    g.graph = std::make_unique<CudaGraphRunner>(
        [body, input = g.input] {
          Frame f = body(input);
          return std::vector<at::Tensor>{f.displacement, f.keep_mask, f.increments,
                                         f.class_logits, f.state_logits};
        },
        opt.device, /*warmup=*/2);
    g.heads = find_heads(*g.graph);
    log_.push_back("CUDA graph captured for bev " + key + " (run_frame: bev copy -> " + pipeline +
                   ", one replay per frame" +
                   (opt.cudnn_benchmark ? "; cuDNN algorithms benchmarked during the warm-up" : "") +
                   (g.heads ? "; fresh outputs written by motion_heads itself, its launch pointed "
                              "at new tensors before each replay)"
                            : "; fresh outputs are clones of the graph's buffers)"));
    it = graphs_.emplace(key, std::move(g)).first;
  } else if (!(bev.data_ptr() == it->second.input.data_ptr() && bev.sizes() == it->second.input.sizes())) {
    to_device(it->second.input, bev);  // else voxelize(for_run) wrote the graph's input in place
  }
  return replay(it->second, copy_outputs);
}

Frame FrameRunner::replay(Graphed& g, bool copy_outputs) {
  const std::vector<at::Tensor>& o = g.graph->outputs();
  if (g.heads && copy_outputs) {
    std::vector<at::Tensor> fresh(o.size());
    motion_heads_detail::OutputPointers to{};
    for (size_t i = 0; i < o.size(); ++i) {
      fresh[i] = at::empty(o[i].sizes(), o[i].options());  // on the current stream, as the replay
      to[kHeadsSlot[i]] = fresh[i].data_ptr();
    }
    g.heads->retarget(g.graph->exec(), to);
    g.retargeted = true;
    g.graph->replay();
    return Frame{fresh[0], fresh[1], fresh[2], fresh[3], fresh[4]};
  }
  if (g.retargeted) {  // the graph's own buffers again
    g.heads->retarget(g.graph->exec(), g.heads->captured());
    g.retargeted = false;
  }
  g.graph->replay();
  auto out = [&](size_t i) { return copy_outputs ? o[i].clone() : o[i]; };
  return Frame{out(0), out(1), out(2), out(3), out(4)};
}

}  // namespace priormotion::engine
