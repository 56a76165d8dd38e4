// SPDX-License-Identifier: Apache-2.0
// CPU kernel of conv3x3_winograd: act(conv3x3(x) + bias + add) by Winograd F(4x4, 3x3) in float32
// (common/winograd_f32.h: the method and its matrices; common/winograd_core.inc: the transforms and
// GEMMs, shared with the SGRU step).
//
// Why: on CPUs the direct float32 3x3 convolutions of both models already run near the FMA peak in
// oneDNN (~350 GFLOP/s on the 2 cores of cpu-2core.md), and they are most of a float32 frame, so
// only fewer multiplies make them faster. F(4x4, 3x3) needs 36 products per 16 outputs instead of
// 144.
//
// Blocking: the output tiles (b, ty, tx) in row-major order, T per block (tiles_per_block). Per
// block, on one thread:
//   1. input transforms: V[f][t][k] (36 x T x C_in floats)
//   2. for each f: M[f] (T x C_out) = V[f] (T x C_in) . U[f] (C_in x C_out) (the GEMM micro-kernel
//      of winograd_core.inc, 6 tiles x 64 channels on AVX-512)
//   3. the output transforms with the epilogue (+ bias + add, ReLU), stored channels-last.
// T trades the block's V and M (36 T (C_in + C_out) floats, which should stay in L2) against how
// often U (36 C_in C_out floats: 5.3 MB at 192 channels, more than L2) streams in from L3: once a
// block. T = the largest multiple of 6 whose V and M fit kBlockBytes, at most 96, then evened out
// so that the blocks split evenly between the threads. Where U exceeds 16 MB (C_in C_out > 340^2:
// MotionNet's 512- and 768-channel layers at 16^2 and 32^2, with few tiles) the output channels
// are split into one 64-aligned panel per thread instead, each thread streaming only its panel of
// U, over blocks of up to 192 tiles (plan()).
//
// Non-finite values: the transforms mix all inputs of a tile, so an inf or NaN would reach the
// whole 4 x 4 tile (and, as inf - inf, turn infinities into NaN). The output transforms check all
// they produce; on any non-finite value the op recomputes the call with the direct composite, so
// inf/NaN propagate as in the reference.
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <string>

#include "common/winograd_f32.h"
#include "ops/conv3x3_fused/conv3x3_fused.h"
#include "ops/conv3x3_winograd/conv3x3_winograd.h"

#if defined(__x86_64__)
#include "common/winograd_isa.h"
#endif

namespace priormotion::conv3x3_winograd_detail {
namespace {

constexpr auto kCL = at::MemoryFormat::ChannelsLast;
using winograd::F4;

// One call on dense NHWC float32 buffers (P = B*H*W pixels): x (P, cin), u = the transform (36,
// cin, cout), bias (cout) or null, add (P, cout) or null, out (P, cout); work items of
// tiles_per_block tiles x panel output channels (plan()).
struct ConvArgs {
  int64_t batch, height, width, cin, cout, tiles_per_block, panel;
  const float* x;
  const float* u;
  const float* bias;
  const float* add;
  float* out;
  bool relu;
};

// The vector width of the kernels that take C_in -> C_out on this CPU: 16 lanes (AVX-512) where
// both are multiples of 16, else 8 (AVX2) where both are multiples of 8, else none.
enum class Lanes { kNone = 0, k8 = 8, k16 = 16 };
Lanes lanes_for(int64_t cin, int64_t cout) {
  if (cin <= 0 || cout <= 0) return Lanes::kNone;
#if defined(__x86_64__)
  if (winograd::avx512_runs() && cin % 16 == 0 && cout % 16 == 0) return Lanes::k16;
  if (avx2::supported() && cin % 8 == 0 && cout % 8 == 0) return Lanes::k8;
#endif
  return Lanes::kNone;
}

// V + M of a block within about half of a 2 MB L2 (1 MB on Zen 4: then a part spills to L3,
// which measured within the noise of T / 2).
constexpr int64_t kBlockBytes = int64_t{1} << 20;
// Above this the transformed weight is split into panels of output channels, one per thread
// (below it, e.g. 192 -> 192 at 64^2 with 5.3 MB, the split measured 1.3x slower: many tiles
// amortise U's streaming, and the split transforms every input tile once per panel).
constexpr int64_t kPanelSplitBytes = int64_t{16} << 20;

// How a call is cut into work items: blocks of T tiles x panels of output channels.
struct Plan {
  int64_t tiles_per_block, panel;
};

Plan plan(int64_t cin, int64_t cout, int64_t tiles) {
  const int64_t threads = std::max<int64_t>(1, at::get_num_threads());
  const int64_t ubytes = 4 * F4::kF * cin * cout;
  int64_t panel = cout;
  if (ubytes > kPanelSplitBytes && threads > 1) {
    // A panel a thread, in whole 64-channel GEMM panels: each thread streams its share of U
    // once a block instead of all of it (512 -> 512 at 16^2: 37 MB of U for 16 tiles).
    panel = std::min<int64_t>(cout, (cout + threads - 1) / threads + 63) / 64 * 64;
    panel = std::max<int64_t>(64, panel);
    if (panel >= cout) panel = cout;
  }
  int64_t t;
  if (const char* v = std::getenv("PRIORMOTION_WINOGRAD_BLOCK"); v && std::atoll(v) > 0) {
    t = std::atoll(v);  // measurements only
  } else if (panel < cout) {
    // Panels: every thread works on the same block, so it can be large (V is read once per
    // frequency from L3); U's panel then streams in once for up to 192 tiles.
    t = std::clamp<int64_t>(8 * kBlockBytes / (4 * F4::kF * (cin + panel)) / 6 * 6, 6, 192);
  } else {
    t = std::clamp<int64_t>(kBlockBytes / (4 * F4::kF * (cin + cout)) / 6 * 6, 6, 96);
    int64_t blocks = (tiles + t - 1) / t;
    blocks = (blocks + threads - 1) / threads * threads;  // every thread the same number of blocks
    t = (tiles + blocks - 1) / blocks;
  }
  return {std::max<int64_t>(1, std::min(t, tiles)), panel};
}

#if defined(__x86_64__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
using winograd::Avx2;
using winograd::Avx512;
#define PM_WG_ISA Avx512
#define PM_WG_TARGET PM_WG512
#define PM_WG_INLINE PM_WG512_INLINE
#define PM_WG_NS avx512_kernels
#include "ops/conv3x3_winograd/cpu/conv3x3_winograd_kernels.inc"
#define PM_WG_ISA Avx2
#define PM_WG_TARGET PM_AVX2_TARGET
#define PM_WG_INLINE PM_AVX2_INLINE
#define PM_WG_NS avx2_kernels
#include "ops/conv3x3_winograd/cpu/conv3x3_winograd_kernels.inc"
#pragma GCC diagnostic pop
#endif

// x float32 channels-last (dense), u (36, cin, cout) float32, bias float32 or none, add float32
// channels-last or none -> the float32 result, or an undefined tensor when a non-finite value
// reached a transform.
at::Tensor run(const at::Tensor& x, const at::Tensor& u, const std::optional<at::Tensor>& bias,
               const std::optional<at::Tensor>& add, bool relu) {
  const int64_t B = x.size(0), K = x.size(1), H = x.size(2), W = x.size(3), N = u.size(2);
  at::Tensor out = at::empty({B, N, H, W}, x.options().memory_format(kCL));
  const winograd::Geometry g = winograd::geometry(B, H, W, F4::kM);
  const Plan pl = plan(K, N, g.tiles);
  const ConvArgs a{B,
                   H,
                   W,
                   K,
                   N,
                   pl.tiles_per_block,
                   pl.panel,
                   x.const_data_ptr<float>(),
                   u.const_data_ptr<float>(),
                   bias ? bias->const_data_ptr<float>() : nullptr,
                   add ? add->const_data_ptr<float>() : nullptr,
                   out.mutable_data_ptr<float>(),
                   relu};
  bool ok = false;
#if defined(__x86_64__)
  switch (lanes_for(K, N)) {
    case Lanes::k16: ok = avx512_kernels::conv_with<F4>(a); break;
    case Lanes::k8: ok = avx2_kernels::conv_with<F4>(a); break;
    case Lanes::kNone: break;
  }
#endif
  return ok ? out : at::Tensor();
}

at::Tensor conv3x3_winograd_cpu(const at::Tensor& x, const at::Tensor& weight,
                                const std::optional<at::Tensor>& bias,
                                const std::optional<at::Tensor>& add, bool relu,
                                const std::optional<at::Tensor>& weight_t) {
  check_inputs(x, weight, bias, add, weight_t);
  TORCH_CHECK(x.device().is_cpu(), "x must be a CPU tensor here, got ", describe(x));
  return forward_cpu(x, weight, bias, add, relu, weight_t);
}

at::Tensor conv3x3_winograd_weight_cpu(const at::Tensor& weight) {
  TORCH_CHECK(weight.dim() == 4 && weight.size(2) == 3 && weight.size(3) == 3 &&
                  is_float_type(weight.scalar_type()),
              "weight must be a float (C_out, C_in, 3, 3) tensor, got ", describe(weight));
  at::Tensor u = transform(weight);
  TORCH_CHECK(u.defined(),
              "weight has inf or NaN values (or values whose transform overflows float32): its "
              "Winograd transform would spread them over whole tiles; convolve it directly "
              "(conv3x3_fused)");
  return u;
}

}  // namespace

at::Tensor transform(const at::Tensor& weight) {
  return winograd::transform_weight(weight.cpu(), 0, weight.size(1), winograd::Tile::k4);
}

bool kernel_applies(int64_t cin, int64_t cout) { return lanes_for(cin, cout) != Lanes::kNone; }

at::Tensor forward_cpu(const at::Tensor& x, const at::Tensor& weight,
                       const std::optional<at::Tensor>& bias, const std::optional<at::Tensor>& add,
                       bool relu, const std::optional<at::Tensor>& weight_t) {
  if (kernel_applies(weight.size(1), weight.size(0)) && x.numel() > 0) {
    const at::Tensor u = weight_t ? weight_t->contiguous() : transform(weight);
    if (u.defined()) {
      const at::Tensor y = run(
          x.to(at::kFloat).contiguous(kCL), u,
          bias ? std::optional<at::Tensor>(bias->to(at::kFloat).contiguous()) : std::nullopt,
          add ? std::optional<at::Tensor>(add->to(at::kFloat).contiguous(kCL)) : std::nullopt,
          relu);
      if (y.defined()) return y.scalar_type() == x.scalar_type() ? y : y.to(x.scalar_type());
    }
  }
  return conv3x3_fused_detail::composite(x, weight, bias, add, relu);
}

bool engine_route(at::ScalarType dtype, int64_t cin, int64_t cout) {
  const char* v = std::getenv("PRIORMOTION_CONV3X3_WINOGRAD");
  const std::string mode = v ? v : "auto";
  if (mode == "0") return false;
  // Up to the largest layers measured (512 -> 512 at 16^2, 768 -> 256 at 32^2: 2-2.5x oneDNN with
  // the transform split in panels, cpu-2core.md, session 28).
  if (!kernel_applies(cin, cout) || cin * cout > 512 * 512) return false;
  if (dtype == at::kFloat) return true;
  if (dtype != at::kBFloat16 && dtype != at::kHalf) return false;
  if (mode == "1") return true;
  // Widened half types: the widening and rounding passes cost more than the saved multiplies
  // except where channels are many (bf16, 2 EPYC cores: 1.2-1.5x at 128-256 channels, 0.2-0.7x at
  // 32-64 on 128^2-256^2 maps), and never with AMX-BF16 tiles.
  return cin >= 128 && cout >= 128 && !winograd::cpu_has_amx_bf16();
}

}  // namespace priormotion::conv3x3_winograd_detail

namespace priormotion {
TORCH_LIBRARY_IMPL(priormotion, CPU, m) {
  m.impl("conv3x3_winograd", &conv3x3_winograd_detail::conv3x3_winograd_cpu);
  m.impl("conv3x3_winograd_weight", &conv3x3_winograd_detail::conv3x3_winograd_weight_cpu);
}
}  // namespace priormotion
