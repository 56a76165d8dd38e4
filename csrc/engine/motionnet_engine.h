// SPDX-License-Identifier: Apache-2.0
// The C++ engine's MotionNet: the frozen plan of priormotion_rt/frozen/motionnet.py (on the CPU the
// same ops in the same order, so the two agree bit for bit), built from a state dict with no
// Python, on the CPU (oneDNN) or a CUDA device (cuDNN + our kernels, whole frame in a CUDA graph).
//
//   run(bev)       bev (B, 5, H, W, 13) bool/uint8/float on the engine's device ->
//                  (increments (B, 20, 2, H, W), class logits (B, 5, H, W), state logits (B, 2, H, W)),
//                  strided views of one channels-last head map in the engine's dtype.
//   run_frame(bev) the whole frame to MotionNet's masked outputs (+ motion_postprocess), see Frame.
//                  bev may be on the CPU for a CUDA engine (copied through pinned staging). On CUDA
//                  (options.cuda_graph) the frame of each input shape/dtype is captured once in a CUDA
//                  graph and replayed on the caller's stream (`stream`, else the current one); nothing
//                  waits for the GPU.
//   run_points(samples) raw points (B samples of 5 sweeps) -> the same Frame: engine/point_staging.h
//                  packs the host points into one pinned copy and voxelizes on the device, then
//                  run_frame; voxelize(samples) is the first half alone.
// Thread-safety: every entry holds the engine's mutex (pack caches and graphs fill on first use), so
// threads sharing one engine are serialised; several engines in one process are independent. Use
// one engine per thread to run in parallel. On CUDA, frames on different streams are ordered on
// the GPU too: a frame on another stream than the engine's last waits for it (StreamHandoff).
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/core/Device.h>
#include <c10/core/Stream.h>

#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <tuple>
#include <vector>

#include "engine/cuda_graph.h"
#include "engine/packed_conv.h"
#include "engine/point_staging.h"
#include "engine/state_dict.h"

namespace priormotion::motion_heads_detail {
struct CapturedOutputs;  // ops/motion_heads/motion_heads_graph.h (not installed: engine-internal)
}

namespace priormotion::engine {

struct EngineOptions {
  at::ScalarType dtype = at::kFloat;     // weights and activations: float32, bfloat16, float16
  c10::Device device = c10::Device(c10::kCPU);
  bool tf32 = false;                     // CUDA float32 convolutions on TF32 tensor cores
  std::optional<bool> phase_decoder;     // the fp32 decoder trick; default: fp32 on the CPU only
                                         // ($PRIORMOTION_PHASE_DECODER=1/0 overrides the default)
  bool cuda_graph = true;                // run_frame on CUDA: one graph per input shape and dtype
  double threshold = 0.2;                // motion_postprocess's |d_20| threshold (metres)
  bool cudnn_benchmark = true;           // CUDA: cuDNN benchmark mode during the engine's calls
};

// A CUDA device without an index ("cuda") means the current device, as in torch: resolved once,
// so that inputs on cuda:N compare equal to the engine's device.
c10::Device resolve_device(c10::Device device);

// "fp32" | "tf32" | "fp16" | "bf16" on "cpu" | "cuda[:N]" (tf32 is CUDA only).
EngineOptions engine_options(const std::string& precision, const std::string& device);

// run_frame's outputs (float32 unless said), MotionNet's eval semantics (ops::motion_postprocess):
struct Frame {
  at::Tensor displacement;  // (B, 20, 2, H, W) cumulative metres, zero where keep_mask is false
  at::Tensor keep_mask;     // (B, H, W) bool
  at::Tensor increments;    // (B, 20, 2, H, W) per-step motion
  at::Tensor class_logits;  // (B, 5, H, W)
  at::Tensor state_logits;  // (B, 2, H, W)
};

// A Frame from the heads' (increments (B, 20, 2, H, W), class logits, state logits) in the run's
// dtype. On CUDA one ops::motion_outputs launch: the float32 copies and motion_postprocess in one
// pass, and the launch that writes a graph's fresh outputs itself (FrameRunner). On the CPU, or
// with $PRIORMOTION_MOTION_OUTPUTS=0 (read at each eager frame and capture; for measurements): the three float32 casts, then
// ops::motion_postprocess. The same values either way.
Frame frame_from_heads(const at::Tensor& increments, const at::Tensor& class_logits,
                       const at::Tensor& state_logits, double threshold);
// What frame_from_heads runs on `device`, for the engines' reports.
std::string frame_from_heads_describe(c10::Device device);

// The run_frame plumbing both engines share, after their own bev checks: the caller's stream, the
// NaN/inf check of host data (no GPU sync), and on CUDA host input through pinned staging and, with
// options.cuda_graph, one captured CUDA graph per input shape and dtype (cuDNN benchmark mode, per
// options.cudnn_benchmark, during its warm-up and capture, so the graph holds the benchmarked
// algorithms). Not thread-safe by itself: the owning engine's mutex serialises it.
class FrameRunner {
 public:
  using Body = std::function<Frame(const at::Tensor& bev)>;  // bev on the engine's device
  // `pipeline` names what the frame runs, for the log.
  Frame run(const EngineOptions& opt, const at::Tensor& bev, std::optional<c10::Stream> stream,
            bool copy_outputs, const Body& body, const std::string& pipeline);
  // Raw points -> the (B, 5, 256, 256, 13) uint8 grid on the engine's device (PointStaging: host
  // points binned on the host, one pinned copy of their cells, one mark kernel), queued on the
  // caller's stream. for_run: the grid is only handed to run() next (run_points), so where a CUDA
  // graph already takes this shape it is written straight into the graph's input buffer, and
  // run() then has nothing to copy. A grid returned to a caller (voxelize) never aliases it.
  at::Tensor voxelize(const EngineOptions& opt, const std::vector<Sweeps>& samples,
                      const std::optional<at::Tensor>& transforms, std::optional<c10::Stream> stream,
                      bool for_run = false);
  // Raw points on CUDA with options.cuda_graph: the frame's staging is part of its graph. The host
  // bins the sweeps into mapped page-locked memory (PointStaging::stage_mapped) and launches one
  // graph, whose first kernel clears the grid, marks the cells read over the bus and sets the
  // output table (enqueue_prologue): no copy, memset, mark or table-copy calls a frame. The same
  // bits as voxelize(for_run) + run. nullopt (nothing done) where it does not apply (the CPU, no
  // graphs, sweeps or poses on the device) or is turned off ($PRIORMOTION_POINTS_GRAPH=0): the
  // caller then takes that way.
  std::optional<Frame> run_points(const EngineOptions& opt, const std::vector<Sweeps>& samples,
                                  const std::optional<at::Tensor>& transforms,
                                  std::optional<c10::Stream> stream, bool copy_outputs,
                                  const Body& body, const std::string& pipeline);
  const std::vector<std::string>& log() const { return log_; }

 private:
  void to_device(at::Tensor& dst, const at::Tensor& src);
  struct Graphed {
    at::Tensor input;
    std::unique_ptr<CudaGraphRunner> graph;
    // MotionNet fp16/bf16: the graph's five outputs are all written by its last launch,
    // motion_heads' fused kernel, which reads where to write from a device table
    // (motion_heads_graph.h). A frame with fresh outputs then points the table at new tensors
    // before the replay instead of cloning the graph's buffers (frame_runner.cpp: writes_fresh;
    // PRIORMOTION_GRAPH_OUTPUTS=clone turns this off at the next capture).
    at::Tensor output_table;                // 5 device pointers (int64), empty when not used
    std::shared_ptr<motion_heads_detail::CapturedOutputs> heads;  // set when the table is used
    bool fresh_by_heads = false;            // fresh frames are written by motion_heads itself
    bool table_fresh = false;               // the table holds the last fresh frame's tensors
    uint64_t generation = 0;                // run_points' graphs: the mapped buffer they read
  };
  // staged_table: the table goes with the staged cells (run_points' graphs), not by a copy.
  Frame replay(Graphed& g, bool copy_outputs, bool staged_table = false);
  // A graph of `body` on a fresh input buffer of `sizes`/`dtype` (run and run_points share it);
  // prologue: run first inside it (run_points' staging), given the input and the output table.
  // fill: writes the first input into the buffer before the warm-ups (run's copy of its bev).
  Graphed capture(const EngineOptions& opt, at::IntArrayRef sizes, const at::TensorOptions& options,
                  const Body& body, const std::function<void(at::Tensor&)>& fill,
                  const std::function<void(const at::Tensor&, void*)>& prologue,
                  const std::string& what);
  std::map<std::string, Graphed> graphs_;  // by input shape and dtype
  std::unique_ptr<PinnedStaging> staging_;
  std::unique_ptr<PointStaging> points_;
  StreamHandoff handoff_;  // orders a frame after the last one when the caller's stream changed
  std::vector<std::string> log_;
};

class MotionNetEngine {
 public:
  MotionNetEngine(const StateDict& sd, EngineOptions options);
  // The CPU engine of the first slice: dtype on the CPU.
  MotionNetEngine(const StateDict& sd, at::ScalarType dtype, std::optional<bool> phase_decoder = {});
  static std::unique_ptr<MotionNetEngine> from_file(const std::string& path, EngineOptions options);
  static std::unique_ptr<MotionNetEngine> from_file(const std::string& path, at::ScalarType dtype);

  std::tuple<at::Tensor, at::Tensor, at::Tensor> run(const at::Tensor& bev);
  at::Tensor features(const at::Tensor& bev);  // (B, 32, H, W)
  // (features, increments, class logits, state logits): PriorMotion's stage 1. No host sync on
  // CUDA, so an outer CUDA-graph capture (the Python runtime's PriorMotion frame) may record it.
  std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> run_with_features(const at::Tensor& bev);
  // copy_outputs=false returns the graph's own buffers on CUDA: valid only until the next
  // run_frame of this engine (any thread); true (default) returns fresh tensors.
  Frame run_frame(const at::Tensor& bev, std::optional<c10::Stream> stream = {},
                  bool copy_outputs = true);
  // Raw points of B samples, 5 sweeps each (engine/point_staging.h; transforms (B, 5, 4, 4) or
  // none) -> the (B, 5, 256, 256, 13) uint8 grid that run_frame takes, on the engine's device.
  at::Tensor voxelize(const std::vector<Sweeps>& samples,
                      const std::optional<at::Tensor>& transforms = std::nullopt,
                      std::optional<c10::Stream> stream = {});
  // voxelize + run_frame in one call: raw points -> Frame (what a frame loop calls).
  Frame run_points(const std::vector<Sweeps>& samples,
                   const std::optional<at::Tensor>& transforms = std::nullopt,
                   std::optional<c10::Stream> stream = {}, bool copy_outputs = true);

  at::ScalarType dtype() const { return opt_.dtype; }
  c10::Device device() const { return opt_.device; }
  const EngineOptions& options() const { return opt_; }
  // What runs where: one line per layer group (library routine or our kernel) and per captured graph.
  std::vector<std::string> report();

 private:
  at::Tensor features_locked(const at::Tensor& bev);
  std::tuple<at::Tensor, at::Tensor, at::Tensor> heads_locked(const at::Tensor& features);
  Frame frame_locked(const at::Tensor& bev);
  // run_frame / run_points after the lock: checks, guards, FrameRunner::run.
  Frame run_frame_locked(const at::Tensor& bev, std::optional<c10::Stream> stream, bool copy_outputs);
  at::Tensor temporal(PackedConv& conv, const at::Tensor& x, int64_t batch);
  at::Tensor frame_max(const at::Tensor& frames, int64_t batch);
  at::Tensor decode(const std::string& name, const at::Tensor& low, const at::Tensor& skip,
                    int64_t batch);
  // relu(conv_low(up2(low)) + bias + part): the split decoder (split_skips_).
  at::Tensor decode_split(const std::string& name, const at::Tensor& low, const at::Tensor& part);
  // features_locked's decoders for split_skips_, from the encoder outputs.
  at::Tensor decoders_split(const at::Tensor& x, const at::Tensor& x1, const at::Tensor& x2,
                            int64_t batch);
  void check_bev(const at::Tensor& bev, bool any_device) const;

  EngineOptions opt_;
  bool phase_decoder_;
  // CUDA, upsample_concat decoder: the frame maxima of x and x1 (the skip halves of decoders 8_1
  // and 7_1) computed on a side stream while conv3_1 .. conv6_2 leave SMs idle
  // (on unless $PRIORMOTION_SIDE_STREAMS=0 at construction).
  bool skip_overlap_ = false;
  // $PRIORMOTION_SPLIT_SKIPS=1 at construction (not with the phase decoder): each decoder conv over
  // cat(up2(low), skip) as conv_low(up2(low)) + conv_skip(skip), a sum by linearity. The skip
  // halves (their inputs are ready long before the decoder) run on two side streams beside the
  // small encoder layers, and the critical path keeps only the low halves, each one cuDNN conv
  // with the add, bias and ReLU fused. The partial sums are rounded to the engine dtype once.
  bool split_skips_ = false;
  std::map<std::string, std::pair<PackedConv, PackedConv>> split_;  // low half + bias, skip half
  std::map<std::string, PackedConv> convs_;
  std::map<std::string, std::pair<PackedConv, PackedConv>> decoder_;  // corner, skip half
  PackedConv temporal1_, temporal2_, head1_, head2_;
  at::Tensor pre1_weight_, pre1_bias_;  // float32, for occupancy_conv
  // For occupancy_stem and motion_heads (fused_kernels() only): weights in the run's dtype,
  // biases float32.
  at::Tensor pre2_weight_, pre2_bias_;
  at::Tensor heads_w1_, heads_b1_, heads_w2_, heads_b2_;
  // CUDA in fp16/bf16: bool grids run conv_pre_1 + conv_pre_2 as priormotion::occupancy_stem, and
  // run_frame's heads + post-processing are priormotion::motion_heads.
  bool fused_kernels() const {
    return opt_.device.is_cuda() && (opt_.dtype == at::kHalf || opt_.dtype == at::kBFloat16);
  }
  std::vector<int64_t> head_splits_;    // classes, 2 * steps, states
  FrameRunner frames_;
  std::mutex mutex_;
};

}  // namespace priormotion::engine
