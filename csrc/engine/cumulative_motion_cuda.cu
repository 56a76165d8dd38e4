// SPDX-License-Identifier: Apache-2.0
// M0 of the PriorMotion engine on CUDA (engine/cumulative_motion.h): one thread per (b, y, x),
// adjacent threads on adjacent x, so every (t, c) plane of m0f is written coalesced; a float32
// running sum over t in time order, as ATen's CUDA cumsum (its outer-dimension scan: acc = 0, then
// acc += x_t, written each step), each step also rounded to nearest even into the engine dtype.
// It replaces ATen's four passes (the strided view made contiguous, the float32 conversion, the
// scan, the .to(dtype)): about 38 us of a PriorMotion frame at 256 x 256 on an H200 (session 15),
// and with m0_cells_last the local-motion conv's NCHW -> channels-last copy of m0 (13 us).
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <algorithm>
#include <cfloat>
#include <tuple>

#include "common/cuda_launch.cuh"
#include "common/check.h"
#include "engine/cumulative_motion.h"

namespace priormotion::engine {
namespace {

struct Geometry {
  int64_t B, T, C, H, W;
  int64_t sb, st, sc, sy, sx;  // inc's strides
};

// One thread per (b, y, x): its T * C increments, then the running sums of each of its C channels
// in time order. m0 (when written) is addressed through its own strides: contiguous, or with the
// cell's T * C values contiguous (m0_cells_last), which is what the local-motion convolution reads
// as a channels-last (B, T * C, H, W) map.
template <typename TI, typename TO>
__global__ void cumulative_motion_kernel(const TI* __restrict__ in, float* __restrict__ m0f,
                                         TO* __restrict__ m0, Geometry g, int64_t ot, int64_t oc,
                                         int64_t oy, int64_t ox, int64_t ob) {
  const int64_t plane = g.H * g.W, n = g.B * plane;
  for (int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; i < n;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t x = i % g.W, y = (i / g.W) % g.H, b = i / plane;
    for (int64_t c = 0; c < g.C; ++c) {
      const TI* p = in + b * g.sb + c * g.sc + y * g.sy + x * g.sx;
      float acc = 0.0f;
      for (int64_t t = 0; t < g.T; ++t) {
        acc += static_cast<float>(p[t * g.st]);
        m0f[((b * g.T + t) * g.C + c) * plane + y * g.W + x] = acc;
        if (m0 != nullptr) m0[b * ob + t * ot + c * oc + y * oy + x * ox] = static_cast<TO>(acc);
      }
    }
  }
}

// The engine's case: C = 2, T known at compile time, and each cell's T * 2 increments one
// contiguous run at channels [C0, C0 + 2T) of a cell of CELL contiguous channels: the heads'
// output is a channels-last map (CUDA: 48 channels, the class logits at 0..4, the motion at 5..44,
// the state logits at 45..46), so the run starts C0 = 5 elements into a 16-byte-aligned cell; a
// dense (B, H, W, T, C) buffer is C0 = 0, CELL = 2T. One thread per cell reads the 16-byte vectors
// that cover its run, all issued before the first sum, writes m0f plane by plane (coalesced across
// x) and a cells-last m0 as 16-byte stores of its run. Same sums in the same order as the generic
// kernel, so the same bits. (Session 17's version took only C0 = 0, CELL = 2T, which the engine's
// views never are: its frames ran the generic kernel, 2T dependent scalar loads a thread, and were
// slower than ATen's four passes.)
// With PROBS (the heads' layout only: classes at channels [0, C0), states the NS after the run),
// the whole cell is read and the class and state softmaxes written as probs (B, C0 + NS, H, W)
// float32 contiguous, plane by plane: ATen's spatial softmax of each in float32 (its kernel for
// these sizes: one thread a cell, the channels in order): m = the max from numeric lowest, s = the
// sum of expf(x - m) from 0 in channel order, then expf(x - m) / s; the same bits.
template <int N, typename TI>
__device__ __forceinline__ void softmax_planes(const TI* e, float* out, int64_t plane) {
  float m = -FLT_MAX;
#pragma unroll
  for (int c = 0; c < N; ++c) {
    const float v = static_cast<float>(e[c]);
    m = m < v ? v : m;
  }
  float s = 0.0f;
#pragma unroll
  for (int c = 0; c < N; ++c) s += expf(static_cast<float>(e[c]) - m);
#pragma unroll
  for (int c = 0; c < N; ++c) out[c * plane] = expf(static_cast<float>(e[c]) - m) / s;
}

template <typename TI, typename TO, int T, int C0, int CELL, bool PROBS = false, int NS = 0>
__global__ void cumulative_motion_cells_kernel(const TI* __restrict__ cell0, float* __restrict__ m0f,
                                               TO* __restrict__ m0, int64_t cells, int64_t plane,
                                               bool m0_cells_last, float* __restrict__ probs) {
  constexpr int L = 2 * T;  // one cell's run
  constexpr int EV = 16 / sizeof(TI);  // elements a vector
  static_assert((CELL * sizeof(TI)) % 16 == 0 && (L * sizeof(TO)) % 16 == 0 &&
                    C0 + L + NS <= CELL,
                "16-byte-aligned cells that hold the run (and the states); whole output vectors");
  constexpr int LO = PROBS ? 0 : C0, HI = PROBS ? C0 + L + NS : C0 + L;  // the channels read
  constexpr int V0 = LO / EV, NI = (HI + EV - 1) / EV - V0, OFF = C0 - V0 * EV;
  constexpr int NO = L * sizeof(TO) / 16;
  for (int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; i < cells;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t b = i / plane, yx = i - b * plane;
    union { uint4 v[NI]; TI e[NI * EV]; } src;
    const uint4* ip = reinterpret_cast<const uint4*>(cell0 + i * CELL) + V0;
#pragma unroll
    for (int v = 0; v < NI; ++v) src.v[v] = __ldg(ip + v);
    if constexpr (PROBS) {
      float* pp = probs + b * (C0 + NS) * plane + yx;
      softmax_planes<C0>(src.e, pp, plane);                      // the classes
      softmax_planes<NS>(src.e + C0 + L, pp + C0 * plane, plane);  // the states
    }
    union { uint4 v[NO]; TO e[L]; } dst;
    float acc0 = 0.0f, acc1 = 0.0f;
    float* fp = m0f + b * L * plane + yx;
#pragma unroll
    for (int t = 0; t < T; ++t) {
      acc0 += static_cast<float>(src.e[OFF + 2 * t]);
      acc1 += static_cast<float>(src.e[OFF + 2 * t + 1]);
      fp[(2 * t) * plane] = acc0;
      fp[(2 * t + 1) * plane] = acc1;
      dst.e[2 * t] = static_cast<TO>(acc0);
      dst.e[2 * t + 1] = static_cast<TO>(acc1);
    }
    if (m0 == nullptr) continue;
    if (m0_cells_last) {
      uint4* op = reinterpret_cast<uint4*>(m0 + i * L);
#pragma unroll
      for (int v = 0; v < NO; ++v) op[v] = dst.v[v];
    } else {
      TO* op = m0 + b * L * plane + yx;
#pragma unroll
      for (int j = 0; j < L; ++j) op[j * plane] = dst.e[j];
    }
  }
}

constexpr int kEngineSteps = 20;  // the engines' out_seq_len (checked when a checkpoint loads)
// The CUDA heads' map (MotionNetEngine): 48 channels a cell, the motion from channel 5 (after the
// 5 class logits).
constexpr int kHeadsCell = 48, kHeadsMotion0 = 5, kHeadsStates = 2;

// The run-per-cell layouts of the fast kernel: cells of `cell` contiguous channels, the run `c0`
// elements into each, cells 16-byte aligned (then so is every cell: 48 or 40 elements of 2 or 4
// bytes are whole vectors): 1 for the heads' 48-channel map (c0 = 5), 2 for a dense run (c0 = 0),
// 0 for any other layout (the generic kernel). The kernel reads whole cells, so they must lie
// inside inc's storage (the c0 elements before inc's first value too), not only be laid out so.
int run_layout(const at::Tensor& inc) {
  if (inc.dim() != 5 || inc.size(1) != kEngineSteps || inc.size(2) != 2) return 0;
  const int64_t n = inc.size(0) * inc.size(3) * inc.size(4), W = inc.size(4), H = inc.size(3);
  const auto cells_of = [&](int64_t cell, int64_t c0) {
    const int64_t first = inc.storage_offset() - c0;  // element of the first cell's channel 0
    const auto base = reinterpret_cast<uintptr_t>(inc.const_data_ptr()) - c0 * inc.element_size();
    return inc.stride(2) == 1 && inc.stride(1) == 2 && inc.stride(4) == cell &&
           inc.stride(3) == W * cell && (inc.size(0) == 1 || inc.stride(0) == H * W * cell) &&
           base % 16 == 0 && first >= 0 &&
           (first + n * cell) * static_cast<int64_t>(inc.element_size()) <=
               static_cast<int64_t>(inc.storage().nbytes());
  };
  return cells_of(kHeadsCell, kHeadsMotion0) ? 1 : cells_of(2 * kEngineSteps, 0) ? 2 : 0;
}

// cumulative_motion_cuda, and with probs (a (B, 7, H, W) float32 buffer; only where inc is the
// heads' layout, which the caller checked) the class and state softmaxes in the same pass.
std::pair<at::Tensor, at::Tensor> m0_pass(const at::Tensor& inc, at::ScalarType dtype,
                                          bool m0_cells_last, float* probs) {
  TORCH_CHECK(inc.is_cuda() && inc.dim() == 5 && is_float_type(inc.scalar_type()) &&
                  is_float_type(dtype),
              "cumulative_motion_cuda: inc must be a float32/bfloat16/float16 CUDA (B, T, C, H, W) "
              "tensor and dtype a float type, got ", describe(inc), " and ", dtype);
  const c10::cuda::CUDAGuard guard(inc.device());
  at::Tensor m0f = at::empty(inc.sizes(), inc.options().dtype(at::kFloat));
  const Geometry g{inc.size(0), inc.size(1), inc.size(2), inc.size(3), inc.size(4),
                   inc.stride(0), inc.stride(1), inc.stride(2), inc.stride(3), inc.stride(4)};
  at::Tensor m0;
  if (dtype == at::kFloat && !m0_cells_last)
    m0 = m0f;
  else if (m0_cells_last)  // (B, T, C, H, W) over a (B, H, W, T, C) buffer
    m0 = at::empty({g.B, g.H, g.W, g.T, g.C}, inc.options().dtype(dtype)).permute({0, 3, 4, 1, 2});
  else
    m0 = at::empty(inc.sizes(), inc.options().dtype(dtype));
  const int64_t n = g.B * g.H * g.W;
  if (n == 0 || g.T == 0) return {m0f, m0};
  constexpr int kThreads = 256;
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, inc.device().index()));
  const int blocks = static_cast<int>(std::min<int64_t>((n + kThreads - 1) / kThreads, sms * 8));
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const int cells = cuda_launch::is_aligned16(m0) ? run_layout(inc) : 0;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, inc.scalar_type(), "cumulative_motion", [&] {
    using TI = scalar_t;
    const auto go = [&](auto out_tag) {
      using TO = decltype(out_tag);
      TO* out = m0.is_same(m0f) ? nullptr : static_cast<TO*>(m0.mutable_data_ptr());
      if (cells == 1 && probs != nullptr) {
        cumulative_motion_cells_kernel<TI, TO, kEngineSteps, kHeadsMotion0, kHeadsCell, true,
                                       kHeadsStates>
            <<<blocks, kThreads, 0, stream>>>(inc.const_data_ptr<TI>() - kHeadsMotion0,
                                              m0f.mutable_data_ptr<float>(), out, n, g.H * g.W,
                                              m0_cells_last, probs);
        return;
      }
      TORCH_CHECK(probs == nullptr, "cumulative_motion_cuda: the softmaxes need the heads' layout");
      if (cells == 1) {  // the cells start kHeadsMotion0 elements before inc's first value
        cumulative_motion_cells_kernel<TI, TO, kEngineSteps, kHeadsMotion0, kHeadsCell>
            <<<blocks, kThreads, 0, stream>>>(inc.const_data_ptr<TI>() - kHeadsMotion0,
                                              m0f.mutable_data_ptr<float>(), out, n, g.H * g.W,
                                              m0_cells_last, nullptr);
        return;
      }
      if (cells == 2) {
        cumulative_motion_cells_kernel<TI, TO, kEngineSteps, 0, 2 * kEngineSteps>
            <<<blocks, kThreads, 0, stream>>>(inc.const_data_ptr<TI>(),
                                              m0f.mutable_data_ptr<float>(), out, n, g.H * g.W,
                                              m0_cells_last, nullptr);
        return;
      }
      cumulative_motion_kernel<TI, TO><<<blocks, kThreads, 0, stream>>>(
          inc.const_data_ptr<TI>(), m0f.mutable_data_ptr<float>(), out, g, m0.stride(1),
          m0.stride(2), m0.stride(3), m0.stride(4), m0.stride(0));
    };
    switch (dtype) {
      case at::kBFloat16: go(c10::BFloat16{}); break;
      case at::kHalf: go(c10::Half{}); break;
      default: go(float{}); break;  // m0 is m0f (nothing more to write) or its cells-last copy
    }
  });
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {m0f, m0};
}

// Whether cls and st are the class and state logits of the same heads map as inc (what the
// run-per-cell kernel reads around inc's run): the same storage, cells, batch and grid, and the
// channels just before and just after the run.
bool heads_views(const at::Tensor& inc, const at::Tensor& cls, const at::Tensor& st) {
  const auto same_cells = [&](const at::Tensor& t, int64_t channels, int64_t offset) {
    return t.dim() == 4 && t.scalar_type() == inc.scalar_type() && t.device() == inc.device() &&
           t.size(0) == inc.size(0) && t.size(1) == channels && t.size(2) == inc.size(3) &&
           t.size(3) == inc.size(4) && t.stride(1) == 1 && t.stride(0) == inc.stride(0) &&
           t.stride(2) == inc.stride(3) && t.stride(3) == inc.stride(4) &&
           t.storage().is_alias_of(inc.storage()) &&
           t.storage_offset() == inc.storage_offset() + offset;
  };
  return inc.dim() == 5 && inc.size(2) == 2 && same_cells(cls, kHeadsMotion0, -kHeadsMotion0) &&
         same_cells(st, kHeadsStates, inc.size(1) * 2);
}

}  // namespace

std::pair<at::Tensor, at::Tensor> cumulative_motion_cuda(const at::Tensor& inc, at::ScalarType dtype,
                                                         bool m0_cells_last) {
  return m0_pass(inc, dtype, m0_cells_last, nullptr);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> heads_front_cuda(const at::Tensor& inc,
                                                                const at::Tensor& cls_logits,
                                                                const at::Tensor& state_logits,
                                                                at::ScalarType dtype,
                                                                bool m0_cells_last) {
  if (!inc.is_cuda() || !heads_views(inc, cls_logits, state_logits) || run_layout(inc) != 1) {
    auto [m0f, m0] = m0_pass(inc, dtype, m0_cells_last, nullptr);
    return {at::Tensor(), m0f, m0};
  }
  const c10::cuda::CUDAGuard guard(inc.device());
  at::Tensor probs = at::empty({inc.size(0), kHeadsMotion0 + kHeadsStates, inc.size(3), inc.size(4)},
                               inc.options().dtype(at::kFloat));
  auto [m0f, m0] = m0_pass(inc, dtype, m0_cells_last, probs.mutable_data_ptr<float>());
  return {probs, m0f, m0};
}

}  // namespace priormotion::engine
