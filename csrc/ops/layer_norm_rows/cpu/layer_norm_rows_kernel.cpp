// SPDX-License-Identifier: Apache-2.0
// CPU kernel of layer_norm_rows. With AVX-512 and C <= 256: a row at a time in registers (16 lanes
// a vector), the mean and the centred variance in float32 (two passes over the registers), one
// rounding to x's dtype at the store; rows split over the intra-op threads. ATen's CPU LayerNorm
// took 3.2 ms (bf16) / 2.4 ms (fp32) for TSA's 81,920 rows of 64 on 2 cores, 5% of a bf16
// PriorMotion frame for its 2 calls. Otherwise: ATen's LayerNorm on the float32 copy.
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/layer_norm.h>
#include <torch/library.h>

#include <cmath>

#if defined(__x86_64__)
#include <immintrin.h>

#include "common/avx512_load.h"
#include "common/avx512_store.h"
#define PM_LN_X86 1
#define PM_LN_TARGET __attribute__((target("avx512f,avx512bw,avx512vl")))
#endif

#include "ops/layer_norm_rows/layer_norm_rows.h"

// GCC 12's AVX-512 headers seed some intrinsics with _mm512_undefined_*(): false positives.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

namespace priormotion {
namespace {

#ifdef PM_LN_X86
constexpr int kMaxVecs = 16;  // C <= 256: a row in 16 zmm registers

// Rows [r0, r1) of x (rows, C) -> y. NV = C / 16 rounded up, the last vector masked.
template <int NV, typename T, typename Wt>
PM_LN_TARGET void rows_avx512(const T* x, const Wt* w, const Wt* b, T* y, int64_t r0, int64_t r1,
                              int C, float eps) {
  __mmask16 mk[NV];
  __m512 wv[NV], bv[NV];
  for (int i = 0; i < NV; ++i) {
    const int left = C - 16 * i;
    mk[i] = left >= 16 ? __mmask16(0xFFFF) : left <= 0 ? __mmask16(0) : __mmask16((1u << left) - 1);
    wv[i] = avx512::load16(w + 16 * i, mk[i]);
    bv[i] = avx512::load16(b + 16 * i, mk[i]);
  }
  const float inv_c = 1.0f / static_cast<float>(C);
  for (int64_t r = r0; r < r1; ++r) {
    const T* xr = x + r * C;
    __m512 v[NV];
    __m512 s = _mm512_setzero_ps();
    for (int i = 0; i < NV; ++i) {
      v[i] = avx512::load16(xr + 16 * i, mk[i]);  // 0 in masked-off lanes
      s = _mm512_add_ps(s, v[i]);
    }
    const __m512 mean = _mm512_set1_ps(_mm512_reduce_add_ps(s) * inv_c);
    __m512 q = _mm512_setzero_ps();
    for (int i = 0; i < NV; ++i) {
      v[i] = _mm512_maskz_sub_ps(mk[i], v[i], mean);  // masked-off lanes stay 0
      q = _mm512_fmadd_ps(v[i], v[i], q);
    }
    const __m512 rstd =
        _mm512_set1_ps(1.0f / std::sqrt(_mm512_reduce_add_ps(q) * inv_c + eps));
    T* yr = y + r * C;
    for (int i = 0; i < NV; ++i)
      avx512::store16(yr + 16 * i, mk[i], _mm512_fmadd_ps(_mm512_mul_ps(v[i], rstd), wv[i], bv[i]));
  }
}

template <typename T, typename Wt>
void run_avx512(const T* x, const Wt* w, const Wt* b, T* y, int64_t rows, int C, float eps) {
  const int nv = (C + 15) / 16;
  at::parallel_for(0, rows, 256, [&](int64_t r0, int64_t r1) {
    switch (nv) {  // the common widths unrolled; PriorMotion's rows are 64 wide
      case 1: rows_avx512<1>(x, w, b, y, r0, r1, C, eps); break;
      case 2: rows_avx512<2>(x, w, b, y, r0, r1, C, eps); break;
      case 4: rows_avx512<4>(x, w, b, y, r0, r1, C, eps); break;
      case 8: rows_avx512<8>(x, w, b, y, r0, r1, C, eps); break;
      default: rows_avx512<kMaxVecs>(x, w, b, y, r0, r1, C, eps); break;
    }
  });
}
#endif

at::Tensor layer_norm_rows_cpu(const at::Tensor& x_in, const at::Tensor& weight,
                               const at::Tensor& bias, double eps) {
  layer_norm_rows_detail::check_inputs(x_in, weight, bias, eps);
  TORCH_CHECK(x_in.device().is_cpu(), "x must be a CPU tensor here, got ", describe(x_in));
  const int64_t C = x_in.size(-1);
#ifdef PM_LN_X86
  // rows_avx512<kMaxVecs> for the widths between the unrolled ones: correct for any C <= 256
  // (masked vectors past C load and store nothing).
  if (avx512::supported() && C <= 16 * kMaxVecs) {
    const at::Tensor x = x_in.contiguous();
    at::Tensor y = at::empty(x.sizes(), x.options());
    const int64_t rows = x.numel() / C;
    if (rows == 0) return y;
    const auto wb = layer_norm_rows_detail::kernel_weights(x, weight, bias);
    const at::Tensor &w = wb.first, &b = wb.second;
    const bool same = w.scalar_type() == x.scalar_type();
    const auto go = [&](auto tag, auto wtag) {
      using T = decltype(tag);
      using Wt = decltype(wtag);
      run_avx512(x.const_data_ptr<T>(), w.const_data_ptr<Wt>(), b.const_data_ptr<Wt>(),
                 y.mutable_data_ptr<T>(), rows, static_cast<int>(C), static_cast<float>(eps));
    };
    switch (x.scalar_type()) {
      case at::kFloat: go(float{}, float{}); break;
      case at::kBFloat16:
        same ? go(c10::BFloat16{}, c10::BFloat16{}) : go(c10::BFloat16{}, float{});
        break;
      default:  // the check admits float32, bfloat16 and float16 only
        same ? go(c10::Half{}, c10::Half{}) : go(c10::Half{}, float{});
        break;
    }
    return y;
  }
#endif
  const at::Tensor y = at::layer_norm(x_in.to(at::kFloat).contiguous(), {C}, weight.to(at::kFloat),
                                      bias.to(at::kFloat), eps);
  return y.to(x_in.scalar_type()).contiguous();
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("layer_norm_rows", &layer_norm_rows_cpu); }

}  // namespace priormotion

#pragma GCC diagnostic pop
