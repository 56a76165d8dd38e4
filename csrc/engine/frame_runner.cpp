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
#include "ops/ops.h"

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

// The engines' raw-point entries take MotionNet's 5 sweeps a sample.
void check_five_sweeps(const std::vector<Sweeps>& samples) {
  for (size_t b = 0; b < samples.size(); ++b)
    TORCH_CHECK(samples[b].size() == 5, "each sample must hold 5 sweeps (oldest first), samples[",
                b, "] holds ", samples[b].size());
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

// PRIORMOTION_GRAPH_OUTPUTS (read at each capture): "clone" makes fresh frames clone the graph's
// buffers, whatever the graph; otherwise ("write", the default) motion_heads' captured launch
// reads its output pointers from a table (motion_heads_graph.h), so that fresh frames can be
// written by it where writes_fresh holds.
bool heads_write_fresh() {
  const char* env = std::getenv("PRIORMOTION_GRAPH_OUTPUTS");
  return !(env && std::strcmp(env, "clone") == 0);
}

// Whether a fresh frame may be written by motion_heads' captured launch: it is the graph's only
// fused heads launch reading the table, it writes exactly the frame's five outputs (the whole of
// each buffer), and it is a final node (nothing in the graph reads those buffers after it).
bool writes_fresh(const CudaGraphRunner& graph, const motion_heads_detail::CapturedOutputs& heads) {
  const std::vector<at::Tensor>& o = graph.outputs();
  if (heads.launches != 1 || o.size() != kHeadsSlot.size()) return false;
  for (size_t i = 0; i < o.size(); ++i)
    if (!o[i].is_contiguous() || o[i].storage_offset() != 0 ||
        heads.captured[kHeadsSlot[i]] != o[i].data_ptr())
      return false;
  for (void* node : graph.final_kernel_nodes())
    if (motion_heads_detail::is_table_launch(node)) return true;
  return false;
}

// $PRIORMOTION_MOTION_OUTPUTS (read at each eager frame and capture, a getenv): "0" keeps the
// casts + motion_postprocess tail on CUDA.
bool motion_outputs_on_cuda() {
  const char* v = std::getenv("PRIORMOTION_MOTION_OUTPUTS");
  return !(v && std::strcmp(v, "0") == 0);
}

}  // namespace

Frame frame_from_heads(const at::Tensor& inc, const at::Tensor& cls, const at::Tensor& state,
                       double threshold) {
  Frame f;
  if (inc.is_cuda() && motion_outputs_on_cuda()) {
    std::tie(f.increments, f.class_logits, f.state_logits, f.displacement, f.keep_mask) =
        ops::motion_outputs(inc, cls, state, threshold);
    return f;
  }
  f.increments = inc.to(at::kFloat);
  f.class_logits = cls.to(at::kFloat);
  f.state_logits = state.to(at::kFloat);
  std::tie(f.displacement, f.keep_mask) =
      ops::motion_postprocess(f.increments, f.class_logits, f.state_logits, threshold);
  return f;
}

std::string frame_from_heads_describe(c10::Device device) {
  return device.is_cuda() && motion_outputs_on_cuda()
             ? "post-processing (run_frame): priormotion::motion_outputs (one kernel: the float32 "
               "outputs and motion_postprocess's rules)"
             : "post-processing (run_frame): float32 casts, then priormotion::motion_postprocess";
}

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
  check_five_sweeps(samples);
  std::optional<c10::StreamGuard> on_stream;
  enter_callers_stream(on_stream, opt, stream);
  std::optional<StreamHandoff::Scope> ordered;
  if (opt.device.is_cuda()) ordered.emplace(handoff_, opt.device);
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
  std::optional<StreamHandoff::Scope> ordered;  // declared after on_stream: ends on the same stream
  if (opt.device.is_cuda()) ordered.emplace(handoff_, opt.device);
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
    Graphed g = capture(opt, bev.sizes(), bev.options().device(opt.device), body,
                        [&](at::Tensor& input) { to_device(input, bev); }, nullptr,
                        "bev " + key + " (run_frame: bev copy -> " + pipeline);
    log_.back() += g.fresh_by_heads ? ", pointed at new tensors by a 40-byte table copy before each replay)"
                                    : ")";
    it = graphs_.emplace(key, std::move(g)).first;
  } else if (!(bev.data_ptr() == it->second.input.data_ptr() && bev.sizes() == it->second.input.sizes())) {
    to_device(it->second.input, bev);  // else voxelize(for_run) wrote the graph's input in place
  }
  return replay(it->second, copy_outputs);
}

FrameRunner::Graphed FrameRunner::capture(const EngineOptions& opt, at::IntArrayRef sizes,
                                          const at::TensorOptions& options, const Body& body,
                                          const std::function<void(at::Tensor&)>& fill,
                                          const std::function<void(const at::Tensor&, void*)>& prologue,
                                          const std::string& what) {
  Graphed g;
  g.input = at::empty(sizes, options);
  if (fill) fill(g.input);
  std::optional<motion_heads_detail::CaptureOutputsScope> table_scope;
  if (heads_write_fresh()) {  // allocated outside the capture: the graph's pool never frees it
    g.output_table = at::empty({5}, options.dtype(at::kLong));
    g.heads = std::make_shared<motion_heads_detail::CapturedOutputs>();
    g.heads->table = g.output_table.data_ptr();
    table_scope.emplace(g.heads.get());
  }
  CudnnBenchmarkScope benchmark(opt.cudnn_benchmark);  // each shape searched before the capture
  void* table = g.heads ? g.heads->table : nullptr;
  g.graph = std::make_unique<CudaGraphRunner>(
      [body, prologue, table, input = g.input] {
        if (prologue) prologue(input, table);
        Frame f = body(prologue ? input.view(at::kBool) : input);
        return std::vector<at::Tensor>{f.displacement, f.keep_mask, f.increments,
                                       f.class_logits, f.state_logits};
      },
      opt.device, /*warmup=*/2);
  table_scope.reset();
  // The captured launch reads the table at every replay: it must hold the graph's own buffers
  // before the first (stream-ordered after the capture on the caller's stream, as replays are).
  // (A prologue's graph has its table written by the prologue itself, from the staged one.)
  if (!prologue && g.heads && g.heads->launches > 0)
    motion_heads_detail::point_outputs(g.heads->table, g.heads->captured);
  g.fresh_by_heads = g.heads && writes_fresh(*g.graph, *g.heads);
  log_.push_back("CUDA graph captured for " + what + ", one replay per frame" +
                 (opt.cudnn_benchmark ? "; cuDNN algorithms benchmarked during the warm-up" : "") +
                 (g.graph->node_priorities() ? "; per-node stream priorities ($PRIORMOTION_GRAPH_PRIORITY=0: off)" : "") +
                 (g.fresh_by_heads ? "; fresh outputs written by its last kernel itself"
                                   : "; fresh outputs are clones of the graph's buffers"));
  return g;
}

namespace {
// $PRIORMOTION_POINTS_GRAPH (read at each call): "0" keeps run_points on voxelize(for_run) + run;
// unset or anything else takes the staged-in-the-graph path. The default since session 31: it
// passes its tests, memcheck (H100, session 25) and racecheck (its prologue kernel over device
// memory, _C._mark_mapped_cells_cuda: racecheck cannot follow reads of mapped host memory), and it
// made MotionNet's frame faster in 5 of 6 rounds by 9-28 us (H100, session 31; 11 of 13 rounds
// with sessions 25 and 28); PriorMotion's was within the spread (sessions 28 and 31).
bool points_graph_on() {
  const char* v = std::getenv("PRIORMOTION_POINTS_GRAPH");
  return v == nullptr || std::strcmp(v, "0") != 0;
}
}  // namespace

std::optional<Frame> FrameRunner::run_points(const EngineOptions& opt,
                                             const std::vector<Sweeps>& samples,
                                             const std::optional<at::Tensor>& transforms,
                                             std::optional<c10::Stream> stream, bool copy_outputs,
                                             const Body& body, const std::string& pipeline) {
  if (!opt.device.is_cuda() || !opt.cuda_graph || !points_graph_on()) return std::nullopt;
  check_five_sweeps(samples);
  std::optional<c10::StreamGuard> on_stream;
  enter_callers_stream(on_stream, opt, stream);
  std::optional<StreamHandoff::Scope> ordered;
  ordered.emplace(handoff_, opt.device);
  if (!points_) points_ = std::make_unique<PointStaging>();
  if (!points_->stage_mapped(samples, transforms, opt.device)) return std::nullopt;
  const std::vector<int64_t> shape = grid_shape(static_cast<int64_t>(samples.size()), 5, VoxelGrid{});
  const std::string key = "points " + key_of(shape, at::kBool);
  auto it = graphs_.find(key);
  if (it != graphs_.end() && it->second.generation != points_->mapped_generation()) {
    graphs_.erase(it);  // it reads a buffer that is gone
    it = graphs_.end();
  }
  if (it == graphs_.end()) {
    PointStaging* staging = points_.get();
    Graphed g = capture(opt, shape, at::TensorOptions().dtype(at::kByte).device(opt.device), body,
                        nullptr,
                        [staging](const at::Tensor& grid, void* table) {
                          staging->enqueue_prologue(grid, table);
                        },
                        "raw points, bev " + key_of(shape, at::kBool) +
                            " (run_points: the cells binned on the host, read by the graph's first "
                            "kernel from mapped page-locked memory -> " + pipeline);
    log_.back() += g.fresh_by_heads ? ", pointed at new tensors by the staged table)" : ")";
    g.generation = points_->mapped_generation();
    it = graphs_.emplace(key, std::move(g)).first;
  }
  Frame f = replay(it->second, copy_outputs, /*staged_table=*/true);
  points_->launched();
  return f;
}

Frame FrameRunner::replay(Graphed& g, bool copy_outputs, bool staged_table) {
  const std::vector<at::Tensor>& o = g.graph->outputs();
  if (staged_table && g.heads) {  // every frame names its table's pointers
    motion_heads_detail::OutputPointers to = g.heads->captured;
    std::vector<at::Tensor> fresh;
    if (g.fresh_by_heads && copy_outputs) {
      fresh.resize(o.size());
      for (size_t i = 0; i < o.size(); ++i) {
        fresh[i] = at::empty(o[i].sizes(), o[i].options());  // on the current stream, as the replay
        to[kHeadsSlot[i]] = fresh[i].data_ptr();
      }
    }
    points_->set_table(to);
    g.graph->replay();
    if (!fresh.empty()) return Frame{fresh[0], fresh[1], fresh[2], fresh[3], fresh[4]};
    auto out = [&](size_t i) { return copy_outputs ? o[i].clone() : o[i]; };
    return Frame{out(0), out(1), out(2), out(3), out(4)};
  }
  if (g.fresh_by_heads && copy_outputs) {
    std::vector<at::Tensor> fresh(o.size());
    motion_heads_detail::OutputPointers to{};
    for (size_t i = 0; i < o.size(); ++i) {
      fresh[i] = at::empty(o[i].sizes(), o[i].options());  // on the current stream, as the replay
      to[kHeadsSlot[i]] = fresh[i].data_ptr();
    }
    motion_heads_detail::point_outputs(g.heads->table, to);
    g.table_fresh = true;
    g.graph->replay();
    return Frame{fresh[0], fresh[1], fresh[2], fresh[3], fresh[4]};
  }
  if (g.table_fresh) {  // the graph's own buffers again
    motion_heads_detail::point_outputs(g.heads->table, g.heads->captured);
    g.table_fresh = false;
  }
  g.graph->replay();
  auto out = [&](size_t i) { return copy_outputs ? o[i].clone() : o[i]; };
  return Frame{out(0), out(1), out(2), out(3), out(4)};
}

}  // namespace priormotion::engine
