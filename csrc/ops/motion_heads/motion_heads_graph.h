// SPDX-License-Identifier: Apache-2.0
// motion_heads' fused kernel inside a captured CUDA graph (no CUDA types here, so the engine's
// CPU-only build compiles against it; the definitions live in cuda/motion_heads_kernel.cu and
// exist only in CUDA builds).
//
// Why: a graph replay rewrites the graph's own output buffers, so a frame that must hand the
// caller fresh tensors copies them (23 MB for a MotionNet frame at batch 1). When the fused heads
// kernel is the launch that writes those buffers, the engine can instead point that launch at
// freshly allocated tensors before each replay, so the kernel writes the caller's outputs itself.
// Experimental: the engine does so only with PRIORMOTION_GRAPH_OUTPUTS=write, because on an H100
// the first way tried (cudaGraphExecKernelNodeSetParams) left the fresh tensors unwritten
// (engine/frame_runner.cpp: find_heads; tools/gpu_graph_outputs_probe.py).
#pragma once

#include <array>
#include <memory>

namespace priormotion::motion_heads_detail {

// In the kernel's output order: increments, class logits, state logits, displacement, keep mask.
using OutputPointers = std::array<void*, 5>;

class GraphNode {
 public:
  // node: a cudaGraphNode_t of the captured graph `graph` (cudaGraph_t, kept alive by the caller).
  // The launch it holds when that is motion_heads' fused kernel, else nullptr. Its arguments are
  // copied.
  static std::unique_ptr<GraphNode> find(void* graph, void* node);
  ~GraphNode();
  // Where the captured launch writes (the graph's own buffers).
  const OutputPointers& captured() const;
  // Points the launch, in the instantiated graph exec (cudaGraphExec_t) of the node's graph, at
  // `outputs` (same shapes and dtypes as the captured ones, contiguous) for the following replays.
  void retarget(void* exec, const OutputPointers& outputs);

 private:
  struct Impl;
  explicit GraphNode(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace priormotion::motion_heads_detail
