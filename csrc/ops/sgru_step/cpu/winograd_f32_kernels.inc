// SPDX-License-Identifier: Apache-2.0
// The Winograd step's vector kernels (winograd_f32.cpp explains the blocking and the error),
// included by winograd_f32.cpp once per vector width with these defined (it undefines them):
//   PM_WG_ISA     the width's struct (winograd_f32.cpp: common/winograd_isa.h's Avx512 or Avx2 plus
//                 the gate math: sigmoid, tanh)
//   PM_WG_TARGET  its target attribute; PM_WG_INLINE the same, always inlined
//   PM_WG_NS      the namespace the kernels land in (step_with<F4 or F2> is the entry)
// The shared pieces (transforms, GEMMs) are common/winograd_core.inc, included below.
namespace PM_WG_NS {
using Isa = PM_WG_ISA;
using V = Isa::V;
constexpr int kL = Isa::kLanes;
constexpr int kNV = Isa::kNV;
#include "common/winograd_core.inc"

// Output transforms and epilogue of one tile (top-left output pixel (b, oy, ox)), output channels
// [c0, c1). y = A^T m A from m[f] = M[f * mstride] per kL channels (m A through a stack buffer, as
// in input_tile), then per valid pixel with G or C = z + y:
//   kPart 0 (gate, channels [0, hid)):      u = sigmoid(G) -> a.u
//   kPart 1 (gate, channels [hid, 2 hid)):  rh = sigmoid(G) h -> a.rh
//   kPart 2 (candidate, [0, hid)):           out = h + u (act(C) - h)
// Returns whether any of the transform's outputs (all m^2 pixels, inside the image or not) is not
// finite: the one check of the pass for inf/NaN inputs, weights or overflow (see input_tile).
template <typename S, int kPart, Candidate kAct>
PM_WG_TARGET bool output_part(const StepArgs& a, const winograd::Geometry& g, const float* m,
                              int64_t mstride, int64_t b, int64_t oy, int64_t ox) {
  constexpr int kA = S::kA, kM = S::kM;
  const int64_t hid = a.hid;
  const int rows = static_cast<int>(std::min<int64_t>(kM, g.H - oy));
  const int cols = static_cast<int>(std::min<int64_t>(kM, g.W - ox));
  const int64_t c0 = kPart == 1 ? hid : 0;
  alignas(64) float t[kA][kM][kL];  // t[i] = (m A) row i
  unsigned bad = 0;
  for (int64_t c = 0; c < hid; c += kL) {
    rows_times_a<S>(m + c0 + c, mstride, t);
    for (int jj = 0; jj < kM; ++jj) {
      V y[kM];
      column_at<S>(t, jj, y);
      for (int ii = 0; ii < kM; ++ii) bad |= Isa::non_finite(y[ii]);
      if (jj >= cols) continue;
      for (int ii = 0; ii < rows; ++ii) {
        const int64_t p = (b * g.H + oy + ii) * g.W + ox + jj;
        if constexpr (kPart < 2) {
          const V s = Isa::sigmoid(Isa::add(Isa::loadu(a.gate_z + p * 2 * hid + c0 + c), y[ii]));
          if constexpr (kPart == 0)
            Isa::storeu(a.u + p * hid + c, s);
          else
            Isa::storeu(a.rh + p * hid + c, Isa::mul(s, Isa::loadu(a.h + p * hid + c)));
        } else {
          const V x = Isa::add(Isa::loadu(a.cand_z + p * hid + c), y[ii]);
          const V cv = kAct == Candidate::kTanh ? Isa::tanh(x) : Isa::relu(x);
          const V hv = Isa::loadu(a.h + p * hid + c);
          const V uv = Isa::loadu(a.u + p * hid + c);
          Isa::storeu(a.out + p * hid + c, Isa::fmadd(uv, Isa::sub(cv, hv), hv));
        }
      }
    }
  }
  return bad != 0;
}

template <typename S, bool kGate, Candidate kAct>
bool output_tile(const StepArgs& a, const winograd::Geometry& g, const float* m, int64_t mstride, int64_t b,
                 int64_t oy, int64_t ox) {
  if constexpr (kGate) {
    const bool bad_u = output_part<S, 0, kAct>(a, g, m, mstride, b, oy, ox);
    return output_part<S, 1, kAct>(a, g, m, mstride, b, oy, ox) || bad_u;
  }
  return output_part<S, 2, kAct>(a, g, m, mstride, b, oy, ox);
}

// One pass over all blocks: the gate convolution (kGate, input h) or the candidate one (input rh).
template <typename S, bool kGate, Candidate kAct>
bool pass(const StepArgs& a, const winograd::Geometry& g) {
  constexpr int kM = S::kM, kF = S::kF, kTiles = S::kTiles;
  const int64_t K = a.hid, N = kGate ? 2 * a.hid : a.hid;
  const float* src = kGate ? a.h : a.rh;
  const float* U = kGate ? a.ug : a.uc;
  // +16 floats: the kF slices of a block are not 4 KiB apart (L1 set conflicts on the stores).
  const int64_t vstride = kTiles * K + 16, mstride = kTiles * N + 16;
  const int64_t blocks = (g.tiles + kTiles - 1) / kTiles;
  std::atomic<bool> bad{false};
  // Blocks are handed out one at a time from a shared counter rather than in fixed ranges: on a
  // shared host a thread that loses its core for a while then costs the pass only the blocks it
  // holds, not half of them (the join at the end of the pass waits for the slowest thread).
  std::atomic<int64_t> next{0};
  const int64_t workers = std::min<int64_t>(at::get_num_threads(), blocks);
  at::parallel_for(0, workers, 1, [&](int64_t, int64_t) {
    float* Vb = winograd::thread_scratch(static_cast<size_t>(kF * (vstride + mstride)));
    float* M = Vb + kF * vstride;
    bool local_bad = false;
    for (int64_t blk; (blk = next.fetch_add(1, std::memory_order_relaxed)) < blocks;) {
      const int64_t t0 = blk * kTiles, nt = std::min<int64_t>(kTiles, g.tiles - t0);
      for (int64_t s = 0; s < nt; ++s) {
        const int64_t t = t0 + s, tx = t % g.tiles_x, ty = (t / g.tiles_x) % g.tiles_y,
                      b = t / (g.tiles_x * g.tiles_y);
        input_tile<S>(src + b * g.H * g.W * K, g, K, ty * kM - 1, tx * kM - 1, Vb + s * K,
                      vstride);
      }
      block_gemm<S>(Vb, vstride, U, M, mstride, nt, K, N);
      for (int64_t s = 0; s < nt; ++s) {
        const int64_t t = t0 + s, tx = t % g.tiles_x, ty = (t / g.tiles_x) % g.tiles_y,
                      b = t / (g.tiles_x * g.tiles_y);
        local_bad |= output_tile<S, kGate, kAct>(a, g, M + s * N, mstride, b, ty * kM, tx * kM);
      }
    }
    if (local_bad) bad.store(true, std::memory_order_relaxed);
  });
  return !bad.load();
}

template <typename S>
bool step_with(const StepArgs& a) {
  const winograd::Geometry g = winograd::geometry(a.batch, a.height, a.width, S::kM);
  if (g.tiles == 0) return true;
  if (!pass<S, true, Candidate::kTanh>(a, g)) return false;
  if (a.act == Candidate::kTanh) return pass<S, false, Candidate::kTanh>(a, g);
  return pass<S, false, Candidate::kRelu>(a, g);
}
}  // namespace PM_WG_NS

#undef PM_WG_ISA
#undef PM_WG_TARGET
#undef PM_WG_INLINE
#undef PM_WG_NS
