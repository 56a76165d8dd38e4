// SPDX-License-Identifier: Apache-2.0
// CPU kernels of sgru_step and sgru_rollout.
//
// Two paths compute one step (all activations channels-last (NHWC), P = B*H*W pixels):
//
// Winograd (winograd_f32.cpp), fp32 only: both convolutions as F(4x4, 3x3) Winograd, 4x fewer
// multiplies, with the input transform, per-frequency GEMMs (our AVX-512 or AVX2 micro-kernel) and output
// transform fused per block of tiles, and the z add and gate math in the output transforms; two
// passes (gate, then candidate, because of rh's 3x3 halo). Taken, deterministically, when
//   h is float32, the CPU runs our AVX-512 kernels (use_avx512()) or AVX2 ones (avx2::supported(),
//   the same kernels in 8 lanes: AMD Zen 2/3, client x86),
//   hid % 16 == 0 and 16 <= hid <= 128, and PRIORMOTION_SGRU_CONV is unset or "auto"
//   ("winograd2" selects F(2x2, 3x3): 2.25x fewer multiplies, about the direct path's error);
// any B, H, W (partial tiles zero-padded). A step whose convolution inputs, outputs or transformed
// weights hold inf/NaN is recomputed by the direct path (inf/NaN then propagate as in the
// reference). Error vs float64 at the design shape with model-like inputs: 7e-7 (direct: 3e-7);
// see tests/test_sgru_step.py for more.
//
// bf16 and fp16 take the same Winograd step widened to float32 (use_widened_winograd: the
// operands converted exactly, the new state rounded once to the dtype) where fp32 would take it,
// unless the CPU has AMX-BF16 tiles (then oneDNN's bf16 direct convolutions are faster).
//
// Direct (everything else: other hid, neither AVX-512 nor AVX2, half types on AMX CPUs,
// PRIORMOTION_SGRU_CONV=direct|aten):
//   G  = gate_z + conv3x3(h, gate_weight)    oneDNN, the add fused as a binary post-op  (P, 2*hid)
//   rh = sigmoid(G[:, hid:]) * h              gate pass (ours)                           (P, hid)
//   C  = cand_z + conv3x3(rh, cand_weight)    oneDNN, add fused                          (P, hid)
//   h' = h + u * (act(C) - h), u = sigmoid(G[:, :hid])          update pass (ours)      (P, hid)
// The two passes run in 16 lanes (AVX-512, sgru_math_avx512.h), 8 (AVX2, sgru_math_avx2.h: the
// same functions) or scalar (ATEN_CPU_CAPABILITY=default, or no AVX2).
// u is recomputed from G in the update pass instead of being stored: the gate pass then writes
// hid values per pixel instead of 2*hid, and a sigmoid costs less than a store + reload.
// Convolution weights are reordered once into oneDNN's blocked layout (or Winograd-transformed)
// and cached per weight tensor (PackCache), so a model's weights are packed once, not per step or
// per frame.
// Where the time goes at the design shape (B=1, hid=64, 64 x 64, 2 cores of a Sapphire Rapids
// class Xeon): fp32 (Winograd) ~1.2 ms, of which ~2/3 in the GEMMs (near the FMA peak, 226 of the
// direct path's 906 MFLOP), ~1/4 in the output transforms with the gate math and ~1/12 in the input
// transforms (one-thread perf profile); before it, fp32 direct took 3.3 ms, 2.8 of them in the
// oneDNN convolutions at ~260-320 GFLOP/s. bf16 (direct): 0.35 ms in the AMX convolutions
// (2.5 TFLOP/s) + ~0.06 ms of ATen/ideep call overhead + ~0.15 ms in the two passes
// (compute-bound on the exp/reciprocal math).
#include <ATen/Parallel.h>
#include <ATen/Version.h>
#include <ATen/core/List.h>
#include <ATen/core/Tensor.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/ops/conv2d.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <c10/util/intrusive_ptr.h>
#include <torch/library.h>

#include <array>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <optional>
#include <string>
#include <type_traits>
#include <vector>

#if defined(__x86_64__)
#include <cpuid.h>
#include <immintrin.h>

#include "ops/sgru_step/cpu/sgru_math_avx2.h"
#include "ops/sgru_step/cpu/sgru_math_avx512.h"
#define PRIORMOTION_SGRU_AVX512 1
#endif

#include "common/onednn.h"
#include "ops/sgru_step/cpu/winograd_f32.h"
#include "ops/sgru_step/sgru_step.h"

namespace priormotion {
namespace {

using sgru_step_detail::Candidate;
constexpr auto kCL = at::MemoryFormat::ChannelsLast;

// ------------------------------------------------------------------------------------------------
// Pointwise passes. Plain pointers and sizes only; every activation is a dense (P, C) NHWC matrix.

struct PassParams {
  int64_t pixels;   // P = B*H*W
  int64_t hid;
  const void* g;    // (P, 2*hid) gate pre-activations [u | r]
  const void* h;    // (P, hid)
  const void* c;    // (P, hid) candidate pre-activation (update pass only)
  void* out;        // (P, hid): r*h (gate pass) or h_next (update pass)
  Candidate act;
};

inline float sigmoid_scalar(float x) { return 1.0f / (1.0f + std::exp(-x)); }
inline float act_scalar(float x, Candidate a) {
  if (a == Candidate::kTanh) return std::tanh(x);
  return (x > 0.0f || std::isnan(x)) ? x : 0.0f;
}

template <typename T>
void gate_rows_scalar(const PassParams& p, int64_t begin, int64_t end) {
  const T* g = static_cast<const T*>(p.g);
  const T* h = static_cast<const T*>(p.h);
  T* out = static_cast<T*>(p.out);
  const int64_t hid = p.hid;
  for (int64_t px = begin; px < end; ++px) {
    const T* gr = g + px * 2 * hid + hid;
    const T* hp = h + px * hid;
    T* o = out + px * hid;
    for (int64_t c = 0; c < hid; ++c)
      o[c] = static_cast<T>(sigmoid_scalar(static_cast<float>(gr[c])) * static_cast<float>(hp[c]));
  }
}

template <typename T>
void update_rows_scalar(const PassParams& p, int64_t begin, int64_t end) {
  const T* g = static_cast<const T*>(p.g);
  const T* h = static_cast<const T*>(p.h);
  const T* cc = static_cast<const T*>(p.c);
  T* out = static_cast<T*>(p.out);
  const int64_t hid = p.hid;
  for (int64_t px = begin; px < end; ++px) {
    const T* gu = g + px * 2 * hid;
    const T* hp = h + px * hid;
    const T* cp = cc + px * hid;
    T* o = out + px * hid;
    for (int64_t c = 0; c < hid; ++c) {
      const float u = sigmoid_scalar(static_cast<float>(gu[c]));
      const float hv = static_cast<float>(hp[c]);
      const float cv = act_scalar(static_cast<float>(cp[c]), p.act);
      o[c] = static_cast<T>(std::fma(u, cv - hv, hv));
    }
  }
}

#ifdef PRIORMOTION_SGRU_AVX512
// NB: GCC 12's AVX-512 headers make their "undefined" vectors as `__m512 __Y = __Y;`, which
// -Wmaybe-uninitialized reports wherever they inline (GCC bug 105593, fixed in GCC 13).
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
using namespace sgru_avx512;  // sgru_math_avx512.h: sigmoid16, tanh16, relu16, load16, store16

template <typename T>
PM_AVX512 void gate_rows_avx512(const PassParams& p, int64_t begin, int64_t end) {
  const T* g = static_cast<const T*>(p.g);
  const T* h = static_cast<const T*>(p.h);
  T* out = static_cast<T*>(p.out);
  const int64_t hid = p.hid;
  for (int64_t px = begin; px < end; ++px) {
    const T* gr = g + px * 2 * hid + hid;
    const T* hp = h + px * hid;
    T* o = out + px * hid;
    for (int64_t c = 0; c < hid; c += 16) {
      const __mmask16 m = tail_mask(hid - c);
      store16(o + c, m, _mm512_mul_ps(sigmoid16<kFastMath<T>>(load16(gr + c, m)),
                                      load16(hp + c, m)));
    }
  }
}

template <typename T, Candidate kAct>
PM_AVX512 void update_rows_avx512(const PassParams& p, int64_t begin, int64_t end) {
  const T* g = static_cast<const T*>(p.g);
  const T* h = static_cast<const T*>(p.h);
  const T* cc = static_cast<const T*>(p.c);
  T* out = static_cast<T*>(p.out);
  const int64_t hid = p.hid;
  for (int64_t px = begin; px < end; ++px) {
    const T* gu = g + px * 2 * hid;
    const T* hp = h + px * hid;
    const T* cp = cc + px * hid;
    T* o = out + px * hid;
    for (int64_t c = 0; c < hid; c += 16) {
      const __mmask16 m = tail_mask(hid - c);
      const __m512 u = sigmoid16<kFastMath<T>>(load16(gu + c, m));
      const __m512 hv = load16(hp + c, m);
      const __m512 x = load16(cp + c, m);
      const __m512 cv = kAct == Candidate::kTanh ? tanh16<kFastMath<T>>(x) : relu16(x);
      store16(o + c, m, _mm512_fmadd_ps(u, _mm512_sub_ps(cv, hv), hv));
    }
  }
}

// ATen's choice (ATEN_CPU_CAPABILITY=default reaches the portable path, as the tests do) and the
// CPU's own report of every extension the AVX-512 path uses.
bool use_avx512() {
  static const bool yes = [] {
    return at::get_cpu_capability() == "AVX512" && __builtin_cpu_supports("avx512f") &&
           __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512vl") &&
           __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512bf16");
  }();
  return yes;
}

// The same passes in 8 lanes (sgru_math_avx2.h), for CPUs without AVX-512 (or without its BF16
// extension, which use_avx512 requires): AVX2/FMA/F16C and ATen's capability AVX2 or above.
template <typename T>
PM_AVX2_TARGET void gate_rows_avx2(const PassParams& p, int64_t begin, int64_t end) {
  using namespace sgru_avx2;
  const T* g = static_cast<const T*>(p.g);
  const T* h = static_cast<const T*>(p.h);
  T* out = static_cast<T*>(p.out);
  const int64_t hid = p.hid;
  for (int64_t px = begin; px < end; ++px) {
    const T* gr = g + px * 2 * hid + hid;
    const T* hp = h + px * hid;
    T* o = out + px * hid;
    int64_t c = 0;
    for (; c + 8 <= hid; c += 8)
      store8(o + c, _mm256_mul_ps(sigmoid8<kFastMath<T>>(load8(gr + c)), load8(hp + c)));
    if (c < hid)
      store8(o + c, _mm256_mul_ps(sigmoid8<kFastMath<T>>(load8(gr + c, hid - c)), load8(hp + c, hid - c)),
             hid - c);
  }
}

template <typename T, Candidate kAct>
PM_AVX2_INLINE __m256 update8(const T* gu, const T* hp, const T* cp, int64_t n) {
  using namespace sgru_avx2;
  const __m256 u = sigmoid8<kFastMath<T>>(load8(gu, n));
  const __m256 hv = load8(hp, n);
  const __m256 x = load8(cp, n);
  const __m256 cv = kAct == Candidate::kTanh ? tanh8<kFastMath<T>>(x) : relu8(x);
  return _mm256_fmadd_ps(u, _mm256_sub_ps(cv, hv), hv);
}

template <typename T, Candidate kAct>
PM_AVX2_TARGET void update_rows_avx2(const PassParams& p, int64_t begin, int64_t end) {
  const T* g = static_cast<const T*>(p.g);
  const T* h = static_cast<const T*>(p.h);
  const T* cc = static_cast<const T*>(p.c);
  T* out = static_cast<T*>(p.out);
  const int64_t hid = p.hid;
  for (int64_t px = begin; px < end; ++px) {
    const T* gu = g + px * 2 * hid;
    const T* hp = h + px * hid;
    const T* cp = cc + px * hid;
    T* o = out + px * hid;
    int64_t c = 0;
    for (; c + 8 <= hid; c += 8) avx2::store8(o + c, update8<T, kAct>(gu + c, hp + c, cp + c, 8));
    if (c < hid) avx2::store8(o + c, update8<T, kAct>(gu + c, hp + c, cp + c, hid - c), hid - c);
  }
}
#endif  // PRIORMOTION_SGRU_AVX512

// at::parallel_for hands each thread one contiguous range of pixels. Below ~16k elements (a few
// microseconds of work) a pass stays on one thread: the fork/join would cost more than it saves.
int64_t pixel_grain(int64_t hid) { return std::max<int64_t>(1, 16384 / hid); }

template <typename T>
void gate_pass(const PassParams& p) {
  at::parallel_for(0, p.pixels, pixel_grain(p.hid), [&](int64_t b, int64_t e) {
#ifdef PRIORMOTION_SGRU_AVX512
    if (use_avx512()) return gate_rows_avx512<T>(p, b, e);
    if (avx2::supported()) return gate_rows_avx2<T>(p, b, e);
#endif
    gate_rows_scalar<T>(p, b, e);
  });
}

template <typename T>
void update_pass(const PassParams& p) {
  at::parallel_for(0, p.pixels, pixel_grain(p.hid), [&](int64_t b, int64_t e) {
#ifdef PRIORMOTION_SGRU_AVX512
    if (use_avx512()) {
      if (p.act == Candidate::kTanh) return update_rows_avx512<T, Candidate::kTanh>(p, b, e);
      return update_rows_avx512<T, Candidate::kRelu>(p, b, e);
    }
    if (avx2::supported()) {
      if (p.act == Candidate::kTanh) return update_rows_avx2<T, Candidate::kTanh>(p, b, e);
      return update_rows_avx2<T, Candidate::kRelu>(p, b, e);
    }
#endif
    update_rows_scalar<T>(p, b, e);
  });
}
#ifdef PRIORMOTION_SGRU_AVX512
#pragma GCC diagnostic pop
#endif

template <typename F>
void dispatch_dtype(at::ScalarType t, F&& f) {
  switch (t) {
    case at::kFloat: return f(float{});
    case at::kBFloat16: return f(c10::BFloat16{});
    case at::kHalf: return f(c10::Half{});
    default: TORCH_CHECK(false, "sgru_step: unsupported dtype ", t);
  }
}

// ------------------------------------------------------------------------------------------------
// Convolutions: oneDNN through ATen's mkldnn ops (the ones Inductor's freezing emits), found in the
// dispatcher at first use; at::conv2d where they are missing or the dtype is not supported.

const onednn::Ops& mkldnn() { return onednn::ops(); }

// PRIORMOTION_SGRU_CONV selects the convolutions (read on every call, so that tests can switch it):
//   unset / "auto"  Winograd where it applies (fp32: use_winograd; bf16 / fp16 widened:
//                   use_widened_winograd), else oneDNN, else ATen
//   "direct"        oneDNN (ATen where it cannot run the dtype): the path before Winograd
//   "aten"          at::conv2d (what a build without oneDNN runs), so that tests reach it anywhere
//   "winograd2" / "winograd4"  the Winograd tile size instead of the default (tests, benchmarks)
enum class ConvMode { kAuto, kDirect, kAten, kWinograd2, kWinograd4 };
ConvMode conv_mode() {
  const char* v = std::getenv("PRIORMOTION_SGRU_CONV");
  if (v == nullptr) return ConvMode::kAuto;
  const std::string s(v);
  if (s == "aten") return ConvMode::kAten;
  if (s == "direct") return ConvMode::kDirect;
  if (s == "winograd2") return ConvMode::kWinograd2;
  if (s == "winograd4") return ConvMode::kWinograd4;
  return ConvMode::kAuto;
}
using sgru_winograd::Tile;
// The widest of the Winograd kernels' vector widths this CPU runs (use_winograd checked one does).
sgru_winograd::Width winograd_width() {
#ifdef PRIORMOTION_SGRU_AVX512
  if (use_avx512()) return sgru_winograd::Width::kAvx512;
#endif
  return sgru_winograd::Width::kAvx2;
}
constexpr Tile kDefaultTile = Tile::k4;
bool force_aten_conv() { return conv_mode() == ConvMode::kAten; }

// The Winograd step (winograd_f32.cpp): fp32 activations, the AVX-512 kernels (use_avx512) or
// else the AVX2 ones (avx2::supported), hid a multiple of 16 in [16, 128], and
// PRIORMOTION_SGRU_CONV unset or "auto". Any H, W, B (partial tiles are zero-padded and their
// outside pixels not written). Everything else takes the direct path.
std::optional<Tile> use_winograd(at::ScalarType t, int64_t hid) {
#ifdef PRIORMOTION_SGRU_AVX512
  if (t != at::kFloat || !(use_avx512() || avx2::supported()) ||
      !sgru_winograd::eligible_hid(hid))
    return std::nullopt;
  switch (conv_mode()) {
    case ConvMode::kAuto: return kDefaultTile;
    case ConvMode::kWinograd2: return Tile::k2;
    case ConvMode::kWinograd4: return Tile::k4;
    default: return std::nullopt;
  }
#else
  (void)t;
  (void)hid;
  return std::nullopt;
#endif
}

// Half types (bf16, fp16) through the fp32 Winograd step: the step's operands widened to float32
// (exact), the step in float32, its new state rounded once to the dtype (as the direct path
// stores it, so each step starts from a state of the dtype). The Winograd error (7e-7 a step) is
// far below a bf16 / fp16 rounding, so the result is closer to float32's than the direct half
// path's (bf16 products summed in float32, G and C rounded to the dtype). Taken where use_winograd
// would take float32 and, under "auto", unless the CPU has AMX-BF16 (cpu_has_amx_bf16);
// PRIORMOTION_SGRU_CONV=winograd2 / winograd4 force it, "direct" / "aten" keep the direct path.
std::optional<Tile> use_widened_winograd(at::ScalarType t, int64_t hid) {
  if (t != at::kBFloat16 && t != at::kHalf) return std::nullopt;
  const std::optional<Tile> tile = use_winograd(at::kFloat, hid);
  if (tile && conv_mode() == ConvMode::kAuto && winograd::cpu_has_amx_bf16()) return std::nullopt;
  return tile;
}

// The Winograd tile for h's dtype, if any: fp32's own (use_winograd) or a half type's widened one.
struct WinogradRoute {
  std::optional<Tile> tile;
  bool widen = false;  // a half type through the fp32 step (use_widened_winograd)
};
WinogradRoute winograd_route(at::ScalarType t, int64_t hid) {
  if (const std::optional<Tile> tile = use_winograd(t, hid)) return {tile, false};
  const std::optional<Tile> tile = use_widened_winograd(t, hid);
  return {tile, tile.has_value()};
}

const std::array<int64_t, 2> kOne{1, 1};

// w[:, c0:c1] reordered for a (B, c1-c0, H, W) input, stride 1, padding 1.
at::Tensor reorder_weight(const at::Tensor& w, int64_t c0, int64_t c1, at::IntArrayRef input) {
  return onednn::reorder_weight(w.slice(1, c0, c1).contiguous(), {1, 1}, {1, 1}, {1, 1},
                                input.vec());
}

// Packed weights, one entry per (weight tensor, channel slice, input size). An entry is valid while
// its source tensor is alive (a weak reference: the TensorImpl's address cannot be reused
// meanwhile) and unmodified (version counter, data pointer and geometry unchanged): in-place ops,
// optimizer steps and load_state_dict all bump the version. NB: writes through `.data` or through
// another tensor made on the same memory (from_blob, set_) do not, and are not seen. Inference
// tensors carry no version counter and are packed on every call.
class PackCache {
 public:
  // winograd (a tile size, 0 = none): U = transform_weight(w, c0, c1, tile) (undefined for
  // non-finite weights; input unused), else the oneDNN reorder for this input size; wide: of the
  // slice in float32 (common/onednn.h: widening), kept apart from the native pack.
  at::Tensor get(const at::Tensor& w, int64_t c0, int64_t c1, at::IntArrayRef input,
                 int winograd = 0, bool wide = false) {
    if (w.is_inference()) return pack(w, c0, c1, input, winograd, wide);
    Key k{w.unsafeGetTensorImpl(), w._version(), w.const_data_ptr(), w.sizes().vec(),
          w.strides().vec(), wide ? at::kFloat : w.scalar_type(), c0, c1, input.vec(), winograd};
    std::lock_guard<std::mutex> lock(mu_);
    ++tick_;
    for (size_t i = 0; i < entries_.size();) {
      if (entries_[i].src.expired()) {
        entries_.erase(entries_.begin() + static_cast<std::ptrdiff_t>(i));
        continue;
      }
      if (entries_[i].key == k) {
        entries_[i].last_use = tick_;
        return entries_[i].packed;
      }
      ++i;
    }
    if (entries_.size() >= kCapacity) {
      size_t oldest = 0;
      for (size_t i = 1; i < entries_.size(); ++i)
        if (entries_[i].last_use < entries_[oldest].last_use) oldest = i;
      entries_.erase(entries_.begin() + static_cast<std::ptrdiff_t>(oldest));
    }
    at::Tensor packed = pack(w, c0, c1, input, winograd, wide);
    entries_.push_back(Entry{Weak(w.getIntrusivePtr()), std::move(k), packed, tick_});
    return packed;
  }

 private:
  static at::Tensor pack(const at::Tensor& w, int64_t c0, int64_t c1, at::IntArrayRef input,
                         int winograd, bool wide) {
    if (winograd) return sgru_winograd::transform_weight(w, c0, c1, static_cast<Tile>(winograd));
    return reorder_weight(wide ? w.to(at::kFloat) : w, c0, c1, input);
  }
  using Weak = c10::weak_intrusive_ptr<c10::TensorImpl, c10::UndefinedTensorImpl>;
  struct Key {
    const c10::TensorImpl* impl;
    int64_t version;
    const void* data;
    std::vector<int64_t> sizes, strides;
    at::ScalarType dtype;
    int64_t c0, c1;
    std::vector<int64_t> input;
    int winograd;
    bool operator==(const Key& o) const {
      return impl == o.impl && version == o.version && data == o.data && sizes == o.sizes &&
             strides == o.strides && dtype == o.dtype && c0 == o.c0 && c1 == o.c1 &&
             input == o.input && winograd == o.winograd;
    }
  };
  struct Entry {
    Weak src;
    Key key;
    at::Tensor packed;
    uint64_t last_use;
  };
  // 4 packed slices per SGRU (+ 2 Winograd ones); 24 covers a few models and batch sizes at once.
  static constexpr size_t kCapacity = 24;
  std::mutex mu_;
  std::vector<Entry> entries_;
  uint64_t tick_ = 0;
};

PackCache& pack_cache() {
  static PackCache c;
  return c;
}

// One 3x3 convolution (stride 1, padding 1) over the input channels [c0, c1) of w: packed for
// oneDNN when it can run the dtype (natively, or widened to float32 and rounded once:
// common/onednn.h), else the dense slice for at::conv2d.
struct Conv3x3 {
  at::Tensor weight;
  bool packed = false;
  bool wide = false;

  static Conv3x3 make(const at::Tensor& w, int64_t c0, int64_t c1, at::IntArrayRef input) {
    if (!force_aten_conv() && mkldnn().serves(w.scalar_type())) {
      const bool wide = mkldnn().widens(w.scalar_type());
      return {pack_cache().get(w, c0, c1, input, 0, wide), true, wide};
    }
    return {w.slice(1, c0, c1).contiguous(), false, false};
  }

  // x (B, Cin, H, W) channels-last -> other + conv(x), channels-last; other has the output's shape.
  at::Tensor add(const at::Tensor& x, const at::Tensor& other) const {
    at::Tensor y;
    if (packed)
      y = mkldnn().conv_add->call(widened(x), widened(other), weight, std::nullopt, kOne, kOne,
                                  kOne, 1, "add", std::nullopt, std::nullopt,
                                  c10::List<std::optional<at::Scalar>>(), std::nullopt);
    else
      y = at::conv2d(x, weight, {}, kOne, kOne).add_(other);
    return rounded(y, x).contiguous(kCL);
  }

  // x -> conv(x) + bias (bias (Cout,) or none), channels-last.
  at::Tensor bias(const at::Tensor& x, const std::optional<at::Tensor>& b) const {
    at::Tensor y;
    if (packed)
      y = mkldnn().conv->call(widened(x), weight,
                              wide && b ? std::optional<at::Tensor>(b->to(at::kFloat)) : b, kOne,
                              kOne, kOne, 1, "none", c10::List<std::optional<at::Scalar>>(),
                              std::nullopt);
    else
      y = at::conv2d(x, weight, b, kOne, kOne);
    return rounded(y, x).contiguous(kCL);
  }

 private:
  at::Tensor widened(const at::Tensor& t) const { return wide ? t.to(at::kFloat) : t; }
  // Widened: the float32 result rounded once to the activations' dtype.
  at::Tensor rounded(const at::Tensor& y, const at::Tensor& x) const {
    return wide ? y.to(x.scalar_type()) : y;
  }
};

// h, gz, cz channels-last dense; rh and dst channels-last dense (B, hid, H, W) buffers, written.
void run_step(const at::Tensor& h, const at::Tensor& gz, const at::Tensor& cz, const Conv3x3& wg,
              const Conv3x3& wc, at::Tensor& rh, at::Tensor& dst, Candidate act) {
  const int64_t hid = h.size(1), pixels = h.size(0) * h.size(2) * h.size(3);
  const at::Tensor g = wg.add(h, gz);  // (B, 2*hid, H, W)
  dispatch_dtype(h.scalar_type(), [&](auto tag) {
    using T = decltype(tag);
    gate_pass<T>({pixels, hid, g.const_data_ptr(), h.const_data_ptr(), nullptr,
                  rh.mutable_data_ptr(), act});
  });
  const at::Tensor c = wc.add(rh, cz);  // (B, hid, H, W)
  dispatch_dtype(h.scalar_type(), [&](auto tag) {
    using T = decltype(tag);
    update_pass<T>({pixels, hid, g.const_data_ptr(), h.const_data_ptr(), c.const_data_ptr(),
                    dst.mutable_data_ptr(), act});
  });
}

// The same step through winograd_f32.cpp (the caller checked use_winograd). False: a non-finite
// value met the convolutions, dst unspecified, recompute with run_step.
//
// Its rh and u scratch (2 x 1 MB at the design shape) is kept per calling thread between calls:
// fresh tensors of that size cost ~500 page faults a step (glibc hands them back to the kernel).
bool winograd_step(const at::Tensor& h, const at::Tensor& gz, const at::Tensor& cz,
                   const at::Tensor& ug, const at::Tensor& uc, Tile tile, at::Tensor& dst,
                   Candidate act) {
  thread_local std::vector<float> scratch;
  const size_t n = static_cast<size_t>(h.numel());
  if (scratch.size() < 2 * n) scratch.resize(2 * n);
  const sgru_winograd::StepArgs a{h.size(0),
                                  h.size(2),
                                  h.size(3),
                                  h.size(1),
                                  h.const_data_ptr<float>(),
                                  gz.const_data_ptr<float>(),
                                  cz.const_data_ptr<float>(),
                                  ug.const_data_ptr<float>(),
                                  uc.const_data_ptr<float>(),
                                  scratch.data(),
                                  scratch.data() + n,
                                  dst.mutable_data_ptr<float>(),
                                  act,
                                  tile,
                                  winograd_width()};
  return sgru_winograd::step(a);
}

// winograd_step for a half-type h (use_widened_winograd): h copied into the float32 buffer hf, the
// step into the float32 buffer wide (gzf, czf: the z terms in float32), then rounded once into dst.
// The buffers come from the caller so that a rollout allocates them once (a fresh 1 MB tensor a
// step costs page faults under glibc's default malloc settings, as winograd_step's scratch notes).
bool widened_winograd_step(const at::Tensor& h, const at::Tensor& gzf, const at::Tensor& czf,
                           const at::Tensor& ug, const at::Tensor& uc, Tile tile, at::Tensor& hf,
                           at::Tensor& wide, at::Tensor& dst, Candidate act) {
  hf.copy_(h);
  if (!winograd_step(hf, gzf, czf, ug, uc, tile, wide, act)) return false;
  dst.copy_(wide);
  return true;
}

// The float32 buffer of a widened step's h or result: h's shape, channels-last.
at::Tensor float_like(const at::Tensor& h) {
  return at::empty_like(h, h.options().dtype(at::kFloat), kCL);
}

// h (B, hid, H, W), gate_z (B, 2*hid, H, W), cand_z (B, hid, H, W), gate_weight (2*hid, hid, 3, 3),
// cand_weight (hid, hid, 3, 3) -> h_next (B, hid, H, W) in h's dtype and memory format.
at::Tensor sgru_step_cpu(const at::Tensor& h, const at::Tensor& gate_z, const at::Tensor& cand_z,
                         const at::Tensor& gate_weight, const at::Tensor& cand_weight,
                         c10::string_view candidate) {
  const Candidate act = sgru_step_detail::check_step_inputs(h, gate_z, cand_z, gate_weight,
                                                            cand_weight, candidate);
  TORCH_CHECK(h.device().is_cpu(), "h must be a CPU tensor here, got ", describe(h));
  at::Tensor out = at::empty_like(h);
  if (out.numel() == 0) return out;
  const int64_t hid = h.size(1);
  const at::Tensor hc = h.contiguous(kCL);
  const at::Tensor gzc = gate_z.contiguous(kCL), czc = cand_z.contiguous(kCL);
  at::Tensor dst = out.is_contiguous(kCL) ? out : at::empty_like(hc, kCL);
  bool done = false;
  if (const WinogradRoute route = winograd_route(h.scalar_type(), hid); route.tile) {
    const int kind = static_cast<int>(*route.tile);
    const at::Tensor ug = pack_cache().get(gate_weight, 0, hid, {}, kind);
    const at::Tensor uc = pack_cache().get(cand_weight, 0, hid, {}, kind);
    if (ug.defined() && uc.defined()) {
      if (!route.widen) {
        done = winograd_step(hc, gzc, czc, ug, uc, *route.tile, dst, act);
      } else {
        at::Tensor hf = float_like(hc), wide = float_like(hc);
        done = widened_winograd_step(hc, gzc.to(at::kFloat), czc.to(at::kFloat), ug, uc,
                                     *route.tile, hf, wide, dst, act);
      }
    }
  }
  if (!done) {
    const std::array<int64_t, 4> input{h.size(0), hid, h.size(2), h.size(3)};
    const Conv3x3 wg = Conv3x3::make(gate_weight, 0, hid, input);
    const Conv3x3 wc = Conv3x3::make(cand_weight, 0, hid, input);
    at::Tensor rh = at::empty_like(hc, kCL);
    run_step(hc, gzc, czc, wg, wc, rh, dst, act);
  }
  if (!dst.is_same(out)) out.copy_(dst);
  return out;
}

// z (B, latent, H, W), h0 (B, hid, H, W), gate_weight (2*hid, latent+hid, 3, 3), gate_bias
// (2*hid,)?, cand_weight (hid, latent+hid, 3, 3), cand_bias (hid,)? -> (B, steps, hid, H, W), a
// permuted (steps, B, H, W, hid) buffer that the steps write in place.
at::Tensor sgru_rollout_cpu(const at::Tensor& z, const at::Tensor& h0,
                            const at::Tensor& gate_weight,
                            const std::optional<at::Tensor>& gate_bias,
                            const at::Tensor& cand_weight,
                            const std::optional<at::Tensor>& cand_bias, int64_t steps,
                            c10::string_view candidate) {
  const Candidate act = sgru_step_detail::check_rollout_inputs(z, h0, gate_weight, gate_bias,
                                                               cand_weight, cand_bias, steps,
                                                               candidate);
  TORCH_CHECK(h0.device().is_cpu(), "h0 must be a CPU tensor here, got ", describe(h0));
  const int64_t B = h0.size(0), hid = h0.size(1), H = h0.size(2), W = h0.size(3);
  const int64_t latent = z.size(1);
  // Steps outermost, each step a dense NHWC block: out[:, t] is channels-last contiguous.
  at::Tensor out5 = at::empty({steps, B, H, W, hid}, h0.options());
  at::Tensor out = out5.permute({1, 0, 4, 2, 3});
  if (out.numel() == 0) return out;

  const at::Tensor zc = z.contiguous(kCL);
  const std::array<int64_t, 4> zin{B, latent, H, W}, hin{B, hid, H, W};
  // Step-invariant: the Z0 halves of both convolutions with their biases, once per call.
  const at::Tensor gz = Conv3x3::make(gate_weight, 0, latent, zin).bias(zc, gate_bias);
  const at::Tensor cz = Conv3x3::make(cand_weight, 0, latent, zin).bias(zc, cand_bias);
  // The h halves: Winograd-transformed where that path applies (use_winograd), and packed for
  // oneDNN only when some step needs the direct path (not Winograd, or a non-finite value).
  at::Tensor ug, uc;
  const WinogradRoute route = winograd_route(h0.scalar_type(), hid);
  const std::optional<Tile> tile = route.tile;  // (named copies: C++17 lambdas cannot capture
  const bool widen = route.widen;                // structured bindings)
  if (tile) {
    ug = pack_cache().get(gate_weight, latent, latent + hid, {}, static_cast<int>(*tile));
    uc = pack_cache().get(cand_weight, latent, latent + hid, {}, static_cast<int>(*tile));
  }
  const bool wino = ug.defined() && uc.defined();
  std::optional<Conv3x3> wg, wc;

  at::Tensor h = h0.contiguous(kCL);
  at::Tensor rh = at::empty_like(h, kCL);
  // Widened: the Z0 halves in float32 once (they are the direct path's, rounded to the dtype) and
  // the float32 buffers of widened_winograd_step, once per call.
  at::Tensor gzf, czf, hf, wide;
  if (wino && widen) {
    gzf = gz.to(at::kFloat);
    czf = cz.to(at::kFloat);
    hf = float_like(h);
    wide = float_like(h);
  }
  const auto winograd = [&](at::Tensor& dst) {
    if (!wino) return false;
    return widen ? widened_winograd_step(h, gzf, czf, ug, uc, *tile, hf, wide, dst, act)
                 : winograd_step(h, gz, cz, ug, uc, *tile, dst, act);
  };
  for (int64_t t = 0; t < steps; ++t) {
    at::Tensor dst = out5.select(0, t).permute({0, 3, 1, 2});  // (B, hid, H, W) NHWC-dense
    if (!winograd(dst)) {
      if (!wg) {
        wg = Conv3x3::make(gate_weight, latent, latent + hid, hin);
        wc = Conv3x3::make(cand_weight, latent, latent + hid, hin);
      }
      run_step(h, gz, cz, *wg, *wc, rh, dst, act);
    }
    h = dst;
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) {
  m.impl("sgru_step", &sgru_step_cpu);
  m.impl("sgru_rollout", &sgru_rollout_cpu);
}

}  // namespace priormotion
