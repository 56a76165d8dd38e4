// SPDX-License-Identifier: Apache-2.0
// The unit of work of the window_attention CPU kernels: one attention tile, i.e. all heads of one
// sequence (TSA), of one same-region rectangle of one window (SSA), or of one block of queries of
// one sample (PCA). The drivers (window_attention_kernel.cpp) describe a tile with row offsets into
// the caller's tensors; an engine (portable C++, AVX2, AVX-512 or AMX) computes, for every head
// h < nh,
//   out[i, h] = sum_j softmax_j(scale * q[i, h] . k[j, h] + bias_h(i, j)) v[j, h]
// for i < nq, j < nk, where x[r, h] are the d elements at x + xoff[r] + h*d.
// No torch types here: raw pointers, element offsets and sizes.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <new>

namespace priormotion::window_attention_detail {

enum class Dtype : int { f32 = 0, bf16 = 1, f16 = 2 };

// Rows are nh*d contiguous elements (the heads' channels) at base + off[row] elements; q, k, v and
// o hold the dtype of the call (o is written, every element of its nq rows).
struct TileDesc {
  const void* q;
  const int64_t* qoff;
  int64_t nq;
  const void* k;
  const int64_t* koff;
  const void* v;
  const int64_t* voff;
  int64_t nk;
  void* o;
  const int64_t* ooff;
  int64_t d, nh;
  float scale;
};

// SSA's relative position bias on a rectangle of tokens of a w x w window: queries and keys are
// the tokens (ty, tx), ty in [ty0, ty0+rh), tx in [tx0, tx0+rw), in row-major order. tab holds
// the ((2w-1)^2, heads) table per head, fp32: tab[h * hstride + r] = table[r, h], and query
// (ya, xa), key (yb, xb) read row r = (ya - yb + w - 1) * (2w - 1) + (xa - xb + w - 1).
struct RelBias {
  const float* tab;
  int64_t hstride, w, ty0, tx0, rh, rw;
};

// Per-thread scratch of an engine: a few 64-byte aligned buffers, grown on demand, never shrunk.
class Workspace {
 public:
  static constexpr int kSlots = 8;
  // What an engine cached in its slots (the SSA bias blocks): compared, never interpreted here.
  using Tag = std::array<int64_t, 9>;
  Tag tag{};

  float* get(int slot, int64_t floats) {
    const size_t bytes = static_cast<size_t>(floats) * sizeof(float) + 64;
    if (cap_[slot] < bytes) {
      buf_[slot].reset(static_cast<char*>(::operator new(bytes)));
      cap_[slot] = bytes;
    }
    const auto p = reinterpret_cast<uintptr_t>(buf_[slot].get());
    return reinterpret_cast<float*>((p + 63) & ~static_cast<uintptr_t>(63));
  }

 private:
  struct Del {
    void operator()(char* p) const { ::operator delete(p); }
  };
  std::unique_ptr<char, Del> buf_[kSlots];
  size_t cap_[kSlots] = {};
};

using EngineFn = void (*)(const TileDesc&, const RelBias*, Workspace&);

// The AVX-512 engine for inputs of dtype t (cpu/window_attention_avx512.cpp); nullptr when the
// build has none or the CPU lacks AVX512F/BW/VL/DQ.
EngineFn avx512_engine(Dtype t);
// The AVX2 engine for inputs of dtype t (cpu/window_attention_avx2.cpp), for CPUs without
// AVX-512; nullptr when the build has none, the CPU lacks AVX2/FMA/F16C or ATen's CPU capability is
// DEFAULT (avx2::supported()).
EngineFn avx2_engine(Dtype t);
// The AMX engine for bfloat16 inputs with an even head dim; nullptr without AMX-BF16 or without the
// kernel's permission to use the tile state.
EngineFn amx_bf16_engine();

}  // namespace priormotion::window_attention_detail
