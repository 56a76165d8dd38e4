// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of lstm_final_state: the whole recurrence in one launch.
//
// Step by step through cuBLAS, PriorMotion's instance LSTM (N = 64 rows a sample, T = 20, I = 15,
// H = 64) is 20 hidden GEMMs of (64 x 64) x (64 x 256) that each take a split-K SIMT kernel and
// its reduction, plus 20 gate kernels: ~7 us a step in the H200 profile for ~1 MFLOP of work.
// Here a block owns R rows for all T steps and has one thread per gate column j (4H threads):
// thread j keeps W_hh[j, :] in registers and W_ih^T in shared memory, and per step computes
// gate j of its R rows (bias + x_t . W_ih[j] + h_{t-1} . W_hh[j], float32 FMAs in k order);
// then thread (r, u) applies the gate math to hidden unit u of row r and keeps c in a register.
// h_{t-1} and x_t are read from shared memory as broadcasts. Two barriers a step.
//
// The recurrence is a chain of T dependent steps, so its time is a step's latency times T. R = 4
// rows a block (four independent FMA chains a thread) suits many rows; PriorMotion's 64 instances
// at batch 1 made only 16 blocks on 132 SMs, each issuing 4 rows' work a step. So by default
// (read at each call; PRIORMOTION_LSTM_ROWS=4 keeps the fixed R = 4 route without prefetch)
// R = 1 (one block a row, a quarter of the instructions a step) where the rows fit 2 blocks an SM,
// and x_{t+1} is loaded into registers during step t, so no step waits on global memory: 29
// against 50 us in PriorMotion's H200 frame (session 29), and 16 us off its replay with the
// graph's priorities (session 32). With PRIORMOTION_LSTM_PRE=1 (opt-in: not faster in the frame,
// session 33), one-row blocks compute the input products of all T steps first
// (lstm_final_state_row_kernel, where they fit in 48 KB of shared memory), so a step's chain is
// the H-term product alone.
// None of these changes an operation or its order: the same bits.
//
// Shapes outside the instantiations (H not in {16, 32, 64}, or W_ih^T over 48 KB of shared
// memory) take the composite path: the input product of all steps as one GEMM, then per step the
// hidden GEMM and ATen's fused LSTM gate kernel.
#include <ATen/core/Tensor.h>
#include <ATen/ops/_thnn_fused_lstm_cell.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/linear.h>
#include <ATen/ops/mm.h>
#include <ATen/ops/zeros.h>
#include <ATen/ops/zeros_like.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cstdlib>
#include <cstring>

#include "ops/lstm_final_state/lstm_final_state.h"

namespace priormotion {
namespace {

constexpr int kMaxRows = 4;               // rows per block (R <= 4: R * H <= 4H threads update cells)
constexpr int kXPerThread = 4;            // x_t elements a thread prefetches: R * I <= 4 * 4H
constexpr int kMaxSmemBytes = 48 * 1024;  // W_ih^T + the per-step staging, without the opt-in

__device__ __forceinline__ float sigmoid_f(float v) { return 1.0f / (1.0f + expf(-v)); }

// The gate math of one hidden unit from its four pre-activations (i, f, g, o): updates c, returns
// h. Explicit roundings (no contraction left to the compiler), so that every kernel here computes
// the same bits from the same gates.
__device__ __forceinline__ float lstm_cell(float gi, float gf, float gg, float go, float& c) {
  const float ig = sigmoid_f(gi), fg = sigmoid_f(gf), g = tanhf(gg), og = sigmoid_f(go);
  c = __fmaf_rn(fg, c, __fmul_rn(ig, g));
  return __fmul_rn(og, tanhf(c));
}

// Thread j's share of both kernels' weights: row j of W_hh into registers (w), W_ih (G, in)
// transposed into shared wih_t (in, G) by the block, and the returned bias: both biases summed in
// float64 and rounded once, as the CPU kernel does.
template <int H>
__device__ __forceinline__ float load_gate_weights(int j, int in, const float* __restrict__ w_ih,
                                                   const float* __restrict__ w_hh, const float* __restrict__ b_ih,
                                                   const float* __restrict__ b_hh, float* wih_t, float (&w)[H]) {
  constexpr int G = 4 * H;
#pragma unroll
  for (int k = 0; k < H; ++k) w[k] = w_hh[static_cast<int64_t>(j) * H + k];
  for (int e = j; e < in * G; e += G) {
    const int k = e / G, col = e % G;
    wih_t[e] = w_ih[static_cast<int64_t>(col) * in + k];
  }
  return static_cast<float>(static_cast<double>(b_ih[j]) + static_cast<double>(b_hh[j]));
}

// Shared memory: wih_t [I][4H] (thread j reads column j: consecutive threads, consecutive words),
// h [kRows][H], x [kRows][I], gates [kRows][4H].
template <int H, int kRows, bool kPrefetch>
__global__ void __launch_bounds__(4 * H)
    lstm_final_state_kernel(const float* __restrict__ x, const float* __restrict__ w_ih,
                            const float* __restrict__ w_hh, const float* __restrict__ b_ih,
                            const float* __restrict__ b_hh, float* __restrict__ h_out,
                            float* __restrict__ c_out, int n, int t_steps, int in) {
  constexpr int G = 4 * H;
  extern __shared__ float smem[];
  float* wih_t = smem;              // in * G
  float* hs = wih_t + in * G;       // kRows * H
  float* xs = hs + kRows * H;       // kRows * in
  float* gs = xs + kRows * in;      // kRows * G
  const int j = threadIdx.x;        // gate column
  const int row0 = blockIdx.x * kRows;
  const int rows = min(kRows, n - row0);

  float w[H];
  const float bias = load_gate_weights<H>(j, in, w_ih, w_hh, b_ih, b_hh, wih_t, w);
  for (int e = j; e < kRows * H; e += G) hs[e] = 0.0f;
  // The cell update's thread mapping: thread (r, u) = (j / H, j % H) owns c[r][u].
  const int ur = j / H, uu = j % H;
  float c = 0.0f;

  // Element e = j + q * G of x_s of this block's rows (0 past the last row), one step ahead.
  float xn[kXPerThread];
  const auto load_x = [&](int s) {
#pragma unroll
    for (int q = 0; q < kXPerThread; ++q) {
      const int e = j + q * G, r = e / in, k = e % in;
      xn[q] = e < kRows * in && r < rows
                  ? x[(static_cast<int64_t>(row0 + r) * t_steps + s) * in + k]
                  : 0.0f;
    }
  };
  if constexpr (kPrefetch) load_x(0);
  for (int s = 0; s < t_steps; ++s) {
    // The previous step's reads of xs ended at its second barrier.
    if constexpr (kPrefetch) {
#pragma unroll
      for (int q = 0; q < kXPerThread; ++q)
        if (j + q * G < kRows * in) xs[j + q * G] = xn[q];
      if (s + 1 < t_steps) load_x(s + 1);  // in flight through this step's arithmetic
    } else {
      for (int e = j; e < kRows * in; e += G) {  // x_t of this block's rows (0 past the last row)
        const int r = e / in, k = e % in;
        xs[e] = r < rows ? x[(static_cast<int64_t>(row0 + r) * t_steps + s) * in + k] : 0.0f;
      }
    }
    __syncthreads();  // xs and h_{t-1} visible (and the previous step's gates consumed)
    float acc[kRows];
#pragma unroll
    for (int r = 0; r < kRows; ++r) acc[r] = bias;
    for (int k = 0; k < in; ++k) {
      const float wk = wih_t[k * G + j];
#pragma unroll
      for (int r = 0; r < kRows; ++r) acc[r] = fmaf(xs[r * in + k], wk, acc[r]);
    }
#pragma unroll
    for (int k = 0; k < H; k += 4) {
#pragma unroll
      for (int r = 0; r < kRows; ++r) {
        const float4 hv = *reinterpret_cast<const float4*>(hs + r * H + k);
        acc[r] = fmaf(hv.x, w[k], acc[r]);
        acc[r] = fmaf(hv.y, w[k + 1], acc[r]);
        acc[r] = fmaf(hv.z, w[k + 2], acc[r]);
        acc[r] = fmaf(hv.w, w[k + 3], acc[r]);
      }
    }
#pragma unroll
    for (int r = 0; r < kRows; ++r) gs[r * G + j] = acc[r];
    __syncthreads();  // every gate of the step written; h_{t-1} no longer read
    if (ur < kRows) {  // kRows * H <= G: threads past it idle here (none for kRows = 4)
      const float* g = gs + ur * G;
      hs[ur * H + uu] = lstm_cell(g[uu], g[H + uu], g[2 * H + uu], g[3 * H + uu], c);
    }
  }
  if (ur < kRows && ur < rows) {
    const int64_t o = static_cast<int64_t>(row0 + ur) * H + uu;
    h_out[o] = hs[ur * H + uu];  // this thread wrote it: no barrier needed
    c_out[o] = c;
  }
}

// One row a block with the input products of all T steps first: thread j computes
// xg[t][j] = bias + x_t . W_ih[j] (the same fmaf chain, in k order, that the kernel above runs at
// the start of each step) for every t in a prologue, where the T chains are independent, so each
// step of the recurrence is only the H-term product with h_{t-1}, the gates and the cell update.
// The same operations in the same order as lstm_final_state_kernel: the same bits. Shared memory:
// wih_t [I][4H], h [H], gates [4H], the row's x [T][I], xg [T][4H].
template <int H>
__global__ void __launch_bounds__(4 * H)
    lstm_final_state_row_kernel(const float* __restrict__ x, const float* __restrict__ w_ih,
                                const float* __restrict__ w_hh, const float* __restrict__ b_ih,
                                const float* __restrict__ b_hh, float* __restrict__ h_out,
                                float* __restrict__ c_out, int t_steps, int in) {
  constexpr int G = 4 * H;
  extern __shared__ float smem[];
  // h first after W_ih^T: its float4 reads need a 16-byte offset, which t_steps * in need not be.
  float* wih_t = smem;                  // in * G
  float* hs = wih_t + in * G;           // H
  float* gs = hs + H;                   // G
  float* xs = gs + G;                   // t_steps * in
  float* xg = xs + t_steps * in;        // t_steps * G
  const int j = threadIdx.x;            // gate column
  const int64_t row = blockIdx.x;
  float w[H];
  const float bias = load_gate_weights<H>(j, in, w_ih, w_hh, b_ih, b_hh, wih_t, w);
  const float* xr = x + row * t_steps * in;
  for (int e = j; e < t_steps * in; e += G) xs[e] = xr[e];
  if (j < H) hs[j] = 0.0f;
  __syncthreads();
  for (int s = 0; s < t_steps; ++s) {  // independent chains: no step waits on another here
    float acc = bias;
    for (int k = 0; k < in; ++k) acc = fmaf(xs[s * in + k], wih_t[k * G + j], acc);
    xg[s * G + j] = acc;  // read back by thread j only
  }
  const int uu = j;  // threads j < H own c[j] and h[j]
  float c = 0.0f;
  for (int s = 0; s < t_steps; ++s) {
    float acc = xg[s * G + j];
#pragma unroll
    for (int k = 0; k < H; k += 4) {
      const float4 hv = *reinterpret_cast<const float4*>(hs + k);
      acc = fmaf(hv.x, w[k], acc);
      acc = fmaf(hv.y, w[k + 1], acc);
      acc = fmaf(hv.z, w[k + 2], acc);
      acc = fmaf(hv.w, w[k + 3], acc);
    }
    gs[j] = acc;
    __syncthreads();  // every gate of the step written; h_{t-1} no longer read
    if (uu < H) hs[uu] = lstm_cell(gs[uu], gs[H + uu], gs[2 * H + uu], gs[3 * H + uu], c);
    __syncthreads();  // h_t visible; the gates consumed before the next step rewrites them
  }
  if (uu < H) {
    h_out[row * H + uu] = hs[uu];
    c_out[row * H + uu] = c;
  }
}

size_t row_smem_bytes(int64_t H, int64_t in, int64_t t) {
  return static_cast<size_t>(in * 4 * H + t * in + t * 4 * H + H + 4 * H) * sizeof(float);
}

size_t smem_bytes(int64_t H, int64_t in, int64_t rows) {
  return static_cast<size_t>(in * 4 * H + rows * H + rows * in + rows * 4 * H) * sizeof(float);
}

bool fused_supported(int64_t H, int64_t in) {
  return (H == 16 || H == 32 || H == 64) && smem_bytes(H, in, kMaxRows) <= kMaxSmemBytes;
}

// The default: the x prefetch, and R = 1 where one block a row still leaves at most 2 blocks an
// SM (see the top). PRIORMOTION_LSTM_ROWS=4: R = 4 without prefetch, session 19's kernel.
// (The prefetch holds kXPerThread elements a thread: R * I <= kXPerThread * 4H.)
bool tuned_route(int64_t H, int64_t in) {
  const char* v = std::getenv("PRIORMOTION_LSTM_ROWS");
  return !(v != nullptr && std::strcmp(v, "4") == 0) && kMaxRows * in <= kXPerThread * 4 * H;
}
// $PRIORMOTION_LSTM_PRE=1 (opt-in): one-row blocks compute all steps' input products first. The
// same bits; not faster in PriorMotion's frame (session 33: within +-7 us of the per-step form on
// an H200, 2 of 4 rounds), so the per-step form stays the default.
bool pre_route_on() {
  const char* v = std::getenv("PRIORMOTION_LSTM_PRE");
  return v != nullptr && std::strcmp(v, "1") == 0;
}
int rows_per_block(int64_t n, bool tuned) {
  const int sms = at::cuda::getCurrentDeviceProperties()->multiProcessorCount;
  return tuned && n <= 2 * static_cast<int64_t>(sms) ? 1 : kMaxRows;
}

// Shapes the kernel does not instantiate: the step-by-step ATen composite (graph-capturable).
std::tuple<at::Tensor, at::Tensor> composite(const at::Tensor& x, const at::Tensor& w_ih,
                                             const at::Tensor& w_hh, const at::Tensor& b_ih,
                                             const at::Tensor& b_hh, int64_t H) {
  const int64_t n = x.size(0), t = x.size(1), in = x.size(2);
  at::Tensor h = at::zeros({n, H}, x.options()), c = at::zeros_like(h);
  const at::Tensor xg =
      at::linear(x.transpose(0, 1).reshape({t * n, in}), w_ih).view({t, n, 4 * H});
  const at::Tensor whh_t = w_hh.t();
  for (int64_t s = 0; s < t; ++s) {
    auto cell = at::_thnn_fused_lstm_cell(xg.select(0, s), at::mm(h, whh_t), c, b_ih, b_hh);
    h = std::get<0>(cell);
    c = std::get<1>(cell);
  }
  return {h.contiguous(), c.contiguous()};
}

std::tuple<at::Tensor, at::Tensor> lstm_final_state_cuda(const at::Tensor& x_in,
                                                         const at::Tensor& w_ih_in,
                                                         const at::Tensor& w_hh_in,
                                                         const at::Tensor& b_ih_in,
                                                         const at::Tensor& b_hh_in) {
  const int64_t H = lstm_final_state_detail::check_inputs(x_in, w_ih_in, w_hh_in, b_ih_in, b_hh_in);
  TORCH_CHECK(x_in.is_cuda(), "x must be a CUDA tensor here, got ", describe(x_in));
  c10::cuda::CUDAGuard guard(x_in.device());
  const int64_t n = x_in.size(0), t = x_in.size(1), in = x_in.size(2);
  if (n == 0 || t == 0) {
    at::Tensor h = at::zeros({n, H}, x_in.options());
    return {h, at::zeros_like(h)};
  }
  if (!fused_supported(H, in) || n > (int64_t{1} << 30) || t > (int64_t{1} << 30) ||
      n * t * in > (int64_t{1} << 40))
    return composite(x_in, w_ih_in, w_hh_in, b_ih_in, b_hh_in, H);
  const at::Tensor x = x_in.contiguous(), w_ih = w_ih_in.contiguous(), w_hh = w_hh_in.contiguous();
  const at::Tensor b_ih = b_ih_in.contiguous(), b_hh = b_hh_in.contiguous();
  at::Tensor h = at::empty({n, H}, x.options()), c = at::empty({n, H}, x.options());
  const bool tuned = tuned_route(H, in);
  const int rows = rows_per_block(n, tuned);
  const int blocks = static_cast<int>((n + rows - 1) / rows);
  // One row a block: with PRIORMOTION_LSTM_PRE=1 the input products first, where they fit.
  const bool pre = rows == 1 && row_smem_bytes(H, in, t) <= kMaxSmemBytes && pre_route_on();
  const size_t smem = pre ? row_smem_bytes(H, in, t) : smem_bytes(H, in, rows);
  auto stream = c10::cuda::getCurrentCUDAStream();
  const auto launch = [&](auto h_tag) {
    constexpr int Hc = decltype(h_tag)::value;
    const auto go = [&](auto kernel) {
      kernel<<<blocks, 4 * Hc, smem, stream>>>(
          x.const_data_ptr<float>(), w_ih.const_data_ptr<float>(), w_hh.const_data_ptr<float>(),
          b_ih.const_data_ptr<float>(), b_hh.const_data_ptr<float>(), h.mutable_data_ptr<float>(),
          c.mutable_data_ptr<float>(), static_cast<int>(n), static_cast<int>(t),
          static_cast<int>(in));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    };
    if (pre) {
      lstm_final_state_row_kernel<Hc><<<blocks, 4 * Hc, smem, stream>>>(
          x.const_data_ptr<float>(), w_ih.const_data_ptr<float>(), w_hh.const_data_ptr<float>(),
          b_ih.const_data_ptr<float>(), b_hh.const_data_ptr<float>(), h.mutable_data_ptr<float>(),
          c.mutable_data_ptr<float>(), static_cast<int>(t), static_cast<int>(in));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    } else if (!tuned)
      go(lstm_final_state_kernel<Hc, kMaxRows, false>);
    else if (rows == 1)
      go(lstm_final_state_kernel<Hc, 1, true>);
    else
      go(lstm_final_state_kernel<Hc, kMaxRows, true>);
  };
  switch (H) {
    case 16: launch(std::integral_constant<int, 16>{}); break;
    case 32: launch(std::integral_constant<int, 32>{}); break;
    default: launch(std::integral_constant<int, 64>{}); break;  // fused_supported admits 16/32/64
  }
  return {h, c};
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("lstm_final_state", &lstm_final_state_cuda); }

}  // namespace priormotion
