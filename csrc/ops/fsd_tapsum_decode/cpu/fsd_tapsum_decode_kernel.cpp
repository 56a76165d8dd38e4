// SPDX-License-Identifier: Apache-2.0
// CPU kernel of fsd_tapsum_decode (the rule: fsd_tapsum_decode.h and the Python reference). Both
// inputs are read channels-last, so a pixel's 9*C sums and C base values are contiguous runs.
// at::parallel_for over (b, low-resolution row i); each task decodes its s output rows for every
// step in turn, so the rows' base (s x W x C) is read from cache for all steps. fp32 math for every
// dtype; the output is (B, T, K, H, W) (one step: (B, K, H, W)) contiguous in base's dtype.
// AVX-512, AVX2, or one lane (portable), per the CPU and ATen's capability.
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

#include "ops/fsd_decode/cpu/fsd_vec_isa.h"
#include "ops/fsd_tapsum_decode/fsd_tapsum_decode.h"

namespace priormotion {
namespace {

constexpr auto kCL = at::MemoryFormat::ChannelsLast;
constexpr int64_t kMaxVecK = 8;  // output channels accumulated in registers at once
constexpr int64_t kPad = 16;     // the scratch's class blocks padded to whole vectors of any width

struct Params {
  int64_t B, T, C, Cp, K, H, W, h, w, s;  // Cp: C rounded up to kPad (the scratch's block stride)
  int64_t stride_b, stride_t;            // sums map of (b, t): sums + b*stride_b + t*stride_t
  const float* wt;                       // (K, C) fp32
  const float* bias;                     // (K,) fp32
};

#define PM_TAPSUM_ALWAYS_INLINE __attribute__((always_inline))

using fsd_cpu::Scalar;
#define PM_TAPSUM_ISA Scalar
#define PM_TAPSUM_TARGET
#define PM_TAPSUM_ROW row_scalar
#define PM_TAPSUM_BLOCK block_scalar
#include "ops/fsd_tapsum_decode/cpu/fsd_tapsum_decode_row.inc"

#ifdef PM_FSD_X86
using fsd_cpu::Avx2;
using fsd_cpu::Avx512;
#define PM_TAPSUM_ISA Avx512
#define PM_TAPSUM_TARGET PM_FSD_AVX512
#define PM_TAPSUM_ROW row_avx512
#define PM_TAPSUM_BLOCK block_avx512
#include "ops/fsd_tapsum_decode/cpu/fsd_tapsum_decode_row.inc"
#define PM_TAPSUM_ISA Avx2
#define PM_TAPSUM_TARGET PM_AVX2_TARGET
#define PM_TAPSUM_ROW row_avx2
#define PM_TAPSUM_BLOCK block_avx2
#include "ops/fsd_tapsum_decode/cpu/fsd_tapsum_decode_row.inc"
#endif

template <typename T, typename S>
void run(const Params& p, const S* sums, const T* base, T* out) {
  using RowFn = void (*)(const Params&, const S*, const T*, T*, int64_t, float*);
  RowFn row = &row_scalar<T, S>;
#ifdef PM_FSD_X86
  if (avx512::supported())
    row = &row_avx512<T, S>;
  else if (avx2::supported())
    row = &row_avx2<T, S>;
#endif
  at::parallel_for(0, p.B * p.h, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> e(static_cast<size_t>(p.w * 9 * p.Cp), 0.0f);  // a row's class values
    for (int64_t g = begin; g < end; ++g) {
      const int64_t b = g / p.h, i = g % p.h;
      for (int64_t t = 0; t < p.T; ++t)
        row(p, sums + b * p.stride_b + t * p.stride_t, base + b * p.H * p.W * p.C,
            out + (b * p.T + t) * p.K * p.H * p.W, i, e.data());
    }
  });
}

at::Tensor fsd_tapsum_decode_cpu(const at::Tensor& sums_in, const at::Tensor& base_in,
                                 const at::Tensor& weight, const at::Tensor& bias, int64_t scale) {
  fsd_tapsum_decode_detail::check_inputs(sums_in, base_in, weight, bias, scale);
  TORCH_CHECK(base_in.device().is_cpu(), "base must be a CPU tensor here, got ", describe(base_in));
  const fsd_decode_detail::CornerMaps sm = fsd_decode_detail::corner_maps(sums_in);
  const at::Tensor& sums = sm.maps;
  const at::Tensor base = base_in.contiguous(kCL);
  const at::Tensor wt = weight.to(at::kFloat).contiguous(), bs = bias.to(at::kFloat).contiguous();
  const int64_t C = base.size(1);
  Params p{base.size(0), sums.size(1), C, (C + kPad - 1) / kPad * kPad, weight.size(0),
           base.size(2), base.size(3), sums.size(3), sums.size(4), scale, sm.stride_b, sm.stride_t,
           wt.const_data_ptr<float>(), bs.const_data_ptr<float>()};
  at::Tensor out = sums_in.dim() == 5 ? at::empty({p.B, p.T, p.K, p.H, p.W}, base.options())
                                      : at::empty({p.B, p.K, p.H, p.W}, base.options());
  if (out.numel() == 0) return out;
  const auto launch = [&](auto tag) {
    using T = decltype(tag);
    if (sums.scalar_type() == at::kFloat)
      run(p, sums.const_data_ptr<float>(), base.const_data_ptr<T>(), out.mutable_data_ptr<T>());
    else
      run(p, sums.const_data_ptr<T>(), base.const_data_ptr<T>(), out.mutable_data_ptr<T>());
  };
  switch (base.scalar_type()) {
    case at::kFloat: launch(float{}); break;
    case at::kBFloat16: launch(c10::BFloat16{}); break;
    default: launch(c10::Half{}); break;  // the check admits float32, bfloat16 and float16 only
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("fsd_tapsum_decode", &fsd_tapsum_decode_cpu); }

}  // namespace priormotion
