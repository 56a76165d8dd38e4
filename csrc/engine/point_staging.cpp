// SPDX-License-Identifier: Apache-2.0
#include "engine/point_staging.h"

#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <ATen/ops/isfinite.h>
#include <c10/util/Exception.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <string>

#include "common/check.h"
#include "ops/ops.h"
#include "ops/voxel_cells/voxel_cells.h"

#if PRIORMOTION_WITH_CUDA
#include <ATen/cuda/CUDAEvent.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_runtime_api.h>
#endif

namespace priormotion::engine {
namespace {

std::string name(size_t b, size_t t) {
  return "samples[" + std::to_string(b) + "][" + std::to_string(t) + "]";
}

// The (B, T, 4, 4) poses, or none; host ones converted to float64 and checked finite.
std::optional<at::Tensor> check_transforms(const std::optional<at::Tensor>& transforms, int64_t B,
                                           int64_t T, c10::Device device) {
  if (!transforms.has_value() || !transforms->defined()) return std::nullopt;
  at::Tensor m = *transforms;
  if (m.dim() == 3 && B == 1) m = m.unsqueeze(0);
  TORCH_CHECK(m.dim() == 4 && m.size(0) == B && m.size(1) == T && m.size(2) == 4 &&
                  m.size(3) == 4 && m.is_floating_point(),
              "transforms must be (B, T, 4, 4) = (", B, ", ", T, ", 4, 4) floating (or (T, 4, 4) "
              "for one sample), got ", describe(*transforms));
  TORCH_CHECK(m.device().is_cpu() || m.device() == device, "transforms must be on the CPU or on ",
              device, ", got ", describe(m));
  m = m.to(at::kDouble).contiguous();
  if (m.device().is_cpu())
    TORCH_CHECK(at::isfinite(m).all().item<bool>(), "transforms must be finite");
  return m;
}

at::Tensor scatter(const Sweeps& sweeps, const std::optional<at::Tensor>& tf, const VoxelGrid& g) {
  return ops::voxel_scatter(sweeps, std::nullopt, static_cast<int64_t>(sweeps.size()), tf,
                            g.voxel_size, g.extents, at::kByte, "bev");
}

// The host sweeps of every sample, in order, as runs of packed rows.
struct Segment {
  const float* src;
  int64_t s0, s1, first;  // row and column strides; first packed row
};

[[maybe_unused]] std::vector<Segment> host_segments(const std::vector<Sweeps>& samples) {
  std::vector<Segment> segs;
  int64_t rows = 0;
  for (const Sweeps& s : samples)
    for (const at::Tensor& p : s)
      if (p.device().is_cpu() && p.size(0) > 0) {
        segs.push_back({p.data_ptr<float>(), p.stride(0), p.stride(1), rows});
        rows += p.size(0);
      }
  return segs;
}

// x, y, z of packed rows [lo, hi) into dst (rows of 3 floats). One fork-join: host memory bandwidth
// is the cost (~0.07 ms for a 140k-point frame on 16 threads, 0.33 ms on one), so the rows are
// split over the intra-op threads, not sweep by sweep.
[[maybe_unused]] void pack_xyz(const std::vector<Segment>& segs, int64_t lo, int64_t hi, float* dst) {
  at::parallel_for(lo, hi, 8192, [&](int64_t begin, int64_t end) {
    size_t k = 0;
    while (k + 1 < segs.size() && segs[k + 1].first <= begin) ++k;
    for (int64_t i = begin; i < end; ++i) {
      while (k + 1 < segs.size() && segs[k + 1].first <= i) ++k;
      const Segment& g = segs[k];
      const float* r = g.src + (i - g.first) * g.s0;
      dst[3 * i] = r[0];
      dst[3 * i + 1] = r[g.s1];
      dst[3 * i + 2] = r[2 * g.s1];
    }
  });
}

// Rows per pack-and-copy chunk: the DMA of chunk i overlaps the pack of chunk i + 1 (both run at
// ~25 GB/s). Measured on an H100 (bench/results/nvidia-h100-80gb-hbm3.md, session 6): 8 chunks of
// 140k rows, MotionNet batch 8: 3.34 and 3.53 ms in two runs against 3.59 as one chunk (the spread
// between runs is ~0.2 ms, so the gain is small); 5 chunks of 32k rows made the 140k-row batch-1
// frame slower (0.64 -> 0.68 ms: a fork-join and a copy launch a chunk). So one chunk up to 256k
// rows (3 MB), above that 8 chunks of at least 128k.
constexpr int64_t kOneChunkRows = 262144;
// $PRIORMOTION_STAGING_CHUNK_ROWS (read once) replaces it, for measurements: a huge value is one
// pack, then one copy; 0, a negative value or text keeps the default.
[[maybe_unused]] int64_t chunk_rows(int64_t rows) {
  static const int64_t fixed = [] {
    const char* v = std::getenv("PRIORMOTION_STAGING_CHUNK_ROWS");
    return v ? std::max<int64_t>(0, std::atoll(v)) : int64_t{0};
  }();
  if (fixed > 0) return fixed;
  return rows <= kOneChunkRows ? rows : std::max<int64_t>(kOneChunkRows / 2, (rows + 7) / 8);
}

// $PRIORMOTION_STAGING (read once): "points" keeps the pack-the-points path for every frame, for
// measurements; unset or anything else: cells where they apply.
[[maybe_unused]] bool stage_points() {
  static const bool yes = [] {
    const char* v = std::getenv("PRIORMOTION_STAGING");
    return v != nullptr && std::string(v) == "points";
  }();
  return yes;
}

// $PRIORMOTION_STAGING_TRACE=1 (read once), for measurements (tools/gpu_e2e_breakdown.py): the host
// time of each phase of the host-cells path, summed over calls and printed as a mean a call to
// stderr when the process exits. Where the pack's fixed cost goes (~40 us on the GPU hosts' 16
// threads beyond what its 1-thread time predicts). Unset: one branch a phase.
struct StagingTrace {
  static constexpr int kPhases = 6;
  static constexpr const char* kNames[kPhases] = {
      "argument checks", "grid checks (check_inputs)", "acquire the pinned buffer",
      "bin (cells_cpu: the fork-join)", "device buffer + copy enqueue", "mark enqueue (memset + kernel)"};
  double sum_us[kPhases] = {};
  int64_t calls = 0;
  ~StagingTrace() {
    if (calls == 0) return;
    std::fprintf(stderr, "staging trace: %lld calls of the host-cells path, mean host us a call:\n",
                 static_cast<long long>(calls));
    double total = 0;
    for (int i = 0; i < kPhases; ++i) {
      std::fprintf(stderr, "  %-34s %8.2f\n", kNames[i], sum_us[i] / calls);
      total += sum_us[i] / calls;
    }
    std::fprintf(stderr, "  %-34s %8.2f\n", "total", total);
  }
};
[[maybe_unused]] bool trace_on() {
  static const bool on = [] {
    const char* v = std::getenv("PRIORMOTION_STAGING_TRACE");
    return v != nullptr && std::string(v) == "1";
  }();
  return on;
}
[[maybe_unused]] StagingTrace& trace() {
  static StagingTrace t;
  return t;
}
// Phase boundaries of one call: mark(i) adds the time since the previous mark to phase i.
class TraceClock {
 public:
  TraceClock() : on_(trace_on()) { if (on_) last_ = std::chrono::steady_clock::now(); }
  void mark(int phase) {
    if (!on_) return;
    const auto now = std::chrono::steady_clock::now();
    trace().sum_us[phase] += std::chrono::duration<double, std::micro>(now - last_).count();
    last_ = now;
  }
  void done() { if (on_) ++trace().calls; }
 private:
  bool on_;
  std::chrono::steady_clock::time_point last_;
};

}  // namespace

std::vector<int64_t> grid_shape(int64_t B, int64_t T, const VoxelGrid& grid) {
  std::vector<int64_t> shape{B, T};
  for (int i = 0; i < 3; ++i)  // voxel_scatter_detail::check_inputs' D, in float64
    shape.push_back(static_cast<int64_t>(std::ceil(grid.extents[2 * i + 1] / grid.voxel_size[i]) -
                                         std::floor(grid.extents[2 * i] / grid.voxel_size[i])));
  return shape;
}

#if PRIORMOTION_WITH_CUDA
struct PointStaging::Impl {
  at::Tensor pinned;                          // uint8 page-locked bytes, grown as needed
  std::optional<at::cuda::CUDAEvent> copied;  // the last copy out of `pinned`

  // The pinned buffer, at least `bytes` long, once the previous frame's copy out of it is done.
  uint8_t* acquire(int64_t bytes) {
    if (copied) copied->synchronize();
    if (!pinned.defined() || pinned.numel() < bytes)
      pinned = at::empty({bytes + bytes / 4},  // headroom: clouds vary from frame to frame
                         at::TensorOptions().dtype(at::kByte).pinned_memory(true));
    return pinned.data_ptr<uint8_t>();
  }
  // After this frame's copies out of the buffer are queued on `stream`.
  void release(const at::cuda::CUDAStream& stream) {
    if (!copied) copied.emplace();
    copied->record(stream);
  }

  // The raw-points graph path (point_staging.h: stage_mapped): one mapped page-locked buffer, a
  // MappedCellsHeader then `capacity` int32 cells, read by the graph's prologue in place; and a
  // mapped word the prologue sets to the header's seq once it has read them.
  using Header = voxel_cells_detail::MappedCellsHeader;
  Header* mapped = nullptr;        // host address
  Header* mapped_dev = nullptr;    // the same memory, as the device sees it
  int64_t capacity = 0;            // cells it holds
  uint64_t generation = 0;         // bumped at each reallocation
  uint64_t* consumed = nullptr;    // host address of the prologue's flag
  uint64_t* consumed_dev = nullptr;
  at::Tensor done_blocks;          // the prologue's device counter (uint32)
  uint64_t seq = 0, launched_seq = 0;
  std::optional<at::cuda::CUDAEvent> launch_done;  // recorded after the last launch

  // Until the last launch's prologue has read the buffer: the flag, polled ~0.2 ms (in a frame
  // loop it is set long before), then the event after that launch (which also surfaces errors).
  void wait_consumed() {
    if (launched_seq == 0) return;
    const volatile uint64_t* flag = consumed;
    const auto t0 = std::chrono::steady_clock::now();
    while (*flag < launched_seq) {
      if (std::chrono::steady_clock::now() - t0 > std::chrono::microseconds(200)) {
        launch_done->synchronize();
        break;
      }
    }
  }
  // Room for `rows` cells (reallocated, with headroom, once the last launch is done with it).
  void reserve(int64_t rows, c10::Device device) {
    if (!done_blocks.defined())
      done_blocks = at::zeros({1}, at::TensorOptions().dtype(at::kInt).device(device));
    if (consumed == nullptr) {
      void* p = nullptr;
      C10_CUDA_CHECK(cudaHostAlloc(&p, 64, cudaHostAllocMapped));
      consumed = static_cast<uint64_t*>(p);
      *consumed = 0;
      void* d = nullptr;
      C10_CUDA_CHECK(cudaHostGetDevicePointer(&d, p, 0));
      consumed_dev = static_cast<uint64_t*>(d);
    }
    if (mapped != nullptr && rows <= capacity) return;
    wait_consumed();
    if (launch_done) launch_done->synchronize();  // nothing may still read the old buffer
    free_mapped();
    capacity = std::max<int64_t>(65536, rows + rows / 4);  // headroom: clouds vary
    void* p = nullptr;
    C10_CUDA_CHECK(cudaHostAlloc(&p, sizeof(Header) + static_cast<size_t>(capacity) * sizeof(int32_t),
                                 cudaHostAllocMapped));
    mapped = static_cast<Header*>(p);
    std::memset(mapped, 0, sizeof(Header));
    void* d = nullptr;
    C10_CUDA_CHECK(cudaHostGetDevicePointer(&d, p, 0));
    mapped_dev = static_cast<Header*>(d);
    ++generation;
  }
  void free_mapped() {
    if (mapped != nullptr) (void)cudaFreeHost(mapped);
    mapped = mapped_dev = nullptr;
    capacity = 0;
  }
};
PointStaging::~PointStaging() {
  if (!impl_) return;
  if (impl_->copied) impl_->copied->synchronize();  // the DMA may still read the buffer
  if (impl_->launch_done) impl_->launch_done->synchronize();  // the prologue may still read its own
  impl_->free_mapped();
  if (impl_->consumed != nullptr) (void)cudaFreeHost(impl_->consumed);
}
#else
struct PointStaging::Impl {};
PointStaging::~PointStaging() = default;
#endif

PointStaging::PointStaging() : impl_(std::make_unique<Impl>()) {}

namespace {

// voxelize's and stage_mapped's argument checks (one set of messages); returns the host rows.
int64_t check_samples(const std::vector<Sweeps>& samples, c10::Device device) {
  TORCH_CHECK(!samples.empty(), "samples must hold at least one sample of sweeps, got none");
  const size_t T = samples[0].size();
  TORCH_CHECK(T >= 1, "samples[0] must hold at least one sweep, got none");
  int64_t host_rows = 0;
  for (size_t b = 0; b < samples.size(); ++b) {
    TORCH_CHECK(samples[b].size() == T, "every sample must hold ", T, " sweeps like samples[0], "
                "samples[", b, "] holds ", samples[b].size());
    for (size_t t = 0; t < T; ++t) {
      const at::Tensor& p = samples[b][t];
      TORCH_CHECK(p.defined(), name(b, t), " is an undefined tensor");
      TORCH_CHECK(p.dim() == 2 && p.size(1) >= 3 && p.scalar_type() == at::kFloat, name(b, t),
                  " must be (N, >= 3) float32 points (x, y, z, ...), got ", describe(p));
      TORCH_CHECK(p.device().is_cpu() || p.device() == device, name(b, t),
                  " must be on the CPU or on ", device, ", got ", describe(p));
      if (p.device().is_cpu()) host_rows += p.size(0);
    }
  }
  return host_rows;
}

// Where every sweep and the poses are on the host: the sweeps in order and the (B*T, 4, 4) poses.
[[maybe_unused]] bool all_on_host(const std::vector<Sweeps>& samples, const std::optional<at::Tensor>& tf,
                 Sweeps& all, std::optional<at::Tensor>& poses) {
  if (tf && !tf->device().is_cpu()) return false;
  for (const Sweeps& s : samples)
    for (const at::Tensor& p : s)
      if (!p.device().is_cpu()) return false;
  all.clear();
  for (const Sweeps& s : samples) all.insert(all.end(), s.begin(), s.end());
  poses = tf ? std::optional<at::Tensor>(tf->flatten(0, 1)) : std::nullopt;
  return true;
}

}  // namespace

at::Tensor PointStaging::voxelize(const std::vector<Sweeps>& samples,
                                  const std::optional<at::Tensor>& transforms, c10::Device device,
                                  const VoxelGrid& grid, const at::Tensor& into) {
  TraceClock clock;
  [[maybe_unused]] const int64_t host_rows = check_samples(samples, device);
  const size_t T = samples[0].size();
  const int64_t B = static_cast<int64_t>(samples.size());
  std::optional<at::Tensor> tf = check_transforms(transforms, B, static_cast<int64_t>(T), device);
  // Every sweep of every sample in one voxel_scatter call: sweep b*T + t is frame t of sample b,
  // so its (B*T, ...) grid is the batch as a view (one dispatch and no stack copy, where a call per
  // sample took B of each and a copy of the B grids).
  const auto batch_grid = [&](const Sweeps& all) {
    const std::optional<at::Tensor> poses =
        tf ? std::optional<at::Tensor>(tf->flatten(0, 1)) : std::nullopt;
    at::Tensor g = scatter(all, poses, grid);
    std::vector<int64_t> shape{B, static_cast<int64_t>(T)};
    shape.insert(shape.end(), g.sizes().begin() + 1, g.sizes().end());
    return g.view(shape);
  };
  if (device.is_cpu()) {
    Sweeps all;
    for (const Sweeps& s : samples) all.insert(all.end(), s.begin(), s.end());
    return batch_grid(all);
  }
#if PRIORMOTION_WITH_CUDA
  c10::cuda::CUDAGuard guard(device);
  at::cuda::CUDAStream stream = at::cuda::getCurrentCUDAStream(device.index());
  // Every sweep on the host, the poses too: bin on the host, copy 4-byte cells (point_staging.h).
  bool host_cells = !stage_points() && host_rows > 0 && (!tf || tf->device().is_cpu());
  for (const Sweeps& s : samples)
    for (const at::Tensor& p : s) host_cells = host_cells && p.device().is_cpu();
  if (host_cells) {
    Sweeps all;
    for (const Sweeps& s : samples) all.insert(all.end(), s.begin(), s.end());
    const std::optional<at::Tensor> poses =
        tf ? std::optional<at::Tensor>(tf->flatten(0, 1)) : std::nullopt;
    const int64_t sweeps = static_cast<int64_t>(all.size());
    clock.mark(0);
    const auto g = voxel_scatter_detail::check_inputs(all, std::nullopt, sweeps, poses,
                                                      grid.voxel_size, grid.extents, at::kByte, "bev");
    host_cells = sweeps * g.cells - 1 <= std::numeric_limits<int32_t>::max();
    clock.mark(1);
    if (host_cells) {
      const int64_t bytes = host_rows * static_cast<int64_t>(sizeof(int32_t));
      void* host = impl_->acquire(bytes);
      clock.mark(2);
      voxel_cells_detail::cells_cpu(g, all, std::nullopt, poses, at::kInt, host);
      clock.mark(3);
      at::Tensor cells = at::empty({host_rows}, at::TensorOptions().dtype(at::kInt).device(device));
      C10_CUDA_CHECK(cudaMemcpyAsync(cells.data_ptr(), host, static_cast<size_t>(bytes),
                                     cudaMemcpyHostToDevice, stream));
      impl_->release(stream);
      clock.mark(4);
      const std::vector<int64_t> shape{B, static_cast<int64_t>(T), g.dim[0], g.dim[1], g.dim[2]};
      at::Tensor out;
      if (into.defined() && into.device() == device && into.element_size() == 1 &&
          into.is_contiguous() && into.sizes() == at::IntArrayRef(shape))
        out = into.view(at::kByte);
      else
        out = at::empty(shape, at::TensorOptions().dtype(at::kByte).device(device));
      voxel_cells_detail::mark_cells_cuda(cells, out);
      clock.mark(5);
      clock.done();
      return out;
    }
  }
  // One pinned buffer: x, y, z of every host sweep (float32, packed), then the host poses (float64,
  // 16-byte aligned); copied in chunks (chunk_rows) to one device buffer; views of it are the op's
  // inputs.
  const bool host_tf = tf.has_value() && tf->device().is_cpu();
  const int64_t point_bytes = host_rows * 3 * static_cast<int64_t>(sizeof(float));
  const int64_t tf_offset = (point_bytes + 15) / 16 * 16;
  const int64_t bytes = tf_offset + (host_tf ? tf->numel() * static_cast<int64_t>(sizeof(double)) : 0);
  at::Tensor dev;
  if (bytes > 0) {
    uint8_t* base = impl_->acquire(bytes);
    dev = at::empty({bytes}, at::TensorOptions().dtype(at::kByte).device(device));
    auto* dst = static_cast<uint8_t*>(dev.data_ptr());
    const std::vector<Segment> segs = host_segments(samples);
    const int64_t step = chunk_rows(host_rows);
    for (int64_t lo = 0; lo < host_rows; lo += step) {  // pack a chunk, then copy it while the
      const int64_t hi = std::min(host_rows, lo + step);  // next one is packed
      pack_xyz(segs, lo, hi, reinterpret_cast<float*>(base));
      const size_t off = static_cast<size_t>(lo) * 3 * sizeof(float);
      C10_CUDA_CHECK(cudaMemcpyAsync(dst + off, base + off,
                                     static_cast<size_t>(hi - lo) * 3 * sizeof(float),
                                     cudaMemcpyHostToDevice, stream));
    }
    if (host_tf) {
      std::memcpy(base + tf_offset, tf->data_ptr<double>(),
                  static_cast<size_t>(tf->numel()) * sizeof(double));
      C10_CUDA_CHECK(cudaMemcpyAsync(dst + tf_offset, base + tf_offset,
                                     static_cast<size_t>(bytes - tf_offset),
                                     cudaMemcpyHostToDevice, stream));
    }
    impl_->release(stream);
    if (host_tf)
      tf = dev.narrow(0, tf_offset, bytes - tf_offset).view(at::kDouble).view(tf->sizes());
  }
  at::Tensor packed = point_bytes > 0 ? dev.narrow(0, 0, point_bytes).view(at::kFloat).view({host_rows, 3})
                                      : at::Tensor();
  int64_t row0 = 0;
  Sweeps on_device;
  for (int64_t b = 0; b < B; ++b) {
    for (const at::Tensor& p : samples[b]) {
      if (!p.device().is_cpu()) {
        on_device.push_back(p);
      } else if (p.size(0) == 0) {
        on_device.push_back(at::empty({0, 3}, p.options().device(device)));
      } else {
        on_device.push_back(packed.narrow(0, row0, p.size(0)));
        row0 += p.size(0);
      }
    }
  }
  return batch_grid(on_device);
#else
  TORCH_CHECK(false, "raw points on ", device, ": this priormotion build has no CUDA (rebuild "
              "with PRIORMOTION_CUDA=1)");
#endif
}

bool PointStaging::stage_mapped(const std::vector<Sweeps>& samples,
                                const std::optional<at::Tensor>& transforms, c10::Device device) {
  const int64_t host_rows = check_samples(samples, device);
  const int64_t B = static_cast<int64_t>(samples.size()), T = static_cast<int64_t>(samples[0].size());
  const std::optional<at::Tensor> tf = check_transforms(transforms, B, T, device);
#if PRIORMOTION_WITH_CUDA
  Sweeps all;
  std::optional<at::Tensor> poses;
  if (!device.is_cuda() || stage_points() || host_rows == 0 || !all_on_host(samples, tf, all, poses))
    return false;
  const VoxelGrid grid;
  const int64_t sweeps = static_cast<int64_t>(all.size());
  const auto g = voxel_scatter_detail::check_inputs(all, std::nullopt, sweeps, poses,
                                                    grid.voxel_size, grid.extents, at::kByte, "bev");
  if (sweeps * g.cells - 1 > std::numeric_limits<int32_t>::max()) return false;
  c10::cuda::CUDAGuard guard(device);
  impl_->reserve(host_rows, device);
  impl_->wait_consumed();
  voxel_cells_detail::cells_cpu(g, all, std::nullopt, poses, at::kInt, impl_->mapped + 1);
  impl_->mapped->count = host_rows;
  impl_->mapped->seq = ++impl_->seq;
  return true;
#else
  (void)host_rows;
  (void)tf;
  return false;
#endif
}

uint64_t PointStaging::mapped_generation() const {
#if PRIORMOTION_WITH_CUDA
  return impl_->generation;
#else
  return 0;
#endif
}

void PointStaging::enqueue_prologue(const at::Tensor& grid, void* table) {
#if PRIORMOTION_WITH_CUDA
  TORCH_CHECK(impl_->mapped != nullptr, "PointStaging: enqueue_prologue before stage_mapped");
  voxel_cells_detail::mark_mapped_cells_cuda(impl_->mapped_dev, grid, table,
                                             reinterpret_cast<unsigned int*>(impl_->done_blocks.data_ptr()),
                                             impl_->consumed_dev);
#else
  (void)grid;
  (void)table;
  TORCH_CHECK(false, "PointStaging: this priormotion build has no CUDA");
#endif
}

void PointStaging::set_table(const std::array<void*, 5>& to) {
#if PRIORMOTION_WITH_CUDA
  TORCH_CHECK(impl_->mapped != nullptr, "PointStaging: set_table before stage_mapped");
  for (int i = 0; i < 5; ++i) impl_->mapped->table[i] = reinterpret_cast<uint64_t>(to[i]);
#else
  (void)to;
#endif
}

void PointStaging::launched() {
#if PRIORMOTION_WITH_CUDA
  if (!impl_->launch_done) impl_->launch_done.emplace();
  impl_->launch_done->record(at::cuda::getCurrentCUDAStream());
  impl_->launched_seq = impl_->seq;
#endif
}

}  // namespace priormotion::engine
