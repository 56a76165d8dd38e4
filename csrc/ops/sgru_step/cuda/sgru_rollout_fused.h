// SPDX-License-Identifier: Apache-2.0
// sgru_rollout's fused CUDA path: the whole rollout (every step's two 3x3 convolutions of h and
// both gate passes) in one persistent, cooperatively launched kernel, for fp16/bf16 and hid 64 (the
// design's DSpG). The per-step path (sgru_step_kernel.cu: cuDNN convolutions between our gate
// passes) launches 4 dependent kernels a step, each a few microseconds of mostly fill and drain at
// 64 x 64; here each CTA keeps its share of the weights in shared memory for all steps and the
// steps are separated by grid-wide barriers instead of launches. Semantics are sgru_rollout's;
// the only numeric difference is that the convolutions' fp32 sums are not rounded to the storage
// dtype before the z terms are added (the per-step path stores them in fp16/bf16 buffers).
#pragma once

#include <cuda_runtime.h>

#include <cstdint>

#include "ops/sgru_step/sgru_step.h"

namespace priormotion::sgru_cuda {

constexpr int kFusedHid = 64;

// Every activation channels-last (B, H, W, C), dense except the z terms, whose pixels may be
// gz_stride / cz_stride elements apart (channel slices of one (B, H, W, 192) map: the engine
// computes both terms as one convolution); the weights are the h halves of the gate and candidate
// convolutions, channels-last (out, 3, 3, hid); every pointer 16-byte aligned, both strides
// multiples of 8.
struct FusedRolloutArgs {
  const void* h0;      // (B, H, W, 64)
  const void* gz;      // (B, H, W, >= 128) the gate z term (+ bias), channels [u | r]
  const void* cz;      // (B, H, W, >= 64) the candidate z term (+ bias)
  const void* wg;      // (128, 3, 3, 64)
  const void* wc;      // (64, 3, 3, 64)
  void* out;           // (steps, B, H, W, 64): step t's state, which step t + 1 reads as h
  void* rh;            // scratch (B, H, W, 64): reset * h of the current step
  float* u;            // scratch (B, H, W, 64): the update gate of the current step
  // One counter, zero at launch (the launcher clears it on the stream). With grid barriers each
  // CTA adds 1 after every phase (the last phase too), so step t is complete once it reads
  // 2 * (t + 1) * gridDim.x: a kernel started beside the rollout (it allows programmatic
  // dependent launch once all its CTAs run) can consume the steps as they finish.
  unsigned* barrier;
  // nullptr: grid barriers between the phases; else barrier + 1, 2 per 8 x 8 tile ([tile][half],
  // cleared with the counter): phases wait only for the neighbour tiles they depend on.
  unsigned* flags;
  int batch, height, width, steps;
  int gz_stride, cz_stride;  // elements from one pixel of gz / cz to the next (128 / 64 if dense)
  int lean_barrier = 1;      // the two-barrier kernel's grid barriers in their lean form (below)
};

// The two-barrier kernel's grid barriers arrive with one red.release and drop the fence after
// their acquire poll (grid_barrier, sgru_rollout_common.cuh): the same bits, and PriorMotion's
// replay ~16 us faster (H100, session 34: 9 of 12 in-process rounds). $PRIORMOTION_SGRU_BARRIER=
// fenced (read at each launch) keeps the fence, add, poll, fence form.
bool lean_barrier_requested();

// $PRIORMOTION_SGRU_SYNC=neighbors (read at each launch): per-tile flags instead of grid barriers
// (FusedRolloutArgs::flags). Unset or anything else: grid barriers. The same bits, tests pass and
// compute-sanitizer is clean, but slower on an H200 (252.6 against 242.8 us for 20 steps at 64 x 64,
// session 24): the phases stay latency-bound, so the waiting moved rather than shrank. Opt-in.
bool neighbour_sync_requested();

// $PRIORMOTION_SGRU_FUSED=0 turns the fused path off (the per-step path runs instead).
bool fused_rollout_requested();

// The grid the fused kernel runs on for this problem on `device` (even: two CTAs per 8 x 8 tile,
// at most as many as are co-resident), or 0 where it cannot run there (no cooperative launch, too
// little shared memory, compute capability below 8.0).
int fused_rollout_grid(bool bf16, int device, int64_t batch, int64_t height, int64_t width);

// Clears a.barrier (and a.flags) and launches on `stream` (capturable: a memset node and a cooperative kernel
// node).
void launch_fused_rollout(const FusedRolloutArgs& a, bool bf16, sgru_step_detail::Candidate act,
                          int grid, cudaStream_t stream);

// $PRIORMOTION_SGRU_PHASES=1 (read at each launch; opt-in: written in session 32 without a GPU):
// the rollout with one grid barrier a step (sgru_rollout_one_barrier.cu: each tile's CTAs as a
// 2-CTA cluster trading r * h through distributed shared memory; a.rh, a.u and a.flags unused).
// Its grid (2 x the co-resident clusters, at most 2 per tile), or 0 where it cannot run (before
// sm_90, no cooperative launch, too little shared memory); then the two-barrier kernel runs.
bool one_barrier_requested();
int one_barrier_grid(bool bf16, int device, int64_t batch, int64_t height, int64_t width);
void launch_one_barrier_rollout(const FusedRolloutArgs& a, bool bf16, sgru_step_detail::Candidate act,
                                int grid, cudaStream_t stream);

}  // namespace priormotion::sgru_cuda
