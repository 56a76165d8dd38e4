// SPDX-License-Identifier: Apache-2.0
// A frame's last kernel inside a captured CUDA graph: output pointers read from a device table.
// motion_heads' fused kernel (MotionNet fp16/bf16) and motion_outputs' kernel (every other CUDA
// frame) both do this, with the same five outputs in the same order.
// No CUDA types here, so the engine's CPU-only build compiles against it; the definitions live in
// cuda/motion_heads_kernel.cu, with stubs in motion_heads.cpp for builds without CUDA.
//
// Why: a graph replay rewrites the graph's own output buffers, so a frame that must hand the caller
// fresh tensors copies them (23 MB for a MotionNet frame at batch 1). When the fused heads kernel is
// the launch that writes those buffers, the engine can have that launch write fresh tensors instead.
// Changing the launch's arguments in the instantiated graph (cudaGraphExecKernelNodeSetParams or
// cudaGraphExecUpdate) was never shown to work on the H100 (sessions 11-12). So a launch captured
// under a CaptureOutputsScope does not take its output pointers as arguments. It reads them, when
// it runs, from a 5-pointer table in device memory. The engine rewrites the table with a 40-byte
// copy on the frame's stream before each replay, and nothing in the graph changes.
#pragma once

#include <array>

namespace priormotion::motion_heads_detail {

// In the kernel's output order: increments, class logits, state logits, displacement, keep mask.
using OutputPointers = std::array<void*, 5>;

// What the captured launch was told.
struct CapturedOutputs {
  void* table = nullptr;      // device memory for one OutputPointers, owned by the engine
  OutputPointers captured{};  // where the captured launch wrote (the graph's own buffers)
  int launches = 0;           // table-capable launches captured: only the first reads the table
};

// While alive on this thread, the first fused motion_heads or motion_outputs launch captured into a
// CUDA graph reads its output pointers from `into->table` and records them in `into->captured`
// (launches outside a capture, such as a graph's warm-up, take them as arguments as before; a second
// such launch in one capture takes arguments and is counted, so the engine falls back to clones).
// The engine must then write `captured` into the table before the first replay (point_outputs).
class CaptureOutputsScope {
 public:
  explicit CaptureOutputsScope(CapturedOutputs* into);
  ~CaptureOutputsScope();
  CaptureOutputsScope(const CaptureOutputsScope&) = delete;
  CaptureOutputsScope& operator=(const CaptureOutputsScope&) = delete;

 private:
  CapturedOutputs* previous_;
};
CapturedOutputs* capturing_outputs();  // this thread's scope's, else nullptr

// Writes `to` into `table` on the current CUDA stream (from pageable memory: the driver stages the
// 40 bytes before returning, so `to` may go right away); the next replay's launch writes there.
void point_outputs(void* table, const OutputPointers& to);

// Whether a graph node (cudaGraphNode_t) launches a kernel that reads the table: motion_heads' fused
// kernel, or one registered with register_table_kernel (its host stub, at the capture that gave it
// the table).
bool is_table_launch(void* node);
void register_table_kernel(const void* stub);

}  // namespace priormotion::motion_heads_detail
