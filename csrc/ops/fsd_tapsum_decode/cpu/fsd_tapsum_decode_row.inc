// SPDX-License-Identifier: Apache-2.0
// fsd_tapsum_decode's pass over one low-resolution row, included by fsd_tapsum_decode_kernel.cpp
// once per vector width with PM_TAPSUM_ISA (fsd_vec_isa.h: Scalar, Avx2 or Avx512),
// PM_TAPSUM_TARGET (its target attribute, empty for Scalar), PM_TAPSUM_ROW and PM_TAPSUM_PIXEL
// (the functions' names) defined; it undefines them.
//
// Row i of one step's (h, w, 9*C) sums map: per low-resolution pixel (i, j), the 9 class values
// E[cy][cx][c] (the conv3x3 of the upsampled map for each phase class, the rule of
// fsd_tapsum_decode.h along x first, then along y over those values) go to the float scratch
// e (9 * Cp floats), then each of the s*s output pixels of the cell takes its class:
// out[k] = bias[k] + sum_c weight[k, c] relu(E[c] + base[c]), lane-wise partial sums over c then
// the horizontal sum (Scalar: c in order). The cell's rows i-1, i, i+1 of the sums are read once
// per cell (they stay in cache across the row), its base and output pixels once.
// Block (ty, tx) of the sums at low-resolution (r, col), lanes c..c+n; 0 outside the map (the
// convolution's zero padding).
#define PM_TAPSUM_M(ty, tx, r, col)                                      \
  (((r) < 0 || (r) >= p.h || (col) < 0 || (col) >= p.w)                  \
       ? Isa::zero()                                                     \
       : Isa::load(smap + ((r) * p.w + (col)) * SC + ((ty) * 3 + (tx)) * C + c, n))

// Output channels k0 .. k0+NK-1 of one output pixel: out[k] = bias[k] + sum_c weight[k, c]
// relu(E[c] + base[c]), lane-wise partial sums over c, then the horizontal sum (Scalar: c in
// order). NK is a compile-time count so the accumulators stay in registers: with a run-time count
// (K in chunks of 8) GCC kept them on the stack, each fma a store and a reload, and the pass ran
// 0.89 ms a step at PriorMotion's shapes against fsd_decode's 0.32 (2 threads, fp32).
template <int NK, typename T>
PM_TAPSUM_TARGET PM_TAPSUM_ALWAYS_INLINE inline void PM_TAPSUM_PIXEL(const Params& p, const float* ep,
                                                                     const T* bp, T* op, int64_t k0) {
  using Isa = PM_TAPSUM_ISA;
  using V = typename Isa::V;
  constexpr int64_t L = Isa::kLanes;
  const int64_t C = p.C, HW = p.H * p.W;
  const float* wt = p.wt + k0 * C;
  V acc[NK];
  for (int k = 0; k < NK; ++k) acc[k] = Isa::zero();
  for (int64_t c = 0; c < C; c += L) {
    const int64_t n = std::min(L, C - c);
    const V v = Isa::relu(Isa::add(Isa::load(ep + c, n), Isa::load(bp + c, n)));
    for (int k = 0; k < NK; ++k) acc[k] = Isa::fma(Isa::load(wt + k * C + c, n), v, acc[k]);
  }
  for (int k = 0; k < NK; ++k) op[(k0 + k) * HW] = static_cast<T>(p.bias[k0 + k] + Isa::sum(acc[k]));
}

template <typename T, typename S>
PM_TAPSUM_TARGET void PM_TAPSUM_ROW(const Params& p, const S* smap, const T* bmap, T* omap,
                                    int64_t i, float* e) {
  using Isa = PM_TAPSUM_ISA;
  using V = typename Isa::V;
  constexpr int64_t L = Isa::kLanes;
  using fsd_tapsum_decode_detail::kAfter;
  using fsd_tapsum_decode_detail::kAll;
  using fsd_tapsum_decode_detail::kBefore;
  const int64_t C = p.C, Cp = p.Cp, SC = 9 * C, HW = p.H * p.W;
  for (int64_t j = 0; j < p.w; ++j) {
    for (int64_t c = 0; c < C; c += L) {
      const int64_t n = std::min(L, C - c);
      // Along x first: xs[q][cx] is class cx of the y-type tys[q] maps at row rs[q] (the five
      // (type, row) pairs the y pass below reads). No lambdas here: a lambda does not inherit
      // the function's target attribute, so the ISA's always-inline members would not inline.
      const int tys[5] = {kAll, kBefore, kBefore, kAfter, kAfter};
      const int64_t rs[5] = {i, i - 1, i, i + 1, i};
      V xs[5][3];
      for (int q = 0; q < 5; ++q) {
        const int ty = tys[q];
        const int64_t r = rs[q];
        const V a = PM_TAPSUM_M(ty, kAll, r, j);
        xs[q][kAll] = a;
        xs[q][kBefore] =
            Isa::add(a, Isa::sub(PM_TAPSUM_M(ty, kBefore, r, j - 1),
                                 PM_TAPSUM_M(ty, kBefore, r, j)));
        xs[q][kAfter] =
            Isa::add(a, Isa::sub(PM_TAPSUM_M(ty, kAfter, r, j + 1), PM_TAPSUM_M(ty, kAfter, r, j)));
      }
      for (int cx = 0; cx < 3; ++cx) {  // then along y
        const V a = xs[0][cx];
        Isa::store(e + (kAll * 3 + cx) * Cp + c, a);
        Isa::store(e + (kBefore * 3 + cx) * Cp + c, Isa::add(a, Isa::sub(xs[1][cx], xs[2][cx])));
        Isa::store(e + (kAfter * 3 + cx) * Cp + c, Isa::add(a, Isa::sub(xs[3][cx], xs[4][cx])));
      }
    }
    for (int64_t qy = 0; qy < p.s; ++qy) {
      const int cy = fsd_tapsum_decode_detail::phase_class(qy, p.s);
      const int64_t Y = p.s * i + qy;
      for (int64_t qx = 0; qx < p.s; ++qx) {
        const int cx = fsd_tapsum_decode_detail::phase_class(qx, p.s);
        const int64_t X = p.s * j + qx;
        const float* ep = e + (cy * 3 + cx) * Cp;
        const T* bp = bmap + (Y * p.W + X) * C;
        T* op = omap + Y * p.W + X;
        int64_t k0 = 0;
        for (; k0 + kMaxVecK <= p.K; k0 += kMaxVecK) PM_TAPSUM_PIXEL<kMaxVecK>(p, ep, bp, op, k0);
        switch (p.K - k0) {  // the rest, each count with its accumulators in registers
          case 1: PM_TAPSUM_PIXEL<1>(p, ep, bp, op, k0); break;
          case 2: PM_TAPSUM_PIXEL<2>(p, ep, bp, op, k0); break;
          case 3: PM_TAPSUM_PIXEL<3>(p, ep, bp, op, k0); break;
          case 4: PM_TAPSUM_PIXEL<4>(p, ep, bp, op, k0); break;
          case 5: PM_TAPSUM_PIXEL<5>(p, ep, bp, op, k0); break;
          case 6: PM_TAPSUM_PIXEL<6>(p, ep, bp, op, k0); break;
          case 7: PM_TAPSUM_PIXEL<7>(p, ep, bp, op, k0); break;
          default: break;
        }
      }
    }
  }
}
#undef PM_TAPSUM_M
#undef PM_TAPSUM_ISA
#undef PM_TAPSUM_TARGET
#undef PM_TAPSUM_ROW
#undef PM_TAPSUM_PIXEL
