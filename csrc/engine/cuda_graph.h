// SPDX-License-Identifier: Apache-2.0
// CUDA graphs and pinned input staging for the engine, behind a header without CUDA includes so
// that CPU-only builds (and hosts) compile it; in a build without CUDA every entry throws.
//
// CudaGraphRunner: the engine's fixed-shape frame is a few dozen library and kernel launches
// (~50 for MotionNet, several hundred for PriorMotion) whose launch cost on the host is larger than
// their GPU time at batch 1. Capturing them once and replaying the graph leaves one launch per
// frame. The callable is run `warmup` times on a side stream first (cuDNN picks its algorithms
// and allocates workspaces, lazy inits happen), then captured once (thread-local capture mode, so
// other threads of the process may keep using CUDA). Its input tensors must be fixed buffers the
// callable reads (the caller copies new inputs into them before replay); its outputs are the
// graph's buffers, rewritten by every replay. final_kernel_nodes tells whether a given kernel is
// the graph's last launch (FrameRunner: motion_heads writes fresh outputs through its table).
//
// PinnedStaging: host inputs go through one reusable page-locked buffer, so the host-to-device copy
// is a true asynchronous DMA on the caller's stream; an event recorded after the copy is waited on
// before the buffer is overwritten by the next call.
//
// StreamHandoff: an engine's frames share its buffers (a graph's input, the output table, the
// point staging's device buffers), and frames on two different streams are otherwise unordered on
// the GPU: a frame queued behind other work on stream A could read an input or table that the next
// call, on stream B, has already rewritten. Each frame records an event on its stream when its
// work is queued; a call on another stream than the last one first makes its stream wait for that
// event. (Recording at the end rather than when the stream changes: the last stream may be a
// host's own, destroyed by then.)
//
// SideStream: work of a frame that no launch before a later point needs runs on a pool stream
// beside the frame's own (inside a capture, a parallel branch of the graph): run(fn) makes the side
// stream wait for the current stream's work so far, runs fn there and returns its results (recorded
// for the current stream, so the allocator keeps their memory until the current stream is done
// with them); join() makes the current stream wait for everything run so far. A capture must not
// end with side work unjoined: the destructor joins what is left. Disabled (or on the CPU), run()
// calls fn in place and join() does nothing: the same launches in the same order.
//
// Priorities (the default; $PRIORMOTION_GRAPH_PRIORITY=0, read at each capture and SideStream,
// turns them off): at batch 1 a frame's parallel branches leave SMs idle one by one, so when
// several branches' kernels are ready at once the block scheduler decides which chain waits. The
// capture stream and the side streams marked `critical` (the branches as long as the frame's own)
// are high-priority pool streams, the other side streams default ones; capture copies each
// stream's priority into its kernel nodes, and the runner instantiates the graph with
// cudaGraphInstantiateFlagUseNodePriority (torch's instantiate() would run every node at the
// launch stream's priority) and launches that executable itself. Scheduling only: the same
// kernels on the same data, so the same bits. PriorMotion's replay on an H200 (session 32,
// in-process A/B): 31.5 us faster (6 of 6 rounds); MotionNet unchanged (+0.1 us). A consequence
// for hosts: such a graph's kernels run at their captured priorities whatever the priority of the
// stream the caller replays it on, so a host that puts the engine on a low-priority stream to let
// its own work go first should build the engine with $PRIORMOTION_GRAPH_PRIORITY=0.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/core/Device.h>

#include <functional>
#include <memory>
#include <vector>

namespace priormotion::engine {

// Whether this library was built with CUDA (graphs and staging work only then).
bool cuda_built();

// Whether the engines run independent parts of a CUDA frame on side streams (SideStream): on by
// default (session 14, H100: PriorMotion fp16 b1 1.86-1.96 ms against 2.20-2.22 serial, MotionNet
// unchanged within noise); $PRIORMOTION_SIDE_STREAMS=0 turns it off. Read by each engine at
// construction; the CPU ignores it.
bool side_streams_requested();

// Per-node priorities in the engines' CUDA graphs (see the top); $PRIORMOTION_GRAPH_PRIORITY=0: off.
bool graph_priority_requested();

class CudaGraphRunner {
 public:
  using Fn = std::function<std::vector<at::Tensor>()>;
  CudaGraphRunner(const Fn& fn, c10::Device device, int warmup = 2);
  ~CudaGraphRunner();
  CudaGraphRunner(const CudaGraphRunner&) = delete;
  CudaGraphRunner& operator=(const CudaGraphRunner&) = delete;

  // Replays on the device's current stream; returns the graph's output buffers.
  const std::vector<at::Tensor>& replay();
  const std::vector<at::Tensor>& outputs() const;
  // The captured graph's kernel launches that no other node depends on (cudaGraphNode_t handles,
  // valid while this runner lives): what may write the frame's outputs last.
  std::vector<void*> final_kernel_nodes() const;
  // Whether the graph runs with its nodes' captured priorities (graph_priority_requested()).
  bool node_priorities() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

class PinnedStaging {
 public:
  PinnedStaging();
  ~PinnedStaging();
  // dst (CUDA) <- src (CPU) on the current stream of dst's device, through the pinned buffer; returns
  // without waiting for the copy.
  void copy(at::Tensor& dst, const at::Tensor& src);

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

class StreamHandoff {
 public:
  StreamHandoff();
  ~StreamHandoff();
  // A frame entry's scope on `device` (CUDA), opened after the caller's stream is made current.
  class Scope {
   public:
    Scope(StreamHandoff& handoff, c10::Device device);  // waits for the last frame if needed
    ~Scope();                                          // records this frame's event
    Scope(const Scope&) = delete;
    Scope& operator=(const Scope&) = delete;

   private:
    StreamHandoff* handoff_;
    c10::DeviceIndex device_;
  };

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

class SideStream {
 public:
  // critical: this branch is as long as the frame's own (a high-priority stream while
  // graph_priority_requested(); otherwise ignored).
  explicit SideStream(c10::Device device, bool enabled = true, bool critical = false);
  ~SideStream();
  SideStream(const SideStream&) = delete;
  SideStream& operator=(const SideStream&) = delete;
  std::vector<at::Tensor> run(const std::function<std::vector<at::Tensor>()>& fn);
  at::Tensor run(const std::function<at::Tensor()>& fn) {
    return run(std::function<std::vector<at::Tensor>()>([&fn] { return std::vector<at::Tensor>{fn()}; }))[0];
  }
  void join();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace priormotion::engine
