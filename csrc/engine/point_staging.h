// SPDX-License-Identifier: Apache-2.0
// Raw LiDAR points -> the engines' input grid, on the engine's device, with the least host work.
//
// A frame from raw points is 5 host arrays of ~30k points each (~2.8 MB as (N, 5) float32). Done
// one array at a time from Python (convert, pin, copy, launch, per sweep) that costs ~0.7 ms on an
// H100 host, as much as the whole MotionNet graph replay. PointStaging does it in one pass over the
// host sweeps of every sample: priormotion::voxel_cells' CPU kernel bins each point on the host
// (the same arithmetic as every voxel_scatter kernel, bit for bit) and writes its int32 cell offset
// in the (B * T, X, Y, Z) grid, or -1, into one reusable page-locked buffer: 4 bytes a point
// where the points themselves would be 12. Then one asynchronous host-to-device copy on the
// current stream, and one mark kernel (voxel_cells_detail::mark_cells_cuda) that clears the grid
// and sets its cells, straight into the engine's CUDA-graph input when the caller passes it.
// Nothing waits for the GPU, except that the pinned buffer is reused only once the previous
// frame's copy out of it is done (an event; that copy is the first thing the previous frame ran,
// so in a frame loop the wait is normally zero).
//
// Otherwise (a sweep or the poses already on the device, offsets beyond int32, or
// $PRIORMOTION_STAGING=points, kept for measurements): the x, y, z columns of the host sweeps are
// packed into the pinned buffer (12 bytes a point, the host poses after them), copied, and binned
// on the device by one priormotion::voxel_scatter over all B * T sweeps, device sweeps in place.
// On the CPU: the same one voxel_scatter call. Semantics are exactly pm.voxelize's with the
// default grid either way: points outside the grid, and points with NaN or infinite coordinates,
// are dropped.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/core/Device.h>

#include <array>
#include <memory>
#include <optional>
#include <vector>

namespace priormotion::engine {

using Sweeps = std::vector<at::Tensor>;  // T (N_t, >= 3) float32 point arrays, oldest first

// MotionNet's grid: 0.25 x 0.25 x 0.4 m voxels over [-32, 32] x [-32, 32] x [-3, 2] m, i.e.
// 256 x 256 x 13 cells (priormotion_rt.ops.voxel_scatter.DEFAULT_VOXEL_SIZE / DEFAULT_EXTENTS).
struct VoxelGrid {
  std::vector<double> voxel_size{0.25, 0.25, 0.4};
  std::vector<double> extents{-32.0, 32.0, -32.0, 32.0, -3.0, 2.0};
};

// (B, T, X, Y, Z) of the grid: (B, T, 256, 256, 13) for the default one.
std::vector<int64_t> grid_shape(int64_t B, int64_t T, const VoxelGrid& grid = {});

class PointStaging {
 public:
  PointStaging();
  ~PointStaging();  // waits for a copy still reading the pinned buffer
  PointStaging(const PointStaging&) = delete;
  PointStaging& operator=(const PointStaging&) = delete;

  // samples: B >= 1 samples of the same number T >= 1 of sweeps, each (N, >= 3) float32 on the
  // CPU or on `device` (N may be 0); transforms: none, or (B, T, 4, 4) (or (T, 4, 4) when B = 1)
  // floating poses of each sweep into the current frame, on the CPU (checked finite) or on
  // `device` (not checked: that would wait for the GPU; a non-finite pose drops its sweep's
  // points). Returns the (B, T, X, Y, Z) uint8 occupancy grid on `device`, written by work queued
  // on the current stream. Not thread-safe: the owning engine's mutex serialises it.
  // into: none, or a contiguous 1-byte (B, T, X, Y, Z) tensor on `device` to write the grid into
  // (returned, viewed as uint8) when the host-binning path runs; otherwise a fresh grid.
  at::Tensor voxelize(const std::vector<Sweeps>& samples, const std::optional<at::Tensor>& transforms,
                      c10::Device device, const VoxelGrid& grid = {},
                      const at::Tensor& into = at::Tensor());

  // The raw-points graph path (FrameRunner::run_points, CUDA): the frame's staging as part of its
  // CUDA graph, so that a frame costs the host the binning and one graph launch. Measured on the
  // H200 host (session 25, $PRIORMOTION_STAGING_TRACE): of voxelize's ~105 us of host time at 16
  // threads, the binning was 48 us and the CUDA calls around it (the event wait, the copy, the
  // memset and the mark launch) ~55 us.
  // stage_mapped bins the host sweeps into a mapped page-locked buffer (the header and cells of
  // voxel_cells_detail::MappedCellsHeader) and returns true; false (nothing done) where the
  // host-cells path of voxelize does not apply: a sweep or the poses on the device, no host rows,
  // offsets beyond int32, $PRIORMOTION_STAGING=points. The same checks and messages as voxelize.
  // Before it writes the buffer it waits until the last launch's prologue has read it: a flag the
  // prologue writes to host memory (no CUDA call), or after ~0.2 ms of polling an event recorded
  // after that launch.
  bool stage_mapped(const std::vector<Sweeps>& samples, const std::optional<at::Tensor>& transforms,
                    c10::Device device);
  // Changes whenever the mapped buffer is reallocated (a frame with more rows than it holds):
  // graphs that hold its address must be captured again.
  uint64_t mapped_generation() const;
  // Queues on the current stream (capturable: every address is fixed): grid = 0, then the staged
  // cells marked in it, and table (5 device pointers, or null) = the staged output pointers.
  void enqueue_prologue(const at::Tensor& grid, void* table);
  // The output pointers the next prologue copies into its table (host memory: no CUDA call).
  void set_table(const std::array<void*, 5>& to);
  // After the launch that runs the prologue, on the current stream: the next stage_mapped waits
  // for it.
  void launched();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace priormotion::engine
