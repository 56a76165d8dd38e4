// SPDX-License-Identifier: Apache-2.0
// The fp32 SGRU step with Winograd convolutions, fused with the z terms and the gate math.
//
// Why: in fp32 the two direct 3x3 convolutions of a step (906 MFLOP at the design shape) already run
// near the FMA peak of the 2 cores in oneDNN, so only fewer multiplies make the step faster.
// common/winograd_f32.h explains the method (F(4x4, 3x3) by default) and its matrices; the
// transforms and GEMMs are common/winograd_core.inc, shared with ops/conv3x3_winograd.
//
// Blocking: tiles (b, ty, tx) in row-major order, kTiles per block (16 for F(4x4): one tile row of
// a 64 x 64 map; 24 for F(2x2)). Per block, on one thread:
//   1. input transform: V[f][t][k] (36 x 16 x hid floats for F(4x4), 147 KB at hid 64)
//   2. for each f: M[f] (tiles x Cout) = V[f] (tiles x hid) . U[f] (hid x Cout), U the weights
//      transformed once and cached by the caller; U[f] (32 KB for the gate at hid 64) stays in L1
//      across the block's row blocks, all of U (1.2 MB gate, 0.6 MB candidate for F(4x4)) in L2
//   3. output transform of each tile, fused with the epilogue: + z, then
//        gate pass:      u = sigmoid(G_u) -> u buffer, rh = sigmoid(G_r) * h -> rh buffer
//        candidate pass: h' = h + u * (act(C) - h) -> out
// so V and M (147 + 295 KB) never leave L2 and G/C never exist as whole maps. The candidate pass
// needs rh of the neighbouring tiles (3x3 halo), so the step is two passes over the blocks
// (at::parallel_for each, a join between): rh and u (1 MB each at the design shape) stay in L2/L3.
// GEMM: a register-blocked micro-kernel, 6 tiles x 64 output channels on AVX-512 (24 accumulators)
// or 6 x 16 on AVX2 (12 of its 16 registers), the V values broadcast from memory, U rows loaded
// once per k; it runs near the FMA peak (about the rate of oneDNN's direct convolution), so the 4x
// fewer multiplies are ~4x less GEMM time. The kernels are winograd_f32_kernels.inc, compiled once
// per vector width (16 lanes AVX-512, 8 lanes AVX2); the caller picks the width (StepArgs::isa).
// Where the time goes (F(4x4), design shape, one thread, perf): the GEMMs ~65 %, the output
// transforms with the gate math ~25 %, the input transforms ~8 %.
//
// Non-finite values: the transforms mix all inputs of a tile, so one inf or NaN would reach the
// whole tile (inf - inf = NaN) instead of its 3x3 neighbourhood. The output transforms check
// what they produce (a non-finite input always makes some of it non-finite); on any non-finite
// value step() returns false and the caller recomputes the step with the direct convolutions, so inf/NaN
// propagate exactly as in the reference. (Non-finite transformed weights are refused up front.)
#include "ops/sgru_step/cpu/winograd_f32.h"

#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <utility>
#include <vector>

#if defined(__x86_64__)
#include "common/winograd_isa.h"
#include "ops/sgru_step/cpu/sgru_math_avx2.h"
#include "ops/sgru_step/cpu/sgru_math_avx512.h"
#endif

namespace priormotion::sgru_winograd {

#if !defined(__x86_64__)
bool step(const StepArgs&) { return false; }
#else

namespace {
using sgru_step_detail::Candidate;
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

// The two vector widths (common/winograd_isa.h, whose relu the candidate uses) with the gate math
// of sgru_math_avx512.h and sgru_math_avx2.h (the same polynomials, see there).
struct Avx512 : winograd::Avx512 {
  static PM_AVX512_INLINE V sigmoid(V x) { return sgru_avx512::sigmoid16<false>(x); }
  static PM_AVX512_INLINE V tanh(V x) { return sgru_avx512::tanh16<false>(x); }
};
struct Avx2 : winograd::Avx2 {
  static PM_AVX2_INLINE V sigmoid(V x) { return sgru_avx2::sigmoid8<false>(x); }
  static PM_AVX2_INLINE V tanh(V x) { return sgru_avx2::tanh8<false>(x); }
};

#define PM_WG_ISA Avx512
#define PM_WG_TARGET PM_AVX512
#define PM_WG_INLINE PM_AVX512_INLINE
#define PM_WG_NS avx512_kernels
#include "ops/sgru_step/cpu/winograd_f32_kernels.inc"
#define PM_WG_ISA Avx2
#define PM_WG_TARGET PM_AVX2_TARGET
#define PM_WG_INLINE PM_AVX2_INLINE
#define PM_WG_NS avx2_kernels
#include "ops/sgru_step/cpu/winograd_f32_kernels.inc"

#pragma GCC diagnostic pop
}  // namespace

bool step(const StepArgs& a) {
  TORCH_CHECK(eligible_hid(a.hid), "sgru_step: Winograd path called with hid = ", a.hid);
  if (a.isa == Width::kAvx512)
    return a.tile == Tile::k4 ? avx512_kernels::step_with<winograd::F4>(a)
                              : avx512_kernels::step_with<winograd::F2>(a);
  return a.tile == Tile::k4 ? avx2_kernels::step_with<winograd::F4>(a)
                              : avx2_kernels::step_with<winograd::F2>(a);
}
#endif  // __x86_64__

}  // namespace priormotion::sgru_winograd
