// SPDX-License-Identifier: Apache-2.0
// The fp32 SGRU step with both 3x3 convolutions as Winograd F(4x4, 3x3) (winograd_f32.cpp explains
// the method, the blocking and the error). x86-64 with AVX-512 or AVX2: the caller
// (sgru_step_kernel.cpp) decides eligibility (eligible_hid() below, plus its own CPU checks, which
// pick the width) and falls back to the direct path.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>

#include "common/winograd_f32.h"
#include "ops/sgru_step/sgru_step.h"

namespace priormotion::sgru_winograd {

// hid channels that the kernels handle: whole 16-lane vectors, and few enough that a block's
// transformed tiles and one frequency's weights stay in L2 / L1 (see winograd_f32.cpp).
inline bool eligible_hid(int64_t hid) { return hid % 16 == 0 && hid >= 16 && hid <= 128; }

// The tile sizes and vector widths (common/winograd_f32.h).
using winograd::Tile;
using winograd::Width;

// w (Cout, Cin_total, 3, 3) float32, input channels [c0, c1) -> U (F, c1 - c0, Cout) float32
// (common/winograd_f32.h: transform_weight). Undefined tensor when a transformed weight is not
// finite (the caller then uses the direct path).
using winograd::transform_weight;

// One step on dense NHWC float32 buffers (P = B*H*W pixels):
//   h (P, hid), gate_z (P, 2*hid), cand_z (P, hid), ug = transform_weight(gate, tile) (F, hid,
//   2*hid), uc = transform_weight(cand, tile) (F, hid, hid); scratch rh and u (P, hid); out (P, hid).
// Returns false (out unspecified) when a non-finite value entered or left a convolution: the
// Winograd transforms spread inf/NaN over whole tiles, so the caller recomputes that step with
// the direct convolutions, whose inf/NaN propagation is the reference's.
struct StepArgs {
  int64_t batch, height, width, hid;
  const float* h;
  const float* gate_z;
  const float* cand_z;
  const float* ug;
  const float* uc;
  float* rh;
  float* u;
  float* out;
  sgru_step_detail::Candidate act;
  Tile tile;
  Width isa;  // the vector width to run (not the image width above)
};
bool step(const StepArgs& a);

}  // namespace priormotion::sgru_winograd
