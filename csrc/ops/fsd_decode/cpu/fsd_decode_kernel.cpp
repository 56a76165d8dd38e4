// SPDX-License-Identifier: Apache-2.0
// CPU kernel of fsd_decode. For output pixel (b, Y, X) with a = (Y+1) / s, q = (Y+1) % s (and the
// same along X):
//   v[c]   = relu(corners[b, (qy*s + qx)*C + c, ay, ax] + base[b, c, Y, X])
//   out[k] = bias[k] + sum_c weight[k, c] * v[c]
// Both inputs are read channels-last, so a pixel's C values are one contiguous run (the phase
// blocks are ordered (qy, qx, c) for exactly this). fp32 math for every dtype; the output is
// (B, K, H, W) contiguous in the input dtype. AVX-512: at::parallel_for over anchor rows
// (anchor_row_avx512); otherwise over output rows.
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

#if defined(__x86_64__)
#include <immintrin.h>

#include "common/avx512_load.h"
#define PM_FSD_X86 1
#endif

#include "ops/fsd_decode/fsd_decode.h"

namespace priormotion {
namespace {

constexpr auto kCL = at::MemoryFormat::ChannelsLast;
constexpr int64_t kMaxVecK = 8;  // output channels kept in registers by the AVX-512 path

struct Params {
  int64_t B, C, K, H, W, h1, w1, s;  // h1 = h + 1, w1 = w + 1 (corner grid)
  const float* wt;                   // (K, C) fp32
  const float* bias;                 // (K,) fp32
};

template <typename T>
void row_scalar(const Params& p, const T* corners, const T* base, T* out, int64_t b, int64_t Y) {
  const int64_t ay = (Y + 1) / p.s, qy = (Y + 1) % p.s, HW = p.H * p.W, CS = p.s * p.s * p.C;
  std::vector<float> v(p.C);
  // (ax, qx) = divmod(X + 1, s), stepped: a 64-bit division per pixel was a quarter of the
  // pixel's time where the maps are cached (1 thread: 19 -> 14-15 ns a pixel); at the frame's
  // shapes the memory traffic hides it (cpu-2core.md, session 9).
  for (int64_t X = 0, ax = 1 / p.s, qx = 1 % p.s; X < p.W; ++X, qx = qx + 1 == p.s ? 0 : qx + 1,
               ax += qx == 0) {
    const T* cp = corners + ((b * p.h1 + ay) * p.w1 + ax) * CS + (qy * p.s + qx) * p.C;
    const T* bp = base + ((b * p.H + Y) * p.W + X) * p.C;
    for (int64_t c = 0; c < p.C; ++c) {
      const float x = static_cast<float>(cp[c]) + static_cast<float>(bp[c]);
      v[c] = (x > 0.0f || x != x) ? x : 0.0f;  // torch.relu keeps NaN
    }
    for (int64_t k = 0; k < p.K; ++k) {
      float acc = p.bias[k];
      for (int64_t c = 0; c < p.C; ++c) acc += p.wt[k * p.C + c] * v[c];
      out[(b * p.K + k) * HW + Y * p.W + X] = static_cast<T>(acc);
    }
  }
}

#ifdef PM_FSD_X86
#define PM_FSD_TARGET __attribute__((target("avx512f,avx512bw,avx512vl")))
#define PM_FSD_INLINE __attribute__((target("avx512f,avx512bw,avx512vl"), always_inline)) inline

using avx512::load16;  // common/avx512_load.h

// relu that keeps NaN: max(x, 0) returns 0 for NaN x, so blend x back where x is unordered.
PM_FSD_INLINE __m512 relu16(__m512 x) {
  return _mm512_mask_blend_ps(_mm512_cmp_ps_mask(x, x, _CMP_UNORD_Q),
                              _mm512_max_ps(x, _mm512_setzero_ps()), x);
}

// All output pixels of one anchor row ay of sample b (rows Y with (Y + 1) / s == ay, at most s of
// them), anchor by anchor: each anchor's s*s*C corner block (1 KB at FSD's shapes) is read once,
// whole and in order, so the corner map streams through the cache front to back instead of being
// read in 256-byte pieces at a 1 KB stride by s separate row passes (2 threads, 20 different maps
// as in a frame: 1.15-1.54 -> 1.10-1.31 ms a step in bf16, 1.18-1.44 -> 1.03-1.21 in fp32;
// cpu-2core.md, session 9). Per pixel the arithmetic of the row pass it replaced: 16-lane fp32
// partial sums over c, then _mm512_reduce_add_ps and the bias (row_scalar sums in c order
// instead: equal within rounding).
template <typename T>
PM_FSD_TARGET void anchor_row_avx512(const Params& p, const T* corners, const T* base, T* out,
                                     int64_t b, int64_t ay) {
  const int64_t HW = p.H * p.W, CS = p.s * p.s * p.C;
  const int64_t ylo = std::max<int64_t>(0, p.s * ay - 1), yhi = std::min(p.H, p.s * ay + p.s - 1);
  for (int64_t ax = 0; ax < p.w1; ++ax) {
    const int64_t xlo = std::max<int64_t>(0, p.s * ax - 1), xhi = std::min(p.W, p.s * ax + p.s - 1);
    const T* block = corners + ((b * p.h1 + ay) * p.w1 + ax) * CS;
    for (int64_t Y = ylo; Y < yhi; ++Y) {
      const int64_t qy = Y + 1 - p.s * ay;
      for (int64_t X = xlo; X < xhi; ++X) {
        const int64_t qx = X + 1 - p.s * ax;
        const T* cp = block + (qy * p.s + qx) * p.C;
        const T* bp = base + ((b * p.H + Y) * p.W + X) * p.C;
        __m512 acc[kMaxVecK];
        for (int64_t k = 0; k < p.K; ++k) acc[k] = _mm512_setzero_ps();
        for (int64_t c = 0; c < p.C; c += 16) {
          const __mmask16 m = p.C - c >= 16 ? __mmask16(0xFFFF) : __mmask16((1u << (p.C - c)) - 1);
          const __m512 v = relu16(_mm512_add_ps(load16(cp + c, m), load16(bp + c, m)));
          for (int64_t k = 0; k < p.K; ++k)
            acc[k] = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(m, p.wt + k * p.C + c), v, acc[k]);
        }
        for (int64_t k = 0; k < p.K; ++k)
          out[(b * p.K + k) * HW + Y * p.W + X] =
              static_cast<T>(p.bias[k] + _mm512_reduce_add_ps(acc[k]));
      }
    }
  }
}

#endif

template <typename T>
void run(const Params& p, const T* corners, const T* base, T* out) {
  bool vec = false;
#ifdef PM_FSD_X86
  vec = avx512::supported() && p.K <= kMaxVecK;
#endif
#ifdef PM_FSD_X86
  if (vec) {
    at::parallel_for(0, p.B * p.h1, 1, [&](int64_t begin, int64_t end) {
      for (int64_t g = begin; g < end; ++g) anchor_row_avx512(p, corners, base, out, g / p.h1, g % p.h1);
    });
    return;
  }
#endif
  at::parallel_for(0, p.B * p.H, 4, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) row_scalar(p, corners, base, out, row / p.H, row % p.H);
  });
}

at::Tensor fsd_decode_cpu(const at::Tensor& corners_in, const at::Tensor& base_in,
                          const at::Tensor& weight, const at::Tensor& bias, int64_t scale) {
  fsd_decode_detail::check_inputs(corners_in, base_in, weight, bias, scale);
  TORCH_CHECK(base_in.device().is_cpu(), "base must be a CPU tensor here, got ", describe(base_in));
  const at::Tensor corners = corners_in.contiguous(kCL), base = base_in.contiguous(kCL);
  const at::Tensor wt = weight.to(at::kFloat).contiguous(), bs = bias.to(at::kFloat).contiguous();
  Params p{base.size(0), base.size(1), weight.size(0), base.size(2), base.size(3),
           corners.size(2), corners.size(3), scale, wt.const_data_ptr<float>(),
           bs.const_data_ptr<float>()};
  at::Tensor out = at::empty({p.B, p.K, p.H, p.W}, base.options());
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
