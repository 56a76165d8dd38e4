// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of motion_outputs: one thread per cell (adjacent threads take adjacent cells of a row,
// so every plane is read and written coalesced). It writes the float32 copies of the cell's logits
// and increments while it reads them for motion_postprocess's rules (the same float64 sums, the
// same argmax, the same norm: bit-exact with motion_postprocess). Captured under a
// motion_heads_detail::CaptureOutputsScope, the launch reads its five output pointers from the
// scope's device table instead of its arguments (motion_heads_graph.h), so that a graph replay can
// write a fresh frame's tensors.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cstddef>

#include "ops/motion_heads/motion_heads_graph.h"
#include "ops/motion_postprocess/motion_postprocess.h"

namespace priormotion {
namespace {

using motion_postprocess_detail::Params;

// In the table's order (motion_heads_detail::OutputPointers).
struct Outputs {
  float *inc, *cls, *state, *disp;
  bool* keep;
};
static_assert(sizeof(Outputs) == sizeof(motion_heads_detail::OutputPointers) &&
                  offsetof(Outputs, disp) == 3 * sizeof(void*) &&
                  offsetof(Outputs, keep) == 4 * sizeof(void*),
              "Outputs is laid out as OutputPointers");

// n strided logits -> their float32 copies at dst (plane stride), and torch's argmax of the values
// as given: the first NaN wins, otherwise the first maximum (motion_postprocess's rule).
template <typename T>
__device__ __forceinline__ int copy_argmax(const T* p, int64_t n, int64_t stride, float* dst,
                                           int64_t plane) {
  using acc_t = at::opmath_type<T>;
  int best = 0;
  acc_t bv = static_cast<acc_t>(p[0]);
  dst[0] = static_cast<float>(p[0]);
  for (int64_t i = 1; i < n; ++i) {
    const T v = p[i * stride];
    dst[i * plane] = static_cast<float>(v);
    const acc_t a = static_cast<acc_t>(v);
    if (!isnan(bv) && (a > bv || isnan(a))) {
      bv = a;
      best = static_cast<int>(i);
    }
  }
  return best;
}

template <typename TI>
__global__ void motion_outputs_kernel(Params p, const TI* __restrict__ inc,
                                      const TI* __restrict__ cls, const TI* __restrict__ st,
                                      Outputs o_arg, const Outputs* __restrict__ table) {
  const Outputs o = table ? *table : o_arg;
  const int64_t cells = p.B * p.H * p.W, plane = p.H * p.W;
  for (int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; i < cells;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t w = i % p.W, h = (i / p.W) % p.H, b = i / (p.W * p.H);
    const int64_t hw = h * p.W + w;
    const int sa = copy_argmax(st + b * p.st_s[0] + h * p.st_s[2] + w * p.st_s[3], 2, p.st_s[1],
                               o.state + b * 2 * plane + hw, plane);
    const int ca = copy_argmax(cls + b * p.cls_s[0] + h * p.cls_s[2] + w * p.cls_s[3], p.C,
                               p.cls_s[1], o.cls + b * p.C * plane + hw, plane);
    const TI* ib = inc + b * p.inc_s[0] + h * p.inc_s[3] + w * p.inc_s[4];
    float* ic = o.inc + b * p.T * 2 * plane + hw;
    double dx = 0.0, dy = 0.0;
    for (int64_t t = 0; t < p.T; ++t) {
      const TI vx = ib[t * p.inc_s[1]], vy = ib[t * p.inc_s[1] + p.inc_s[2]];
      ic[(2 * t) * plane] = static_cast<float>(vx);
      ic[(2 * t + 1) * plane] = static_cast<float>(vy);
      dx += static_cast<double>(vx);
      dy += static_cast<double>(vy);
    }
    // NB: as motion_postprocess: __dsqrt_rn and no FMA contraction, bit-identical to std::sqrt.
    const double n2 = __dadd_rn(__dmul_rn(dx, dx), __dmul_rn(dy, dy));
    const bool kept = __dsqrt_rn(n2) > p.threshold && sa == 1 && ca != 0;
    o.keep[i] = kept;
    float* ob = o.disp + b * p.T * 2 * plane + hw;
    dx = dy = 0.0;
    for (int64_t t = 0; t < p.T; ++t) {  // the running sums (the input again: L1/L2-resident)
      dx += static_cast<double>(ib[t * p.inc_s[1]]);
      dy += static_cast<double>(ib[t * p.inc_s[1] + p.inc_s[2]]);
      ob[(2 * t) * plane] = kept ? static_cast<float>(dx) : 0.0f;
      ob[(2 * t + 1) * plane] = kept ? static_cast<float>(dy) : 0.0f;
    }
  }
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> motion_outputs_cuda(
    const at::Tensor& inc, const at::Tensor& cls, const at::Tensor& state, double threshold) {
  motion_postprocess_detail::check_inputs(inc, cls, state, threshold);
  TORCH_CHECK(inc.is_cuda(), "increments must be a CUDA tensor here, got ", describe(inc));
  const c10::cuda::CUDAGuard guard(inc.device());
  const Params p = motion_postprocess_detail::params_of(inc, cls, state, threshold);
  const at::TensorOptions f32 = inc.options().dtype(at::kFloat);
  at::Tensor inc32 = at::empty({p.B, p.T, 2, p.H, p.W}, f32);
  at::Tensor cls32 = at::empty({p.B, p.C, p.H, p.W}, f32), st32 = at::empty({p.B, 2, p.H, p.W}, f32);
  at::Tensor disp = at::empty({p.B, p.T, 2, p.H, p.W}, f32);
  at::Tensor keep = at::empty({p.B, p.H, p.W}, inc.options().dtype(at::kBool));
  const int64_t cells = p.B * p.H * p.W;
  if (cells == 0) return {inc32, cls32, st32, disp, keep};
  const Outputs o{inc32.mutable_data_ptr<float>(), cls32.mutable_data_ptr<float>(),
                  st32.mutable_data_ptr<float>(), disp.mutable_data_ptr<float>(),
                  keep.mutable_data_ptr<bool>()};
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  bool use_table = false;  // motion_heads_graph.h: captured under a CaptureOutputsScope
  motion_heads_detail::CapturedOutputs* c = motion_heads_detail::capturing_outputs();
  if (c != nullptr) {
    cudaStreamCaptureStatus status = cudaStreamCaptureStatusNone;
    C10_CUDA_CHECK(cudaStreamIsCapturing(stream, &status));
    use_table = status == cudaStreamCaptureStatusActive && c->launches++ == 0;
  }
  constexpr int kThreads = 256;
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, inc.device().index()));
  const int blocks = static_cast<int>(std::min<int64_t>((cells + kThreads - 1) / kThreads, sms * 8));
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, inc.scalar_type(), "motion_outputs", [&] {
    const Outputs* table = nullptr;
    if (use_table) {
      motion_heads_detail::register_table_kernel(
          reinterpret_cast<const void*>(motion_outputs_kernel<scalar_t>));
      table = static_cast<const Outputs*>(c->table);
      c->captured = {o.inc, o.cls, o.state, o.disp, o.keep};
    }
    motion_outputs_kernel<scalar_t><<<blocks, kThreads, 0, stream>>>(
        p, inc.const_data_ptr<scalar_t>(), cls.const_data_ptr<scalar_t>(),
        state.const_data_ptr<scalar_t>(), o, table);
  });
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {inc32, cls32, st32, disp, keep};
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("motion_outputs", &motion_outputs_cuda); }

}  // namespace priormotion
