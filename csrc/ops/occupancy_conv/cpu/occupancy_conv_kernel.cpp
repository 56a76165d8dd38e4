// SPDX-License-Identifier: Apache-2.0
// CPU kernel of occupancy_conv: out[b*T+t, :, y, x] = act(bias + sum over the 3x3 neighbours
// (y+dy, x+dx) inside the grid, over their set height bins z, of weight[:, z, dy+1, dx+1]).
// That is conv2d(frames, weight, bias, padding=1) of the 0/1 frames, computed as a sum of the
// weight columns of the set voxels.
//   pass 1: each cell's Z bins -> one 16-bit mask, into a zero-bordered (H+2) x (W+2) plane per
//           frame (so the 3x3 window needs no bounds tests);
//   pass 2: per output pixel, OR the 9 masks: zero (most pixels) writes act(bias); otherwise the
//           set bits of each neighbour add their Cout-vector of the tap-major weight table.
// Accumulation in fp32 in a fixed order (tap-major, then bin); one rounding to the output dtype.
// AVX-512 (a CPU with F/BW/VL): pass 1 takes a cell's bins in one masked load and one test; pass 2
// (Cout a multiple of 16, <= 64, as MotionNet's 32) keeps the pixel's Cout sums in 1-4 registers,
// the same additions in the same order lane by lane, the same ReLU and rounding: the same bits as
// the scalar path (tests/test_occupancy_conv.py compares them), and finds empty windows from
// per-column ORs of the 3 rows. One bundled nuScenes frame (5 x 256 x 256, bf16, 2 threads):
// 5.0 -> 1.8 ms; a dense random grid 24 -> 11.5 ms.
// AVX2 (no AVX-512; ATEN_CPU_CAPABILITY=default takes the scalar path): pass 1 takes a cell's bins
// in one 16-byte load (the grid's last cells, where it would read past the end, bin by bin) and one
// compare; pass 2 (Cout a multiple of 8, <= 64) keeps the sums in 1-8 registers: again the same
// additions in the same order, the same bits.
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <torch/library.h>

#include <cstdint>
#include <cstring>
#include <vector>

#if defined(__x86_64__)
#include <immintrin.h>
#define PM_OCC_X86 1
#endif

#include "ops/occupancy_conv/occupancy_conv.h"

#if PM_OCC_X86
#include "common/avx2_vec.h"
#include "common/avx512_load.h"
#include "common/avx512_store.h"
#define PM_OCC_TARGET __attribute__((target("avx512f,avx512bw,avx512vl")))
#endif

namespace priormotion {
namespace {

constexpr auto kCL = at::MemoryFormat::ChannelsLast;

struct Geometry {
  int64_t frames, H, W, Z, C;  // frames = B*T
  int64_t pw() const { return W + 2; }
  int64_t plane() const { return (H + 2) * (W + 2); }
};

#if PM_OCC_X86
// A row's masks with AVX-512 BW/VL: a cell's Z <= 16 bytes in one masked load, their nonzero bits
// in one test (the scalar loop's 13 steps a cell were as costly as the convolution itself).
PM_OCC_TARGET void row_masks_avx512(const uint8_t* cell, uint16_t* m, int64_t W, int64_t Z) {
  const __mmask16 bins = static_cast<__mmask16>((1u << Z) - 1);
  for (int64_t x = 0; x < W; ++x, cell += Z) {
    const __m128i v = _mm_maskz_loadu_epi8(bins, cell);
    m[x] = static_cast<uint16_t>(_mm_test_epi8_mask(v, v));
  }
}

// The same with SSE2/AVX2: 16 bytes from the cell (the next cell's bytes are masked off), bytes
// equal to 0 -> movemask, inverted. `end` is the grid's end: cells within 16 bytes of it are
// binned one byte at a time, so no load reads past the tensor.
PM_AVX2_TARGET void row_masks_avx2(const uint8_t* cell, uint16_t* m, int64_t W, int64_t Z,
                                   const uint8_t* end) {
  const uint32_t bins = (1u << Z) - 1;
  for (int64_t x = 0; x < W; ++x, cell += Z) {
    if (end - cell >= 16) {
      const __m128i v = _mm_loadu_si128(reinterpret_cast<const __m128i*>(cell));
      const uint32_t zero = static_cast<uint32_t>(_mm_movemask_epi8(_mm_cmpeq_epi8(v, _mm_setzero_si128())));
      m[x] = static_cast<uint16_t>(~zero & bins);
    } else {
      uint32_t bits = 0;
      for (int64_t z = 0; z < Z; ++z) bits |= uint32_t(cell[z] != 0) << z;
      m[x] = static_cast<uint16_t>(bits);
    }
  }
}
#endif

void build_masks(const uint8_t* bev, uint16_t* masks, const Geometry& g) {
  std::memset(masks, 0, g.frames * g.plane() * sizeof(uint16_t));
#if PM_OCC_X86
  const bool vec = avx512::supported(), vec8 = !vec && avx2::supported();
  const uint8_t* grid_end = bev + g.frames * g.H * g.W * g.Z;
#endif
  at::parallel_for(0, g.frames * g.H, 16, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t f = row / g.H, y = row % g.H;
      const uint8_t* cell = bev + row * g.W * g.Z;
      uint16_t* m = masks + f * g.plane() + (y + 1) * g.pw() + 1;
#if PM_OCC_X86
      if (vec) {
        row_masks_avx512(cell, m, g.W, g.Z);
        continue;
      }
      if (vec8) {
        row_masks_avx2(cell, m, g.W, g.Z, grid_end);
        continue;
      }
#endif
      for (int64_t x = 0; x < g.W; ++x, cell += g.Z) {
        uint32_t bits = 0;
        for (int64_t z = 0; z < g.Z; ++z) bits |= uint32_t(cell[z] != 0) << z;
        m[x] = static_cast<uint16_t>(bits);
      }
    }
  });
}

// Output stores: fp32 as is; bf16 and fp16 rounded to nearest even.
inline void store(float* o, const float* acc, int64_t C) { std::memcpy(o, acc, C * sizeof(float)); }
inline void store(c10::BFloat16* o, const float* acc, int64_t C) {
  for (int64_t c = 0; c < C; ++c) o[c] = c10::BFloat16(acc[c]);
}
inline void store(c10::Half* o, const float* acc, int64_t C) {
  for (int64_t c = 0; c < C; ++c) o[c] = c10::Half(acc[c]);
}

#if PM_OCC_X86
// One output row, NV * 16 = C channels a pixel in NV registers.
template <typename T, int NV>
PM_OCC_TARGET void convolve_row_avx512(const uint16_t* m, const float* table, const float* bias,
                                       const T* bias_px, bool relu, T* o, const int64_t* offs,
                                       int64_t W, int64_t Z, uint16_t* column_or) {
  constexpr int64_t C = NV * 16;
  const __m512 zero = _mm512_setzero_ps();
  // column_or[x + 1] = the OR of the column's 3 masks (x in [-1, W], the zero border included):
  // a window is empty where 3 neighbouring entries are, 3 loads a pixel instead of 9.
  for (int64_t x = -1; x <= W; ++x) column_or[x + 1] = m[x + offs[1]] | m[x] | m[x + offs[7]];
  for (int64_t x = 0; x < W; ++x, o += C) {
    const uint16_t* mc = m + x;
    if (!(column_or[x] | column_or[x + 1] | column_or[x + 2])) {
      std::memcpy(o, bias_px, C * sizeof(T));
      continue;
    }
    __m512 acc[NV];
    for (int k = 0; k < NV; ++k) acc[k] = _mm512_loadu_ps(bias + 16 * k);
    for (int64_t tap = 0; tap < 9; ++tap) {
      for (uint32_t bits = mc[offs[tap]]; bits; bits &= bits - 1) {
        const float* wcol = table + (tap * Z + __builtin_ctz(bits)) * C;
        for (int k = 0; k < NV; ++k) acc[k] = _mm512_add_ps(acc[k], _mm512_loadu_ps(wcol + 16 * k));
      }
    }
    for (int k = 0; k < NV; ++k) {
      if (relu) {  // the scalar test: keep where acc > 0 or NaN, else +0 (also for -0)
        const __mmask16 keep = _mm512_cmp_ps_mask(acc[k], zero, _CMP_GT_OQ) |
                               _mm512_cmp_ps_mask(acc[k], acc[k], _CMP_UNORD_Q);
        acc[k] = _mm512_maskz_mov_ps(keep, acc[k]);
      }
      avx512::store16(o + 16 * k, 0xFFFF, acc[k]);
    }
  }
}

// One output row in 8-lane registers, NV * 8 = C channels a pixel: convolve_row_avx512's steps.
template <typename T, int NV>
PM_AVX2_TARGET void convolve_row_avx2(const uint16_t* m, const float* table, const float* bias,
                                      const T* bias_px, bool relu, T* o, const int64_t* offs,
                                      int64_t W, int64_t Z, uint16_t* column_or) {
  constexpr int64_t C = NV * 8;
  const __m256 zero = _mm256_setzero_ps();
  for (int64_t x = -1; x <= W; ++x) column_or[x + 1] = m[x + offs[1]] | m[x] | m[x + offs[7]];
  for (int64_t x = 0; x < W; ++x, o += C) {
    const uint16_t* mc = m + x;
    if (!(column_or[x] | column_or[x + 1] | column_or[x + 2])) {
      std::memcpy(o, bias_px, C * sizeof(T));
      continue;
    }
    __m256 acc[NV];
    for (int k = 0; k < NV; ++k) acc[k] = _mm256_loadu_ps(bias + 8 * k);
    for (int64_t tap = 0; tap < 9; ++tap) {
      for (uint32_t bits = mc[offs[tap]]; bits; bits &= bits - 1) {
        const float* wcol = table + (tap * Z + __builtin_ctz(bits)) * C;
        for (int k = 0; k < NV; ++k) acc[k] = _mm256_add_ps(acc[k], _mm256_loadu_ps(wcol + 8 * k));
      }
    }
    for (int k = 0; k < NV; ++k) {
      if (relu)  // keep where acc > 0 or NaN, else +0 (also for -0)
        acc[k] = _mm256_and_ps(acc[k], _mm256_or_ps(_mm256_cmp_ps(acc[k], zero, _CMP_GT_OQ),
                                                    _mm256_cmp_ps(acc[k], acc[k], _CMP_UNORD_Q)));
      avx2::store8(o + 8 * k, acc[k]);
    }
  }
}

// The vector row kernel for C channels, or nullptr (the scalar rows): AVX-512 for C = 16, 32, 48 or
// 64 on a CPU with AVX-512 F/BW/VL, else AVX2 for C a multiple of 8 up to 64.
template <typename T>
using RowFn = void (*)(const uint16_t*, const float*, const float*, const T*, bool, T*,
                       const int64_t*, int64_t, int64_t, uint16_t*);

template <typename T>
RowFn<T> vector_rows(int64_t C) {
  if (avx512::supported() && C % 16 == 0 && C >= 16 && C <= 64) {
    constexpr RowFn<T> by_nv[] = {&convolve_row_avx512<T, 1>, &convolve_row_avx512<T, 2>,
                                  &convolve_row_avx512<T, 3>, &convolve_row_avx512<T, 4>};
    return by_nv[C / 16 - 1];
  }
  if (avx2::supported() && C % 8 == 0 && C >= 8 && C <= 64) {
    constexpr RowFn<T> by_nv[] = {&convolve_row_avx2<T, 1>, &convolve_row_avx2<T, 2>,
                                  &convolve_row_avx2<T, 3>, &convolve_row_avx2<T, 4>,
                                  &convolve_row_avx2<T, 5>, &convolve_row_avx2<T, 6>,
                                  &convolve_row_avx2<T, 7>, &convolve_row_avx2<T, 8>};
    return by_nv[C / 8 - 1];
  }
  return nullptr;
}
#endif

template <typename T>
void convolve(const uint16_t* masks, const float* table, const float* bias, bool relu, T* out,
              const Geometry& g) {
  const int64_t C = g.C, Z = g.Z;
  std::vector<float> act_bias(C);
  for (int64_t c = 0; c < C; ++c)
    act_bias[c] = relu && !(bias[c] > 0.0f || bias[c] != bias[c]) ? 0.0f : bias[c];
  // The output row of act(bias) in T, copied wherever a 3x3 window is empty.
  std::vector<T> bias_px(C);
  store(bias_px.data(), act_bias.data(), C);
  const int64_t offs[9] = {-g.pw() - 1, -g.pw(), -g.pw() + 1, -1, 0, 1,
                           g.pw() - 1,  g.pw(),  g.pw() + 1};
#if PM_OCC_X86
  if (const RowFn<T> row_fn = vector_rows<T>(C)) {
    at::parallel_for(0, g.frames * g.H, 8, [&](int64_t begin, int64_t end) {
      std::vector<uint16_t> column_or(g.W + 2);
      for (int64_t row = begin; row < end; ++row) {
        const int64_t f = row / g.H, y = row % g.H;
        row_fn(masks + f * g.plane() + (y + 1) * g.pw() + 1, table, bias, bias_px.data(), relu,
               out + row * g.W * C, offs, g.W, Z, column_or.data());
      }
    });
    return;
  }
#endif
  at::parallel_for(0, g.frames * g.H, 8, [&](int64_t begin, int64_t end) {
    std::vector<float> acc(C);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t f = row / g.H, y = row % g.H;
      const uint16_t* m = masks + f * g.plane() + (y + 1) * g.pw() + 1;
      T* o = out + row * g.W * C;
      for (int64_t x = 0; x < g.W; ++x, o += C) {
        const uint16_t* mc = m + x;
        const uint32_t any = mc[offs[0]] | mc[offs[1]] | mc[offs[2]] | mc[offs[3]] | mc[offs[4]] |
                             mc[offs[5]] | mc[offs[6]] | mc[offs[7]] | mc[offs[8]];
        if (!any) {
          std::memcpy(o, bias_px.data(), C * sizeof(T));
          continue;
        }
        std::memcpy(acc.data(), bias, C * sizeof(float));
        for (int64_t tap = 0; tap < 9; ++tap) {
          for (uint32_t bits = mc[offs[tap]]; bits; bits &= bits - 1) {
            const float* wcol = table + (tap * Z + __builtin_ctz(bits)) * C;
            for (int64_t c = 0; c < C; ++c) acc[c] += wcol[c];  // vectorised by the compiler
          }
        }
        if (relu)
          for (int64_t c = 0; c < C; ++c)
            acc[c] = (acc[c] > 0.0f || acc[c] != acc[c]) ? acc[c] : 0.0f;
        store(o, acc.data(), C);
      }
    }
  });
}

at::Tensor occupancy_conv_cpu(const at::Tensor& bev_in, const at::Tensor& weight,
                              const std::optional<at::Tensor>& bias_in, bool relu,
                              at::ScalarType dtype) {
  occupancy_conv_detail::check_inputs(bev_in, weight, bias_in, dtype);
  TORCH_CHECK(bev_in.device().is_cpu(), "bev must be a CPU tensor here, got ", describe(bev_in));
  // bool and uint8 share the byte layout; nonzero = occupied for both.
  const at::Tensor bev = bev_in.contiguous();
  const int64_t B = bev.size(0), T = bev.size(1), H = bev.size(2), W = bev.size(3);
  Geometry g{B * T, H, W, bev.size(4), weight.size(0)};
  at::Tensor out = at::empty({g.frames, g.C, H, W}, bev.options().dtype(dtype), kCL);
  if (out.numel() == 0) return out;
  // Tap-major weight table: table[(tap * Z + z) * C + c] = weight[c, z, tap / 3, tap % 3].
  const at::Tensor table = weight.permute({2, 3, 1, 0}).contiguous();
  const at::Tensor bias = bias_in.has_value() ? bias_in->contiguous()
                                              : at::zeros({g.C}, weight.options());
  std::vector<uint16_t> masks(g.frames * g.plane());
  build_masks(reinterpret_cast<const uint8_t*>(bev.const_data_ptr()), masks.data(), g);
  const auto launch = [&](auto tag) {
    using T = decltype(tag);
    convolve(masks.data(), table.const_data_ptr<float>(), bias.const_data_ptr<float>(), relu,
             out.mutable_data_ptr<T>(), g);
  };
  switch (dtype) {
    case at::kFloat: launch(float{}); break;
    case at::kBFloat16: launch(c10::BFloat16{}); break;
    default: launch(c10::Half{}); break;  // the check admits float32, bfloat16 and float16 only
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) { m.impl("occupancy_conv", &occupancy_conv_cpu); }

}  // namespace priormotion
