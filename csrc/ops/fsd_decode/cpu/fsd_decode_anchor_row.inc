// SPDX-License-Identifier: Apache-2.0
// fsd_decode's vector pass over one anchor row, included by fsd_decode_kernel.cpp once per vector
// width with PM_FSD_ISA (Avx512 or Avx2: lanes, zero, load of n <= lanes elements, relu keeping
// NaN, add, fma, horizontal sum), PM_FSD_ISA_TARGET (its target attribute) and PM_FSD_ANCHOR_ROW
// (the function's name) defined; it undefines them.
//
// All output pixels of one anchor row ay (rows Y with (Y + 1) / s == ay, at most s of them), anchor
// by anchor: each anchor's s*s*C corner block (1 KB at FSD's shapes) is read once, whole and in
// order, so a step's corner map streams through the cache front to back instead of being read in
// 256-byte pieces at a 1 KB stride by s separate row passes (2 threads, the frame's 20 maps: 1.15-
// 1.54 -> 1.10-1.31 ms a step in bf16, 1.18-1.44 -> 1.03-1.21 in fp32; cpu-2core.md, session 9).
// Per pixel the arithmetic of the row pass it replaced: lane-wise fp32 partial sums over c, then
// the horizontal sum and the bias (row_scalar sums in c order instead: equal within rounding).
template <typename T>
PM_FSD_ISA_TARGET void PM_FSD_ANCHOR_ROW(const Params& p, const T* cmap, const T* bmap, T* omap,
                                         int64_t ay) {
  using Isa = PM_FSD_ISA;
  using V = typename Isa::V;
  constexpr int64_t L = Isa::kLanes;
  const int64_t HW = p.H * p.W, CS = p.s * p.s * p.C;
  const int64_t ylo = std::max<int64_t>(0, p.s * ay - 1), yhi = std::min(p.H, p.s * ay + p.s - 1);
  for (int64_t ax = 0; ax < p.w1; ++ax) {
    const int64_t xlo = std::max<int64_t>(0, p.s * ax - 1), xhi = std::min(p.W, p.s * ax + p.s - 1);
    const T* block = cmap + (ay * p.w1 + ax) * CS;
    for (int64_t Y = ylo; Y < yhi; ++Y) {
      const int64_t qy = Y + 1 - p.s * ay;
      for (int64_t X = xlo; X < xhi; ++X) {
        const int64_t qx = X + 1 - p.s * ax;
        const T* cp = block + (qy * p.s + qx) * p.C;
        const T* bp = bmap + (Y * p.W + X) * p.C;
        V acc[kMaxVecK];
        for (int64_t k = 0; k < p.K; ++k) acc[k] = Isa::zero();
        for (int64_t c = 0; c < p.C; c += L) {
          const int64_t n = std::min(L, p.C - c);
          const V v = Isa::relu(Isa::add(Isa::load(cp + c, n), Isa::load(bp + c, n)));
          for (int64_t k = 0; k < p.K; ++k)
            acc[k] = Isa::fma(Isa::load(p.wt + k * p.C + c, n), v, acc[k]);
        }
        for (int64_t k = 0; k < p.K; ++k)
          omap[k * HW + Y * p.W + X] = static_cast<T>(p.bias[k] + Isa::sum(acc[k]));
      }
    }
  }
}
#undef PM_FSD_ISA
#undef PM_FSD_ISA_TARGET
#undef PM_FSD_ANCHOR_ROW
