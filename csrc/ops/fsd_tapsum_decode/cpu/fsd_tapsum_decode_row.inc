// SPDX-License-Identifier: Apache-2.0
// fsd_tapsum_decode's pass over one low-resolution row, included by fsd_tapsum_decode_kernel.cpp
// once per vector width with PM_TAPSUM_ISA (fsd_vec_isa.h: Scalar, Avx2 or Avx512),
// PM_TAPSUM_TARGET (its target attribute, empty for Scalar), PM_TAPSUM_ROW and PM_TAPSUM_BLOCK
// (the functions' names) defined; it undefines them.
//
// Row i of one step's (h, w, 9*C) sums map, in two passes:
// 1. per low-resolution pixel (i, j), the 9 class values E[j][cy][cx][c] (the conv3x3 of the
//    upsampled map for each phase class, the rule of fsd_tapsum_decode.h along x first, then along
//    y over those values) into the float scratch e (w * 9 * Cp floats, in L2); rows i-1, i, i+1
//    of the sums are read once per cell;
// 2. the s output rows Y, in blocks of L (the vector width) pixels X: each pixel takes its cell's
//    class, out[k] = bias[k] + sum_c weight[k, c] relu(E[c] + base[c]) with lane-wise partial
//    sums over c, and the block's L sums come out of one transpose_sum as one vector: added to
//    the bias, rounded and stored together (Scalar: c in order, a pixel at a time).

// Block (ty, tx) of the sums at low-resolution (r, col), lanes c..c+n; 0 outside the map (the
// convolution's zero padding).
#define PM_TAPSUM_M(ty, tx, r, col)                                      \
  (((r) < 0 || (r) >= p.h || (col) < 0 || (col) >= p.w)                  \
       ? Isa::zero()                                                     \
       : Isa::load(smap + ((r) * p.w + (col)) * SC + ((ty) * 3 + (tx)) * C + c, n))

// Output channels k0 .. k0+NK-1 of the np <= L pixels of row Y from X0. NK is a compile-time count
// so each pixel's NK accumulators stay in registers: with a run-time count (K in chunks of 8) GCC
// kept them on the stack, each fma a store and a reload (0.89 ms a step at PriorMotion's shapes
// against fsd_decode's 0.32, 2 threads, fp32). The per-pixel vectors then go to `part` (L per
// k, tails zero) for the block's transpose_sum: one vector of sums instead of L horizontal
// reductions and L scalar roundings and stores.
template <int NK, typename T>
PM_TAPSUM_TARGET PM_TAPSUM_ALWAYS_INLINE inline void PM_TAPSUM_BLOCK(const Params& p, const float* e,
                                                                     const T* brow, T* orow, int cy,
                                                                     int64_t X0, int64_t np, int64_t k0) {
  using Isa = PM_TAPSUM_ISA;
  using V = typename Isa::V;
  constexpr int64_t L = Isa::kLanes;
  const int64_t C = p.C, HW = p.H * p.W;
  const float* wt = p.wt + k0 * C;
  V part[NK][L];
  for (int64_t q = 0; q < L; ++q) {
    if (q >= np) {
      for (int k = 0; k < NK; ++k) part[k][q] = Isa::zero();
      continue;
    }
    const int64_t X = X0 + q, j = X / p.s;
    const int cx = fsd_tapsum_decode_detail::phase_class(X - j * p.s, p.s);
    const float* ep = e + (j * 9 + cy * 3 + cx) * p.Cp;
    const T* bp = brow + X * C;
    V acc[NK];
    for (int k = 0; k < NK; ++k) acc[k] = Isa::zero();
    for (int64_t c = 0; c < C; c += L) {
      const int64_t n = std::min(L, C - c);
      const V v = Isa::relu(Isa::add(Isa::load(ep + c, n), Isa::load(bp + c, n)));
      for (int k = 0; k < NK; ++k) acc[k] = Isa::fma(Isa::load(wt + k * C + c, n), v, acc[k]);
    }
    for (int k = 0; k < NK; ++k) part[k][q] = acc[k];
  }
  for (int k = 0; k < NK; ++k)
    Isa::store_n(orow + (k0 + k) * HW + X0,
                 Isa::add(Isa::set1(p.bias[k0 + k]), Isa::transpose_sum(part[k])), np);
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
  const int64_t C = p.C, Cp = p.Cp, SC = 9 * C;
  for (int64_t j = 0; j < p.w; ++j) {
    float* ej = e + j * 9 * Cp;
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
        Isa::store(ej + (kAll * 3 + cx) * Cp + c, a);
        Isa::store(ej + (kBefore * 3 + cx) * Cp + c, Isa::add(a, Isa::sub(xs[1][cx], xs[2][cx])));
        Isa::store(ej + (kAfter * 3 + cx) * Cp + c, Isa::add(a, Isa::sub(xs[3][cx], xs[4][cx])));
      }
    }
  }
  for (int64_t qy = 0; qy < p.s; ++qy) {
    const int cy = fsd_tapsum_decode_detail::phase_class(qy, p.s);
    const int64_t Y = p.s * i + qy;
    const T* brow = bmap + Y * p.W * C;
    T* orow = omap + Y * p.W;
    for (int64_t X0 = 0; X0 < p.W; X0 += L) {
      const int64_t np = std::min(L, p.W - X0);
      int64_t k0 = 0;
      for (; k0 + kMaxVecK <= p.K; k0 += kMaxVecK)
        PM_TAPSUM_BLOCK<kMaxVecK>(p, e, brow, orow, cy, X0, np, k0);
      switch (p.K - k0) {  // the rest, each count with its accumulators in registers
        case 1: PM_TAPSUM_BLOCK<1>(p, e, brow, orow, cy, X0, np, k0); break;
        case 2: PM_TAPSUM_BLOCK<2>(p, e, brow, orow, cy, X0, np, k0); break;
        case 3: PM_TAPSUM_BLOCK<3>(p, e, brow, orow, cy, X0, np, k0); break;
        case 4: PM_TAPSUM_BLOCK<4>(p, e, brow, orow, cy, X0, np, k0); break;
        case 5: PM_TAPSUM_BLOCK<5>(p, e, brow, orow, cy, X0, np, k0); break;
        case 6: PM_TAPSUM_BLOCK<6>(p, e, brow, orow, cy, X0, np, k0); break;
        case 7: PM_TAPSUM_BLOCK<7>(p, e, brow, orow, cy, X0, np, k0); break;
        default: break;
      }
    }
  }
}
#undef PM_TAPSUM_M
#undef PM_TAPSUM_ISA
#undef PM_TAPSUM_TARGET
#undef PM_TAPSUM_ROW
#undef PM_TAPSUM_BLOCK
