// SPDX-License-Identifier: Apache-2.0
#include "engine/cuda_graph.h"

#include <c10/util/Exception.h>

#if PRIORMOTION_WITH_CUDA
#include <ATen/cuda/CUDAEvent.h>
#include <ATen/cuda/CUDAGraph.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDACachingAllocator.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_runtime_api.h>

#include <cstring>
#include <optional>
#endif

#include <cstdlib>
#include <string>

namespace priormotion::engine {

#if PRIORMOTION_WITH_CUDA

bool cuda_built() { return true; }

struct CudaGraphRunner::Impl {
  at::cuda::CUDAGraph graph{/*keep_graph=*/true};  // its nodes stay readable (final_kernel_nodes)
  // With graph_priority_requested(): our own executable graph, instantiated with the per-node
  // priorities that capture copied from the streams (torch's instantiate() drops them).
  cudaGraphExec_t exec = nullptr;
  std::vector<at::Tensor> outputs;
  c10::Device device{at::kCUDA};
  ~Impl() {
    if (exec) (void)cudaGraphExecDestroy(exec);  // before the graph and its memory pool go
  }
};

namespace {
// A pool stream of the capture's critical path (high priority) while graph priorities are on,
// else a default-priority one.
at::cuda::CUDAStream pool_stream(c10::DeviceIndex device, bool critical, bool priorities) {
  return at::cuda::getStreamFromPool(/*isHighPriority=*/critical && priorities, device);
}
}  // namespace

CudaGraphRunner::CudaGraphRunner(const Fn& fn, c10::Device device, int warmup)
    : impl_(std::make_unique<Impl>()) {
  TORCH_CHECK(device.is_cuda(), "CudaGraphRunner: device must be CUDA, got ", device);
  impl_->device = device;
  c10::cuda::CUDAGuard guard(device);
  // Capture needs a stream other than the legacy default one; it is ordered after the caller's
  // current stream (whose work may have produced the static inputs) and the caller's stream after it.
  at::cuda::CUDAStream caller = at::cuda::getCurrentCUDAStream(device.index());
  // The capture stream carries the frame's critical path (side branches fork from it).
  const bool priorities = graph_priority_requested();
  at::cuda::CUDAStream side = pool_stream(device.index(), /*critical=*/true, priorities);
  at::cuda::CUDAEvent ready;
  ready.record(caller);
  ready.block(side);
  {
    c10::cuda::CUDAStreamGuard on_side(side);
    for (int i = 0; i < warmup; ++i) fn();
    side.synchronize();  // warm-up errors surface here, outside the capture
    impl_->graph.capture_begin({0, 0}, cudaStreamCaptureModeThreadLocal);
    try {
      impl_->outputs = fn();
    } catch (...) {
      try {
        impl_->graph.capture_end();
      } catch (...) {
      }
      throw;
    }
    impl_->graph.capture_end();
    if (priorities) {
      C10_CUDA_CHECK(cudaGraphInstantiateWithFlags(&impl_->exec, impl_->graph.raw_cuda_graph(),
                                                   cudaGraphInstantiateFlagUseNodePriority));
    } else {
      impl_->graph.instantiate();  // keep_graph: capture_end leaves that to us
    }
  }
  at::cuda::CUDAEvent done;
  done.record(side);
  done.block(caller);
}

CudaGraphRunner::~CudaGraphRunner() = default;

const std::vector<at::Tensor>& CudaGraphRunner::replay() {
  c10::cuda::CUDAGuard guard(impl_->device);
  if (impl_->exec) {  // the frame's graph draws no random numbers: no generator prologue to run
    C10_CUDA_CHECK(cudaGraphLaunch(impl_->exec, at::cuda::getCurrentCUDAStream(impl_->device.index())));
  } else {
    impl_->graph.replay();  // on the current stream
  }
  return impl_->outputs;
}

const std::vector<at::Tensor>& CudaGraphRunner::outputs() const { return impl_->outputs; }

bool CudaGraphRunner::node_priorities() const { return impl_->exec != nullptr; }

std::vector<void*> CudaGraphRunner::final_kernel_nodes() const {
  cudaGraph_t g = impl_->graph.raw_cuda_graph();
  size_t n = 0;
  C10_CUDA_CHECK(cudaGraphGetNodes(g, nullptr, &n));
  std::vector<cudaGraphNode_t> nodes(n);
  C10_CUDA_CHECK(cudaGraphGetNodes(g, nodes.data(), &n));
  std::vector<void*> finals;
  for (cudaGraphNode_t node : nodes) {
    cudaGraphNodeType type;
    C10_CUDA_CHECK(cudaGraphNodeGetType(node, &type));
    size_t dependents = 0;
#if CUDART_VERSION >= 13000  // CUDA 13 added the edge-data argument
    C10_CUDA_CHECK(cudaGraphNodeGetDependentNodes(node, nullptr, nullptr, &dependents));
#else
    C10_CUDA_CHECK(cudaGraphNodeGetDependentNodes(node, nullptr, &dependents));
#endif
    if (type == cudaGraphNodeTypeKernel && dependents == 0) finals.push_back(node);
  }
  return finals;
}

struct PinnedStaging::Impl {
  at::Tensor pinned;                      // uint8 page-locked bytes, grown as needed
  std::optional<at::cuda::CUDAEvent> copied;  // the last copy out of `pinned`
};

PinnedStaging::PinnedStaging() : impl_(std::make_unique<Impl>()) {}
PinnedStaging::~PinnedStaging() {
  if (impl_ && impl_->copied) impl_->copied->synchronize();  // the DMA may still read the buffer
}

void PinnedStaging::copy(at::Tensor& dst, const at::Tensor& src_in) {
  TORCH_CHECK(dst.is_cuda() && src_in.device().is_cpu(), "PinnedStaging: copies CPU -> CUDA");
  TORCH_CHECK(dst.sizes() == src_in.sizes(), "PinnedStaging: shape ", src_in.sizes(), " != ",
              dst.sizes());
  const at::Tensor src = src_in.to(dst.scalar_type()).contiguous();
  TORCH_CHECK(dst.is_contiguous(), "PinnedStaging: dst must be contiguous");
  const int64_t bytes = src.numel() * static_cast<int64_t>(src.element_size());
  if (impl_->copied) impl_->copied->synchronize();  // the previous DMA is done with the buffer
  if (!impl_->pinned.defined() || impl_->pinned.numel() < bytes)
    impl_->pinned = at::empty({bytes}, at::TensorOptions().dtype(at::kByte).pinned_memory(true));
  std::memcpy(impl_->pinned.data_ptr(), src.data_ptr(), static_cast<size_t>(bytes));
  c10::cuda::CUDAGuard guard(dst.device());
  at::cuda::CUDAStream stream = at::cuda::getCurrentCUDAStream(dst.device().index());
  C10_CUDA_CHECK(cudaMemcpyAsync(dst.data_ptr(), impl_->pinned.data_ptr(),
                                 static_cast<size_t>(bytes), cudaMemcpyHostToDevice, stream));
  if (!impl_->copied) impl_->copied.emplace();
  impl_->copied->record(stream);
}

struct StreamHandoff::Impl {
  std::optional<at::cuda::CUDAEvent> queued;  // recorded after the last frame's work
  std::optional<c10::Stream> last;            // its stream (compared, never used)
};
StreamHandoff::StreamHandoff() : impl_(std::make_unique<Impl>()) {}
StreamHandoff::~StreamHandoff() = default;

StreamHandoff::Scope::Scope(StreamHandoff& handoff, c10::Device device)
    : handoff_(&handoff), device_(device.index()) {
  Impl& m = *handoff.impl_;
  const at::cuda::CUDAStream now = at::cuda::getCurrentCUDAStream(device_);
  if (m.queued && m.last && *m.last != now.unwrap()) m.queued->block(now);
}

StreamHandoff::Scope::~Scope() {
  Impl& m = *handoff_->impl_;
  const at::cuda::CUDAStream now = at::cuda::getCurrentCUDAStream(device_);
  try {
    if (!m.queued) m.queued.emplace();
    m.queued->record(now);
    m.last = now.unwrap();
  } catch (...) {  // a destructor must not throw; the next frame then has nothing to wait for
    m.queued.reset();
    m.last.reset();
  }
}

struct SideStream::Impl {
  bool cuda;
  std::optional<at::cuda::CUDAStream> main, side;
  at::cuda::CUDAEvent forked, done;
  bool pending = false;
};

SideStream::SideStream(c10::Device device, bool enabled, bool critical)
    : impl_(std::make_unique<Impl>()) {
  impl_->cuda = enabled && device.is_cuda();
  if (!impl_->cuda) return;
  impl_->main = at::cuda::getCurrentCUDAStream(device.index());
  impl_->side = pool_stream(device.index(), critical, graph_priority_requested());
}

SideStream::~SideStream() {
  try {
    join();
  } catch (...) {  // a destructor must not throw (a failed wait surfaces at the next CUDA call)
  }
}

std::vector<at::Tensor> SideStream::run(const std::function<std::vector<at::Tensor>()>& fn) {
  Impl& m = *impl_;
  if (!m.cuda) return fn();
  m.forked.record(*m.main);
  m.forked.block(*m.side);
  std::vector<at::Tensor> out;
  {
    c10::cuda::CUDAStreamGuard on_side(*m.side);
    out = fn();
  }
  for (const at::Tensor& t : out)
    if (t.defined() && t.storage().nbytes() > 0)
      c10::cuda::CUDACachingAllocator::recordStream(t.storage().data_ptr(), *m.main);
  m.done.record(*m.side);
  m.pending = true;
  return out;
}

void SideStream::join() {
  Impl& m = *impl_;
  if (!m.pending) return;
  m.done.block(*m.main);
  m.pending = false;
}

#else  // a CPU-only build

bool cuda_built() { return false; }
struct CudaGraphRunner::Impl {};
CudaGraphRunner::CudaGraphRunner(const Fn&, c10::Device, int) {
  TORCH_CHECK(false, "CUDA graphs: this priormotion build has no CUDA (rebuild with PRIORMOTION_CUDA=1)");
}
CudaGraphRunner::~CudaGraphRunner() = default;
const std::vector<at::Tensor>& CudaGraphRunner::replay() {
  C10_THROW_ERROR(Error, "CUDA graphs: this priormotion build has no CUDA");
}
const std::vector<at::Tensor>& CudaGraphRunner::outputs() const {
  C10_THROW_ERROR(Error, "CUDA graphs: this priormotion build has no CUDA");
}
std::vector<void*> CudaGraphRunner::final_kernel_nodes() const { return {}; }
bool CudaGraphRunner::node_priorities() const { return false; }
struct PinnedStaging::Impl {};
PinnedStaging::PinnedStaging() = default;
PinnedStaging::~PinnedStaging() = default;
struct SideStream::Impl {};  // no CUDA streams: the work runs in place
SideStream::SideStream(c10::Device, bool, bool) {}
SideStream::~SideStream() = default;
std::vector<at::Tensor> SideStream::run(const std::function<std::vector<at::Tensor>()>& fn) {
  return fn();
}
void SideStream::join() {}
struct StreamHandoff::Impl {};  // no CUDA streams: nothing to order
StreamHandoff::StreamHandoff() = default;
StreamHandoff::~StreamHandoff() = default;
StreamHandoff::Scope::Scope(StreamHandoff& handoff, c10::Device device)
    : handoff_(&handoff), device_(device.index()) {}
StreamHandoff::Scope::~Scope() = default;
void PinnedStaging::copy(at::Tensor&, const at::Tensor&) {
  TORCH_CHECK(false, "pinned staging: this priormotion build has no CUDA");
}

#endif

bool graph_priority_requested() {
  const char* v = std::getenv("PRIORMOTION_GRAPH_PRIORITY");  // not cached: read per capture
  return v == nullptr || std::string(v) != "0";
}

bool side_streams_requested() {
  const char* v = std::getenv("PRIORMOTION_SIDE_STREAMS");
  return v == nullptr || std::string(v) != "0";
}

}  // namespace priormotion::engine
