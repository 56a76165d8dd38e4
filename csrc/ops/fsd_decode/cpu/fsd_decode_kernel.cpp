// SPDX-License-Identifier: Apache-2.0
// CPU kernel of fsd_decode. For output pixel (b, Y, X) of step t with a = (Y+1) / s, q = (Y+1) % s
// (and the same along X):
//   v[c]   = relu(corners[b, t, (qy*s + qx)*C + c, ay, ax] + base[b, c, Y, X])
//   out[k] = bias[k] + sum_c weight[k, c] * v[c]
// Both inputs are read channels-last, so a pixel's C values are one contiguous run (the phase
// blocks are ordered (qy, qx, c) for exactly this). fp32 math for every dtype; the output is
// (B, T, K, H, W) (one step: (B, K, H, W)) contiguous in the input dtype. AVX-512 and AVX2:
// at::parallel_for over anchor rows (anchor_row<V>), each step's in turn; otherwise (portable, or
// more than 8 output channels) over output rows.
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

#include "ops/fsd_decode/cpu/fsd_vec_isa.h"
#include "ops/fsd_decode/fsd_decode.h"

namespace priormotion {
namespace {

constexpr auto kCL = at::MemoryFormat::ChannelsLast;
constexpr int64_t kMaxVecK = 8;  // output channels kept in registers by the vector paths

struct Params {
  int64_t B, T, C, K, H, W, h1, w1, s;  // T steps; h1 = h + 1, w1 = w + 1 (corner grid)
  int64_t stride_b, stride_t;           // corner map of (b, t): corners + b*stride_b + t*stride_t
  const float* wt;                      // (K, C) fp32
  const float* bias;                    // (K,) fp32
};

// One output row Y of one step: cmap is the step's (h1, w1, s*s*C) corner map, brow the row's
// (W, C) base, orow the step's (K, H, W) output.
template <typename T>
void row_scalar(const Params& p, const T* cmap, const T* brow, T* orow, int64_t Y) {
  const int64_t ay = (Y + 1) / p.s, qy = (Y + 1) % p.s, HW = p.H * p.W, CS = p.s * p.s * p.C;
  std::vector<float> v(p.C);
  // (ax, qx) = divmod(X + 1, s), stepped: a 64-bit division per pixel was a quarter of the
  // pixel's time where the maps are cached (1 thread: 19 -> 14-15 ns a pixel); at the frame's
  // shapes the memory traffic hides it (cpu-2core.md, session 9).
  for (int64_t X = 0, ax = 1 / p.s, qx = 1 % p.s; X < p.W; ++X, qx = qx + 1 == p.s ? 0 : qx + 1,
               ax += qx == 0) {
    const T* cp = cmap + (ay * p.w1 + ax) * CS + (qy * p.s + qx) * p.C;
    const T* bp = brow + X * p.C;
    for (int64_t c = 0; c < p.C; ++c) {
      const float x = static_cast<float>(cp[c]) + static_cast<float>(bp[c]);
      v[c] = (x > 0.0f || x != x) ? x : 0.0f;  // torch.relu keeps NaN
    }
    for (int64_t k = 0; k < p.K; ++k) {
      float acc = p.bias[k];
      for (int64_t c = 0; c < p.C; ++c) acc += p.wt[k * p.C + c] * v[c];
      orow[k * HW + Y * p.W + X] = static_cast<T>(acc);
    }
  }
}

#ifdef PM_FSD_X86
using fsd_cpu::Avx2;
using fsd_cpu::Avx512;

// anchor_row_avx512 / anchor_row_avx2: fsd_decode_anchor_row.inc, once per vector width (a target
// attribute cannot depend on a template argument, and the Isa members only inline into a function
// of their own target).
#define PM_FSD_ISA Avx512
#define PM_FSD_ISA_TARGET PM_FSD_AVX512
#define PM_FSD_ANCHOR_ROW anchor_row_avx512
#include "ops/fsd_decode/cpu/fsd_decode_anchor_row.inc"
#define PM_FSD_ISA Avx2
#define PM_FSD_ISA_TARGET PM_AVX2_TARGET
#define PM_FSD_ANCHOR_ROW anchor_row_avx2
#include "ops/fsd_decode/cpu/fsd_decode_anchor_row.inc"

#endif

template <typename T>
void run(const Params& p, const T* corners, const T* base, T* out) {
#ifdef PM_FSD_X86
  using RowFn = void (*)(const Params&, const T*, const T*, T*, int64_t);
  RowFn row = nullptr;
  if (p.K <= kMaxVecK) {
    if (avx512::supported())
      row = &anchor_row_avx512<T>;
    else if (avx2::supported())
      row = &anchor_row_avx2<T>;
  }
  if (row) {
    at::parallel_for(0, p.B * p.h1, 1, [&](int64_t begin, int64_t end) {
      for (int64_t g = begin; g < end; ++g) {
        const int64_t b = g / p.h1, ay = g % p.h1;
        for (int64_t t = 0; t < p.T; ++t)
          row(p, corners + b * p.stride_b + t * p.stride_t, base + b * p.H * p.W * p.C,
              out + (b * p.T + t) * p.K * p.H * p.W, ay);
      }
    });
    return;
  }
#endif
  at::parallel_for(0, p.B * p.H, 4, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / p.H, Y = row % p.H;
      const T* brow = base + row * p.W * p.C;
      for (int64_t t = 0; t < p.T; ++t)
        row_scalar(p, corners + b * p.stride_b + t * p.stride_t, brow,
                   out + (b * p.T + t) * p.K * p.H * p.W, Y);
    }
  });
}

at::Tensor fsd_decode_cpu(const at::Tensor& corners_in, const at::Tensor& base_in,
                          const at::Tensor& weight, const at::Tensor& bias, int64_t scale) {
  fsd_decode_detail::check_inputs(corners_in, base_in, weight, bias, scale);
  TORCH_CHECK(base_in.device().is_cpu(), "base must be a CPU tensor here, got ", describe(base_in));
  const fsd_decode_detail::CornerMaps cm = fsd_decode_detail::corner_maps(corners_in);
  const at::Tensor& corners = cm.maps;
  const at::Tensor base = base_in.contiguous(kCL);
  const at::Tensor wt = weight.to(at::kFloat).contiguous(), bs = bias.to(at::kFloat).contiguous();
  Params p{base.size(0), corners.size(1), base.size(1), weight.size(0), base.size(2), base.size(3),
           corners.size(3), corners.size(4), scale, cm.stride_b, cm.stride_t,
           wt.const_data_ptr<float>(), bs.const_data_ptr<float>()};
  at::Tensor out = corners_in.dim() == 5 ? at::empty({p.B, p.T, p.K, p.H, p.W}, base.options())
                                         : at::empty({p.B, p.K, p.H, p.W}, base.options());
  if (out.numel() == 0) return out;
  const auto launch = [&](auto tag) {
    using T = decltype(tag);
    run(p, corners.const_data_ptr<T>(), base.const_data_ptr<T>(), out.mutable_data_ptr<T>());
  };
  switch (base.scalar_type()) {
    case at::kFloat: launch(float{}); break;
    case at::kBFloat16: launch(c10::BFloat16{}); break;
    default: launch(c10::Half{}); break;  // the check admits float32, bfloat16 and float16 only
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("fsd_decode", &fsd_decode_cpu); }

}  // namespace priormotion
