// SPDX-License-Identifier: Apache-2.0
// CUDA entries of window_attention_{tsa,ssa,pca}: argument checks (window_attention.h plus device
// checks), the choice of kernel per call, and the launches. Kernels: window_attention_mma.cuh
// (fp16/bf16 on tensor cores), window_attention_simt.cuh (fp32 math on CUDA cores); the gather /
// scatter of each op: window_attention_problems.cuh.
//
// Kernel choice (the same semantics either way; see the CPU kernel's top comment):
//   fp16/bf16, head dim 16/32/64, <= 64 keys per tile (TSA T <= 64, SSA window <= 8, PCA Nk <= 64)
//     -> tensor cores (mma.sync m16n8k16, fp32 accumulation and softmax);
//   everything else (fp32; other head dims; longer tiles) -> CUDA cores, fp32 math; head dims
//     16/32/64 keep q and the output row in registers, others go through the generic slab path.
// Like the CPU op, only a strided channel axis is copied (.contiguous()); any other strides are read
// in place. Outputs are fresh, contiguous, in the input dtype. Every launch is on the current stream
// with no host synchronisation and no host->device copy, so the ops can be captured in CUDA graphs.
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <limits>

#include "common/cuda_launch.cuh"
#include "ops/window_attention/cuda/window_attention_mma.cuh"
#include "ops/window_attention/cuda/window_attention_simt.cuh"
#include "ops/window_attention/window_attention.h"

namespace priormotion {
namespace {

using namespace window_attention_detail;
using namespace window_attention_cuda;

// Per call: the tiles and the largest per-tile query/key counts.
struct Sizes {
  int64_t tiles, nq, nk;
  int heads, d;
  int nb;  // SSA bias table rows, else 0
};

int sm_count(int device) {
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, device));
  return std::max(sms, 1);
}

int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }

dim3 grid_of(int64_t blocks_x, int64_t groups_y) {
  TORCH_CHECK(blocks_x <= std::numeric_limits<int32_t>::max() && groups_y <= 65535,
              "window_attention: too many tiles for one launch (", blocks_x, " x ", groups_y, ")");
  return dim3(static_cast<unsigned>(blocks_x), static_cast<unsigned>(groups_y));
}

// ---------------------------------------------------------------------------------------------
// Tensor-core launch (fp16/bf16, D in {16, 32, 64}, nk <= 64)
// ---------------------------------------------------------------------------------------------
template <class P, typename T, int D, int KEYS>
void launch_mma(const P& p, const Sizes& s, bool vec_in, int sms, cudaStream_t stream) {
  MmaLaunch L{};
  L.heads = s.heads;
  L.hg = std::min(s.heads, 64 / D);  // <= 64 channels per CTA: <= 32 KB of shared memory
  L.nb = s.nb;
  L.scale = static_cast<float>(1.0 / std::sqrt(static_cast<double>(s.d)));
  L.vec_in = vec_in;
  const int64_t groups = ceil_div(s.heads, L.hg);
  // Up to 4 row blocks (64 queries) per CTA; fewer when that leaves SMs idle (small batches:
  // more CTAs of fewer warps spread the gather over more SMs).
  L.nrb = static_cast<int>(std::min<int64_t>(4, ceil_div(s.nq, 16)));
  while (L.nrb > 1 && s.tiles * ceil_div(s.nq, 16 * L.nrb) * groups < sms) L.nrb = (L.nrb + 1) / 2;
  L.nqb = ceil_div(s.nq, 16 * L.nrb);
  const int smem = mma_smem_bytes<KEYS>(L.nrb, L.hg * D, L.hg, s.nb);
  attention_mma_kernel<P, T, D, KEYS>
      <<<grid_of(s.tiles * L.nqb, groups), L.nrb * L.hg * 32, smem, stream>>>(p, L);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <class P, typename T, int D>
void launch_mma_keys(const P& p, const Sizes& s, bool vec_in, int sms, cudaStream_t stream) {
  if (s.nk <= 32) launch_mma<P, T, D, 32>(p, s, vec_in, sms, stream);
  else launch_mma<P, T, D, 64>(p, s, vec_in, sms, stream);
}

// ---------------------------------------------------------------------------------------------
// CUDA-core launch (any dtype, any head dim, any key count)
// ---------------------------------------------------------------------------------------------
template <class P, typename T, int DT>
void launch_simt(const P& p, const Sizes& s, bool vec_in, int sms, cudaStream_t stream) {
  SimtLaunch L{};
  L.heads = s.heads;
  L.d = s.d;
  L.hg = static_cast<int>(std::clamp<int64_t>(64 / s.d, 1, s.heads));
  L.scale = static_cast<float>(1.0 / std::sqrt(static_cast<double>(s.d)));
  L.vec_in = vec_in;
  const int64_t groups = ceil_div(s.heads, L.hg);
  L.qrows = static_cast<int>(std::min<int64_t>(s.nq, kSimtMaxThreads / L.hg));
  while (L.qrows > 32 && s.tiles * ceil_div(s.nq, L.qrows) * groups < sms) L.qrows /= 2;
  L.nqb = ceil_div(s.nq, L.qrows);
  const int cg = L.hg * s.d;
  // Key chunks within 40 KB (an occupancy of several CTAs per SM); wide heads take shorter chunks.
  const int64_t fit = (40 * 1024) / (8 * static_cast<int64_t>(cg) + 8);
  TORCH_CHECK(fit >= 1, "window_attention: head dim ", s.d, " is too large for the CUDA kernel");
  L.kc = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>({s.nk, kSimtMaxChunk, fit})));
  attention_simt_kernel<P, T, DT>
      <<<grid_of(s.tiles * L.nqb, groups), L.qrows * L.hg, simt_smem_bytes(L.kc, cg), stream>>>(
          p, L);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <class P, typename T>
void run(const P& p, const Sizes& s, bool vec_in, int device) {
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream(device);
  const int sms = sm_count(device);
  if constexpr (!std::is_same_v<T, float>) {
    if (s.nk <= 64) {
      switch (s.d) {
        case 16: return launch_mma_keys<P, T, 16>(p, s, vec_in, sms, stream);
        case 32: return launch_mma_keys<P, T, 32>(p, s, vec_in, sms, stream);
        case 64: return launch_mma_keys<P, T, 64>(p, s, vec_in, sms, stream);
        default: break;
      }
    }
  }
  switch (s.d) {
    case 16: return launch_simt<P, T, 16>(p, s, vec_in, sms, stream);
    case 32: return launch_simt<P, T, 32>(p, s, vec_in, sms, stream);
    case 64: return launch_simt<P, T, 64>(p, s, vec_in, sms, stream);
    default: return launch_simt<P, T, 0>(p, s, vec_in, sms, stream);
  }
}

template <class P>
void run_dtype(at::ScalarType st, const P& p, const Sizes& s, bool vec_in, int device) {
  switch (st) {
    case at::kFloat: return run<P, float>(p, s, vec_in, device);
    case at::kHalf: return run<P, __half>(p, s, vec_in, device);
    case at::kBFloat16: return run<P, __nv_bfloat16>(p, s, vec_in, device);
    default: TORCH_CHECK(false, "window_attention: unsupported dtype ", st);  // checked before
  }
}

// 16-byte vector loads are legal when every gathered row start and head slice is 16-byte aligned:
// the base pointers, and all strides / channel offsets in whole vectors.
bool vectorizable(std::initializer_list<const void*> ptrs, std::initializer_list<int64_t> elems,
                  int64_t esize) {
  const int64_t vec = 16 / esize;
  for (const void* ptr : ptrs)
    if (!cuda_launch::is_aligned16(ptr)) return false;
  for (int64_t e : elems)
    if (e % vec != 0) return false;
  return true;
}

// Only the channel axis must be unit-stride; everything else is read through its strides.
at::Tensor channels_unit_stride(const at::Tensor& t) {
  return t.size(-1) <= 1 || t.stride(-1) == 1 ? t : t.contiguous();
}

void check_cuda(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.is_cuda(), name, " must be a CUDA tensor here, got ", describe(t));
}

// ---------------------------------------------------------------------------------------------
// Entries
// ---------------------------------------------------------------------------------------------
at::Tensor window_attention_tsa_cuda(const at::Tensor& qkv_in, int64_t heads) {
  check_tsa(qkv_in, heads);
  check_cuda(qkv_in, "qkv");
  const c10::cuda::CUDAGuard guard(qkv_in.device());
  const at::Tensor qkv = channels_unit_stride(qkv_in);
  const int64_t N = qkv.size(0), T = qkv.size(1), C = qkv.size(2) / 3, d = C / heads;
  at::Tensor out = at::empty({N, T, C}, qkv.options().memory_format(at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  const char* base = static_cast<const char*>(qkv.const_data_ptr());
  const int64_t es = qkv.element_size();
  TsaProblem p{base, base + C * es, base + 2 * C * es, out.mutable_data_ptr(),
               T, C, qkv.stride(0), qkv.stride(1)};
  const Sizes s{N, T, T, static_cast<int>(heads), static_cast<int>(d), 0};
  const bool vec = vectorizable({base}, {qkv.stride(0), qkv.stride(1), C, d}, es);
  run_dtype(qkv.scalar_type(), p, s, vec, qkv.get_device());
  return out;
}

at::Tensor window_attention_ssa_cuda(const at::Tensor& qkv_in, int64_t heads, int64_t window,
                                     int64_t shift, const at::Tensor& table) {
  check_ssa(qkv_in, heads, window, shift, table);
  check_cuda(qkv_in, "qkv");  // check_ssa puts rel_bias_table on qkv's device
  const c10::cuda::CUDAGuard guard(qkv_in.device());
  const at::Tensor qkv = channels_unit_stride(qkv_in);
  const int64_t B = qkv.size(0), H = qkv.size(1), W = qkv.size(2), C = qkv.size(3) / 3;
  const int64_t d = C / heads;
  at::Tensor out =
      at::empty({B, H, W, C}, qkv.options().memory_format(at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  const char* base = static_cast<const char*>(qkv.const_data_ptr());
  const int64_t es = qkv.element_size();
  SsaProblem p{};
  p.q = base;
  p.k = base + C * es;
  p.v = base + 2 * C * es;
  p.o = out.mutable_data_ptr();
  p.H = H;
  p.W = W;
  p.C = C;
  p.s_b = qkv.stride(0);
  p.s_h = qkv.stride(1);
  p.s_w = qkv.stride(2);
  p.w = static_cast<int>(window);
  p.shift = static_cast<int>(shift);
  p.nwy = static_cast<int>(H / window);
  p.nwx = static_cast<int>(W / window);
  p.table = table.const_data_ptr();  // read in place: any strides, float32 or qkv's dtype
  p.tab_s0 = table.stride(0);
  p.tab_s1 = table.stride(1);
  p.table_f32 = table.scalar_type() == at::kFloat;
  const int64_t nb = (2 * window - 1) * (2 * window - 1);
  const Sizes s{B * p.nwy * p.nwx, window * window, window * window, static_cast<int>(heads),
                static_cast<int>(d), static_cast<int>(nb)};
  const bool vec =
      vectorizable({base}, {qkv.stride(0), qkv.stride(1), qkv.stride(2), C, d}, es);
  run_dtype(qkv.scalar_type(), p, s, vec, qkv.get_device());
  return out;
}

at::Tensor window_attention_pca_cuda(const at::Tensor& q_in, const at::Tensor& k_in,
                                     const at::Tensor& v_in, int64_t heads,
                                     const at::Tensor& key_valid) {
  check_pca(q_in, k_in, v_in, heads, key_valid);
  check_cuda(q_in, "q");  // check_pca puts k, v and key_valid on q's device
  const c10::cuda::CUDAGuard guard(q_in.device());
  const at::Tensor q = channels_unit_stride(q_in), k = channels_unit_stride(k_in),
                   v = channels_unit_stride(v_in);
  const int64_t B = q.size(0), Nq = q.size(1), Nk = k.size(1), C = q.size(2), d = C / heads;
  at::Tensor out = at::empty({B, Nq, C}, q.options().memory_format(at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  if (Nk == 0) return out.zero_();  // no keys at all: every sample is a zero tile
  PcaProblem p{q.const_data_ptr(), k.const_data_ptr(), v.const_data_ptr(),
               out.mutable_data_ptr(), key_valid.const_data_ptr<bool>(),
               Nq, Nk, C, q.stride(0), q.stride(1), k.stride(0), k.stride(1), v.stride(0),
               v.stride(1), key_valid.stride(0), key_valid.stride(1)};
  const Sizes s{B, Nq, Nk, static_cast<int>(heads), static_cast<int>(d), 0};
  const bool vec = vectorizable({p.q, p.k, p.v},
                                {q.stride(0), q.stride(1), k.stride(0), k.stride(1), v.stride(0),
                                 v.stride(1), d},
                                q.element_size());
  run_dtype(q.scalar_type(), p, s, vec, q.get_device());
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) {
  m.impl("window_attention_tsa", &window_attention_tsa_cuda);
  m.impl("window_attention_ssa", &window_attention_ssa_cuda);
  m.impl("window_attention_pca", &window_attention_pca_cuda);
}

}  // namespace priormotion
