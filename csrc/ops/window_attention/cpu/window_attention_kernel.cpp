// SPDX-License-Identifier: Apache-2.0
// CPU kernels of window_attention_{tsa,ssa,pca}: the drivers that cut each op into attention tiles
// (window_attention_tile.h) read straight from the caller's tensors, the portable engine, and the
// ATen entries. The AVX-512 and AMX engines are in window_attention_avx512.cpp, the AVX2 engine in
// window_attention_avx2.cpp; pick_engine chooses AMX -> AVX-512 -> AVX2 -> portable.
//
// Layout handling (no partitioned, rolled or split-head copies; a tile covers all heads):
//   TSA  tile = sequence n: tokens at n*s0 + t*s1, head h's channels [h*d, h*d + d) of q | k | v.
//   SSA  tile = (window, same-region rectangle): token (ty, tx) of window (wy, wx) is read at grid
//        cell ((wy*w + ty + shift) % H, (wx*w + tx + shift) % W), i.e. the cyclic shift is index
//        arithmetic, and written back to the same cell (the roll back). With shift > 0 the windows
//        of the last window row/column hold 2 (corner: 4) regions whose tokens may only attend to
//        each other: each region is its own tile, so the region mask is never evaluated. The
//        relative position bias is looked up from the ((2w-1)^2, heads) table inside the engine.
//   PCA  tile = (sample b, block of 256 queries): the valid keys of b are listed once per task,
//        so masked keys cost nothing and a sample without valid keys is a zero tile.
// Only a strided channel axis (last stride != 1) is copied (.contiguous()); any other strides are
// read in place. Outputs are fresh, contiguous, in the input dtype.
//
// Tasks for at::parallel_for (each writes disjoint output rows): TSA sequences, SSA windows, PCA
// (sample, query block) pairs.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/Version.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <string>
#include <vector>

#include "ops/window_attention/cpu/window_attention_tile.h"
#include "ops/window_attention/window_attention.h"

namespace priormotion {
namespace {

using namespace window_attention_detail;

// ---------------------------------------------------------------------------------------------
// Portable engine: plain C++ (float accumulation, std::exp), any ISA. The reference for what the
// AVX2 / AVX-512 / AMX engines compute; used when ATen's CPU capability is DEFAULT
// (ATEN_CPU_CAPABILITY=default) or the CPU has neither AVX-512 nor AVX2 + FMA + F16C.
// ---------------------------------------------------------------------------------------------
template <typename T>
void engine_portable(const TileDesc& t, const RelBias* rb, Workspace& ws) {
  const int64_t nk = t.nk, d = t.d;
  float* s = ws.get(0, std::max<int64_t>(nk, 1));
  float* acc = ws.get(1, d);
  for (int64_t h = 0; h < t.nh; ++h) {
    const T* q = static_cast<const T*>(t.q) + h * d;
    const T* k = static_cast<const T*>(t.k) + h * d;
    const T* v = static_cast<const T*>(t.v) + h * d;
    T* o = static_cast<T*>(t.o) + h * d;
    for (int64_t i = 0; i < t.nq; ++i) {
      T* orow = o + t.ooff[i];
      if (nk == 0) {
        std::fill(orow, orow + d, T(0.0f));
        continue;
      }
      const T* qi = q + t.qoff[i];
      float mx = -std::numeric_limits<float>::infinity();
      for (int64_t j = 0; j < nk; ++j) {
        const T* kj = k + t.koff[j];
        float dot = 0.0f;
        for (int64_t c = 0; c < d; ++c)
          dot += static_cast<float>(qi[c]) * static_cast<float>(kj[c]);
        float sj = dot * t.scale;
        if (rb) {
          const int64_t ya = rb->ty0 + i / rb->rw, xa = rb->tx0 + i % rb->rw;
          const int64_t yb = rb->ty0 + j / rb->rw, xb = rb->tx0 + j % rb->rw;
          sj += rb->tab[h * rb->hstride + (ya - yb + rb->w - 1) * (2 * rb->w - 1) +
                        (xa - xb + rb->w - 1)];
        }
        s[j] = sj;
        mx = std::max(mx, sj);
      }
      float sum = 0.0f;
      std::fill(acc, acc + d, 0.0f);
      for (int64_t j = 0; j < nk; ++j) {
        const float p = std::exp(s[j] - mx);
        sum += p;
        const T* vj = v + t.voff[j];
        for (int64_t c = 0; c < d; ++c) acc[c] += p * static_cast<float>(vj[c]);
      }
      const float inv = 1.0f / sum;
      for (int64_t c = 0; c < d; ++c) orow[c] = static_cast<T>(acc[c] * inv);
    }
  }
}

Dtype to_dtype(at::ScalarType s) {
  return s == at::kFloat ? Dtype::f32 : s == at::kBFloat16 ? Dtype::bf16 : Dtype::f16;
}

// ATen's choice (honours ATEN_CPU_CAPABILITY=avx2 / default, which the tests use to reach the
// AVX2 / portable engine on any machine) and the CPU's own report (inside avx512_engine; the AVX2
// engine checks both itself, in avx2::supported()).
bool aten_allows_avx512() {
  static const bool yes = at::get_cpu_capability() == std::string("AVX512");
  return yes;
}

// PRIORMOTION_NO_AMX=1 keeps bf16 on the AVX-512 engine (the tests compare the two).
bool amx_allowed() {
  static const bool yes = [] {
    const char* v = std::getenv("PRIORMOTION_NO_AMX");
    return !(v && *v && std::string(v) != "0");
  }();
  return yes;
}

// nk: the keys per tile. NB: AMX only from 32 keys: below, the padding of keys to 16/32 and the
// per-call tile configuration cost more than the tile unit saves (TSA, 20 keys: 2.2 us per
// sequence either way; PCA, 64 keys: 32 us per 256-query tile against 50 us with AVX-512).
EngineFn pick_engine(at::ScalarType st, int64_t d, int64_t nk) {
  const Dtype dt = to_dtype(st);
  if (aten_allows_avx512()) {
    if (dt == Dtype::bf16 && d % 2 == 0 && nk >= 32 && amx_allowed())
      if (EngineFn e = amx_bf16_engine()) return e;
    if (EngineFn e = avx512_engine(dt)) return e;
  }
  if (EngineFn e = avx2_engine(dt)) return e;
  switch (dt) {
    case Dtype::f32: return &engine_portable<float>;
    case Dtype::bf16: return &engine_portable<c10::BFloat16>;
    default: return &engine_portable<c10::Half>;
  }
}

// Only the channel axis must be unit-stride; everything else is read through its strides.
at::Tensor channels_unit_stride(const at::Tensor& t) {
  return t.size(-1) <= 1 || t.stride(-1) == 1 ? t : t.contiguous();
}

// ---------------------------------------------------------------------------------------------
// TSA: (N, T, 3C) -> (N, T, C). Tasks: sequences (all heads of one sequence stay in L1).
// ---------------------------------------------------------------------------------------------
struct TsaParams {
  const char* qkv;
  char* out;
  int64_t N, T, C, heads, d, s_n, s_t, esize;
  float scale;
  EngineFn engine;
  bool prefetch_next;  // prefetch the next sequence (see run_tsa)
};

void run_tsa(const TsaParams& p) {
  // 16 sequences x 4 heads of 20 tokens: ~30 us of work per task minimum.
  at::parallel_for(0, p.N, 16, [&](int64_t begin, int64_t end) {
    Workspace ws;
    std::vector<int64_t> off(p.T), ooff(p.T);
    for (int64_t t = 0; t < p.T; ++t) off[t] = t * p.s_t, ooff[t] = t * p.C;
    const int64_t row_bytes = 3 * p.C * p.esize;
    for (int64_t n = begin; n < end; ++n) {
      const char* base = p.qkv + n * p.s_n * p.esize;
      char* obase = p.out + n * p.T * p.C * p.esize;
      // NB: the next sequence is fetched while this one computes: at 4096 x 20 tokens TSA streams
      // 63 MB (fp32) and would otherwise wait on memory for every sequence (measured on the Xeon,
      // AVX-512 engine: 26 -> 16 ms on one thread, 10.3 -> 8.0 ms on two). Not for the AVX2
      // engine: it copies each sequence's K and V in address order first, which the hardware
      // prefetcher follows, and this prefetch on top made it slower on Zen 3 (one thread: 21.0 ->
      // 22.5 ms fp32, 15.4 -> 15.9 ms bf16).
      if (p.prefetch_next && n + 1 < end) {
        const char* next = base + p.s_n * p.esize;
        for (int64_t t = 0; t < p.T; ++t)
          for (int64_t b = 0; b < row_bytes; b += 64)
            __builtin_prefetch(next + off[t] * p.esize + b);
      }
      const TileDesc td{base, off.data(), p.T,
                        base + p.C * p.esize, off.data(),
                        base + 2 * p.C * p.esize, off.data(), p.T,
                        obase, ooff.data(), p.d, p.heads, p.scale};
      p.engine(td, nullptr, ws);
    }
  });
}

at::Tensor window_attention_tsa_cpu(const at::Tensor& qkv_in, int64_t heads) {
  check_tsa(qkv_in, heads);
  TORCH_CHECK(qkv_in.device().is_cpu(), "qkv must be a CPU tensor here, got ", describe(qkv_in));
  const at::Tensor qkv = channels_unit_stride(qkv_in);
  const int64_t N = qkv.size(0), T = qkv.size(1), C = qkv.size(2) / 3, d = C / heads;
  at::Tensor out = at::empty({N, T, C}, qkv.options().memory_format(at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  const EngineFn engine = pick_engine(qkv.scalar_type(), d, T);
  TsaParams p{static_cast<const char*>(qkv.const_data_ptr()),
              static_cast<char*>(out.mutable_data_ptr()),
              N, T, C, heads, d, qkv.stride(0), qkv.stride(1), qkv.element_size(),
              static_cast<float>(1.0 / std::sqrt(static_cast<double>(d))),
              engine, engine != avx2_engine(to_dtype(qkv.scalar_type()))};
  run_tsa(p);
  return out;
}

// ---------------------------------------------------------------------------------------------
// SSA: (B, H, W, 3C) -> (B, H, W, C). Tasks: windows (all heads of one window stay in L1).
// ---------------------------------------------------------------------------------------------
struct SsaParams {
  const char* qkv;
  char* out;
  int64_t B, H, W, C, heads, d, w, shift, s_b, s_h, s_w, esize;
  const float* tab;  // (heads, (2w-1)^2), see RelBias
  float scale;
  EngineFn engine;
};

void run_ssa(const SsaParams& p) {
  const int64_t nwy = p.H / p.w, nwx = p.W / p.w, per_b = nwy * nwx;
  const int64_t nb = (2 * p.w - 1) * (2 * p.w - 1);
  at::parallel_for(0, p.B * per_b, 1, [&](int64_t begin, int64_t end) {
    Workspace ws;
    std::vector<int64_t> off(p.w * p.w), ooff(p.w * p.w);
    for (int64_t win = begin; win < end; ++win) {
      const int64_t b = win / per_b, wy = (win % per_b) / nwx, wx = win % nwx;
      const char* base = p.qkv + b * p.s_b * p.esize;
      char* obase = p.out + b * p.H * p.W * p.C * p.esize;
      // Rows/columns of the window in regions: one range, or two in the last window row/column of
      // a shifted grid (tokens from the grid's far side).
      int64_t ys[3] = {0, p.w, p.w}, xs[3] = {0, p.w, p.w};
      const int ny = (p.shift > 0 && wy == nwy - 1) ? 2 : 1;
      const int nx = (p.shift > 0 && wx == nwx - 1) ? 2 : 1;
      if (ny == 2) ys[1] = p.w - p.shift;
      if (nx == 2) xs[1] = p.w - p.shift;
      for (int ry = 0; ry < ny; ++ry)
        for (int rx = 0; rx < nx; ++rx) {
          const int64_t ty0 = ys[ry], rh = ys[ry + 1] - ty0, tx0 = xs[rx], rw = xs[rx + 1] - tx0;
          int64_t n = 0;
          for (int64_t ty = ty0; ty < ty0 + rh; ++ty) {
            const int64_t y = (wy * p.w + ty + p.shift) % p.H;
            for (int64_t tx = tx0; tx < tx0 + rw; ++tx, ++n) {
              const int64_t x = (wx * p.w + tx + p.shift) % p.W;
              off[n] = y * p.s_h + x * p.s_w;
              ooff[n] = (y * p.W + x) * p.C;
            }
          }
          const TileDesc td{base, off.data(), n,
                            base + p.C * p.esize, off.data(),
                            base + 2 * p.C * p.esize, off.data(), n,
                            obase, ooff.data(), p.d, p.heads, p.scale};
          const RelBias rb{p.tab, nb, p.w, ty0, tx0, rh, rw};
          p.engine(td, &rb, ws);
        }
    }
  });
}

at::Tensor window_attention_ssa_cpu(const at::Tensor& qkv_in, int64_t heads, int64_t window,
                                    int64_t shift, const at::Tensor& table) {
  check_ssa(qkv_in, heads, window, shift, table);
  TORCH_CHECK(qkv_in.device().is_cpu(), "qkv must be a CPU tensor here, got ", describe(qkv_in));
  const at::Tensor qkv = channels_unit_stride(qkv_in);
  const int64_t B = qkv.size(0), H = qkv.size(1), W = qkv.size(2), C = qkv.size(3) / 3;
  const int64_t d = C / heads, W2 = 2 * window - 1;
  at::Tensor out =
      at::empty({B, H, W, C}, qkv.options().memory_format(at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  // The table per head, fp32: (heads, W2 * W2), see RelBias.
  std::vector<float> tab(heads * W2 * W2);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, table.scalar_type(), "ssa_bias", [&] {
    const scalar_t* tb = table.const_data_ptr<scalar_t>();
    const int64_t s0 = table.stride(0), s1 = table.stride(1);
    for (int64_t h = 0; h < heads; ++h)
      for (int64_t r = 0; r < W2 * W2; ++r)
        tab[h * W2 * W2 + r] = static_cast<float>(tb[r * s0 + h * s1]);
  });
  SsaParams p{static_cast<const char*>(qkv.const_data_ptr()),
              static_cast<char*>(out.mutable_data_ptr()),
              B, H, W, C, heads, d, window, shift,
              qkv.stride(0), qkv.stride(1), qkv.stride(2), qkv.element_size(), tab.data(),
              static_cast<float>(1.0 / std::sqrt(static_cast<double>(d))),
              pick_engine(qkv.scalar_type(), d, window * window)};
  run_ssa(p);
  return out;
}

// ---------------------------------------------------------------------------------------------
// PCA: q (B, Nq, C), k, v (B, Nk, C), key_valid (B, Nk) -> (B, Nq, C). Tasks: blocks of queries.
// ---------------------------------------------------------------------------------------------
struct PcaParams {
  const char *q, *k, *v;
  const bool* valid;
  char* out;
  int64_t B, Nq, Nk, C, heads, d, esize;
  int64_t qs0, qs1, ks0, ks1, vs0, vs1, ms0, ms1;
  float scale;
  EngineFn engine;
};

// 256 queries x 4 heads x 64 keys ~ 0.1 ms: packing K once per block costs ~1%.
constexpr int64_t kPcaBlock = 256;

void run_pca(const PcaParams& p) {
  const int64_t nblk = (p.Nq + kPcaBlock - 1) / kPcaBlock;
  at::parallel_for(0, p.B * nblk, 1, [&](int64_t begin, int64_t end) {
    Workspace ws;
    std::vector<int64_t> koff(p.Nk), voff(p.Nk), qoff(kPcaBlock), ooff(kPcaBlock);
    int64_t cur_b = -1, nk = 0;
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / nblk, i0 = (task % nblk) * kPcaBlock;
      const int64_t nq = std::min(kPcaBlock, p.Nq - i0);
      if (b != cur_b) {  // the valid keys of sample b, in order
        cur_b = b, nk = 0;
        for (int64_t j = 0; j < p.Nk; ++j)
          if (p.valid[b * p.ms0 + j * p.ms1]) koff[nk] = j * p.ks1, voff[nk] = j * p.vs1, ++nk;
      }
      for (int64_t i = 0; i < nq; ++i) qoff[i] = (i0 + i) * p.qs1, ooff[i] = (i0 + i) * p.C;
      const char* qb = p.q + b * p.qs0 * p.esize;
      const char* kb = p.k + b * p.ks0 * p.esize;
      const char* vb = p.v + b * p.vs0 * p.esize;
      char* ob = p.out + b * p.Nq * p.C * p.esize;
      const TileDesc td{qb, qoff.data(), nq, kb, koff.data(), vb, voff.data(), nk,
                        ob, ooff.data(), p.d, p.heads, p.scale};
      p.engine(td, nullptr, ws);
    }
  });
}

at::Tensor window_attention_pca_cpu(const at::Tensor& q_in, const at::Tensor& k_in,
                                    const at::Tensor& v_in, int64_t heads,
                                    const at::Tensor& key_valid) {
  check_pca(q_in, k_in, v_in, heads, key_valid);
  TORCH_CHECK(q_in.device().is_cpu(), "q must be a CPU tensor here, got ", describe(q_in));
  const at::Tensor q = channels_unit_stride(q_in), k = channels_unit_stride(k_in),
                   v = channels_unit_stride(v_in);
  const int64_t B = q.size(0), Nq = q.size(1), Nk = k.size(1), C = q.size(2), d = C / heads;
  at::Tensor out = at::empty({B, Nq, C}, q.options().memory_format(at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  PcaParams p{static_cast<const char*>(q.const_data_ptr()),
              static_cast<const char*>(k.const_data_ptr()),
              static_cast<const char*>(v.const_data_ptr()),
              key_valid.const_data_ptr<bool>(),
              static_cast<char*>(out.mutable_data_ptr()),
              B, Nq, Nk, C, heads, d, q.element_size(),
              q.stride(0), q.stride(1), k.stride(0), k.stride(1), v.stride(0), v.stride(1),
              key_valid.stride(0), key_valid.stride(1),
              static_cast<float>(1.0 / std::sqrt(static_cast<double>(d))),
              pick_engine(q.scalar_type(), d, Nk)};
  run_pca(p);
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CPU, m) {
  m.impl("window_attention_tsa", &window_attention_tsa_cpu);
  m.impl("window_attention_ssa", &window_attention_ssa_cpu);
  m.impl("window_attention_pca", &window_attention_pca_cpu);
}

}  // namespace priormotion
