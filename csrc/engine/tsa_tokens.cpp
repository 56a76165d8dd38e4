// SPDX-License-Identifier: Apache-2.0
#include "engine/tsa_tokens.h"

#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Exception.h>
#include <c10/util/Half.h>

#include "common/check.h"

#if defined(__x86_64__)
// GCC 12's AVX-512 headers make their "undefined" vectors as `__m512 __Y = __Y;`, which
// -Wmaybe-uninitialized reports wherever they inline (GCC bug 105593, fixed in GCC 13).
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#include <immintrin.h>

#include "common/avx2_vec.h"
#include "common/avx512_load.h"
#include "common/avx512_store.h"
#define PM_TSA_TARGET __attribute__((target("avx512f,avx512bw,avx512vl")))
#endif

namespace priormotion::engine {
namespace {

#if defined(__x86_64__)
template <typename T, int NV>
PM_TSA_TARGET void tokens_rows(const T* seq, int64_t s_n, int64_t s_t, int64_t s_c, const float* w0,
                               const float* w1, const float* bias, T* out, int64_t n0, int64_t n1,
                               int64_t T_, int64_t D) {
  __m512 a[NV], b[NV];
  for (int k = 0; k < NV; ++k) {
    a[k] = _mm512_loadu_ps(w0 + 16 * k);
    b[k] = _mm512_loadu_ps(w1 + 16 * k);
  }
  for (int64_t n = n0; n < n1; ++n) {
    for (int64_t t = 0; t < T_; ++t) {
      const T* s = seq + n * s_n + t * s_t;
      const __m512 x0 = _mm512_set1_ps(static_cast<float>(s[0]));
      const __m512 x1 = _mm512_set1_ps(static_cast<float>(s[s_c]));
      const float* bt = bias + t * D;
      T* o = out + (n * T_ + t) * D;
      for (int k = 0; k < NV; ++k) {
        const __m512 v = _mm512_fmadd_ps(x1, b[k], _mm512_mul_ps(x0, a[k]));
        avx512::store16(o + 16 * k, 0xFFFF, _mm512_add_ps(v, _mm512_loadu_ps(bt + 16 * k)));
      }
    }
  }
}

template <typename T, int NV>
PM_TSA_TARGET void mean_rows(const T* x, T* out, int64_t n0, int64_t n1, int64_t T_, int64_t D) {
  const __m512 steps = _mm512_set1_ps(static_cast<float>(T_));  // a division, as ATen's mean
  for (int64_t n = n0; n < n1; ++n) {
    __m512 acc[NV];
    for (int k = 0; k < NV; ++k) acc[k] = _mm512_setzero_ps();
    const T* r = x + n * T_ * D;
    for (int64_t t = 0; t < T_; ++t, r += D)
      for (int k = 0; k < NV; ++k) acc[k] = _mm512_add_ps(acc[k], avx512::load16(r + 16 * k, 0xFFFF));
    for (int k = 0; k < NV; ++k) avx512::store16(out + n * D + 16 * k, 0xFFFF, _mm512_div_ps(acc[k], steps));
  }
}

// The same two loops in 8 lanes (AVX2 CPUs without AVX-512): per lane the same operations in the
// same order (x0 * w0, then fma with x1 * w1, then + bias; the running sum over t, then one
// division), so both widths give the same bits. The weight vectors are reloaded from L1 rather
// than kept in registers (2 * 2NV of them would not fit AVX2's 16).
template <typename T, int NV>
PM_AVX2_TARGET void tokens_rows_avx2(const T* seq, int64_t s_n, int64_t s_t, int64_t s_c, const float* w0,
                                     const float* w1, const float* bias, T* out, int64_t n0, int64_t n1,
                                     int64_t T_, int64_t D) {
  for (int64_t n = n0; n < n1; ++n) {
    for (int64_t t = 0; t < T_; ++t) {
      const T* s = seq + n * s_n + t * s_t;
      const __m256 x0 = _mm256_set1_ps(static_cast<float>(s[0]));
      const __m256 x1 = _mm256_set1_ps(static_cast<float>(s[s_c]));
      const float* bt = bias + t * D;
      T* o = out + (n * T_ + t) * D;
      for (int k = 0; k < 2 * NV; ++k) {
        const __m256 v = _mm256_fmadd_ps(x1, _mm256_loadu_ps(w1 + 8 * k),
                                         _mm256_mul_ps(x0, _mm256_loadu_ps(w0 + 8 * k)));
        avx2::store8(o + 8 * k, _mm256_add_ps(v, _mm256_loadu_ps(bt + 8 * k)));
      }
    }
  }
}

template <typename T, int NV>
PM_AVX2_TARGET void mean_rows_avx2(const T* x, T* out, int64_t n0, int64_t n1, int64_t T_, int64_t D) {
  const __m256 steps = _mm256_set1_ps(static_cast<float>(T_));
  for (int64_t n = n0; n < n1; ++n) {
    __m256 acc[2 * NV];
    for (int k = 0; k < 2 * NV; ++k) acc[k] = _mm256_setzero_ps();
    const T* r = x + n * T_ * D;
    for (int64_t t = 0; t < T_; ++t, r += D)
      for (int k = 0; k < 2 * NV; ++k) acc[k] = _mm256_add_ps(acc[k], avx2::load8(r + 8 * k));
    for (int k = 0; k < 2 * NV; ++k) avx2::store8(out + n * D + 8 * k, _mm256_div_ps(acc[k], steps));
  }
}

// Calls f.template operator()<T, NV>() for x's dtype and NV = D / 16.
template <typename F>
void dispatch(at::ScalarType dt, int64_t d, const F& f) {
  const auto with_nv = [&](auto tag) {
    using T = decltype(tag);
    switch (d / 16) {
      case 1: f.template operator()<T, 1>(); break;
      case 2: f.template operator()<T, 2>(); break;
      case 3: f.template operator()<T, 3>(); break;
      case 4: f.template operator()<T, 4>(); break;
      case 8: f.template operator()<T, 8>(); break;
      case 12: f.template operator()<T, 12>(); break;
      default: f.template operator()<T, 16>(); break;  // tsa_tokens_supported admits these only
    }
  };
  switch (dt) {
    case at::kFloat: with_nv(float{}); break;
    case at::kBFloat16: with_nv(c10::BFloat16{}); break;
    default: with_nv(c10::Half{}); break;
  }
}
#endif

}  // namespace

bool tsa_tokens_supported(c10::Device device, at::ScalarType dtype, int64_t d) {
#if defined(__x86_64__)
  const int64_t nv = d / 16;
  return device.is_cpu() && is_float_type(dtype) && (avx512::supported() || avx2::supported()) && d % 16 == 0 &&
         (nv == 1 || nv == 2 || nv == 3 || nv == 4 || nv == 8 || nv == 12 || nv == 16);
#else
  (void)device;
  (void)dtype;
  (void)d;
  return false;
#endif
}

at::Tensor motion_tokens_cpu(const at::Tensor& seq, const at::Tensor& weight, const at::Tensor& bias) {
  const int64_t N = seq.size(0), T = seq.size(1), D = weight.size(0);
  TORCH_CHECK(seq.dim() == 3 && seq.size(2) == 2 && weight.sizes() == at::IntArrayRef({D, 2}) &&
                  bias.sizes() == at::IntArrayRef({T, D}) && tsa_tokens_supported(seq.device(), seq.scalar_type(), D),
              "motion_tokens_cpu: seq (N, T, 2), weight (D, 2), bias (T, D) on an AVX-512 or AVX2 CPU");
  at::Tensor out = at::empty({N * T, D}, seq.options());
#if defined(__x86_64__)
  const at::Tensor wt = weight.to(at::kFloat).t().contiguous();  // (2, D): columns 0 and 1
  const at::Tensor bf = bias.to(at::kFloat).contiguous();
  dispatch(seq.scalar_type(), D, [&]<typename T_, int NV>() {
    const T_* s = seq.const_data_ptr<T_>();
    T_* o = out.mutable_data_ptr<T_>();
    const bool wide = avx512::supported();
    at::parallel_for(0, N, 64, [&](int64_t n0, int64_t n1) {
      (wide ? tokens_rows<T_, NV> : tokens_rows_avx2<T_, NV>)(
          s, seq.stride(0), seq.stride(1), seq.stride(2), wt.const_data_ptr<float>(),
          wt.const_data_ptr<float>() + D, bf.const_data_ptr<float>(), o, n0, n1, T, D);
    });
  });
#endif
  return out;
}

at::Tensor time_mean_cpu(const at::Tensor& tokens) {
  const int64_t N = tokens.size(0), T = tokens.size(1), D = tokens.size(2);
  TORCH_CHECK(tokens.dim() == 3 && tokens.is_contiguous() && T > 0 && tsa_tokens_supported(tokens.device(), tokens.scalar_type(), D),
              "time_mean_cpu: tokens must be (N, T > 0, D) contiguous on an AVX-512 or AVX2 CPU");
  at::Tensor out = at::empty({N, D}, tokens.options());
#if defined(__x86_64__)
  dispatch(tokens.scalar_type(), D, [&]<typename T_, int NV>() {
    const T_* x = tokens.const_data_ptr<T_>();
    T_* o = out.mutable_data_ptr<T_>();
    const bool wide = avx512::supported();
    at::parallel_for(0, N, 64, [&](int64_t n0, int64_t n1) {
      (wide ? mean_rows<T_, NV> : mean_rows_avx2<T_, NV>)(x, o, n0, n1, T, D);
    });
  });
#endif
  return out;
}

}  // namespace priormotion::engine
