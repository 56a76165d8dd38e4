// SPDX-License-Identifier: Apache-2.0
// The PriorMotion engine's instance inputs on CUDA (engine/instance_inputs.h): everything between
// the instances' top-k and their LSTM in one launch. ATen's route (RVpE::instances) was ~20 small
// kernels on the vector branch's chain: the cells' rows and columns (floor_divide, remainder,
// arange, adds), two gathers, two means, the centres (a cast, three scalar ops, a stack, a
// division), the moved positions and a cat: ~45 us of launches and gaps on an H200 (session 29).
// One warp per (sample, instance, step) writes its LSTM input row, a lane a column; the float32
// operations are ATen's, in its order: centre = (((float)row + 0.5f) - H / 2) * cell, positions and displacements
// divided by scale as ATen's CUDA division by a scalar does it (x * (1 / scale), the reciprocal in
// float32); means as ATen's CUDA mean: the cells summed in its order (aten_sum), times 1 / nc.
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <algorithm>
#include <cstdint>

#include "common/check.h"
#include "engine/instance_inputs.h"

namespace priormotion::engine {
namespace {

struct Params {
  int64_t B, N, T, H, W, w_low, down, off, blk, ncls;
  int64_t m_sb, m_st, m_sc, m_sy, m_sx;  // m0f's strides (B, T, 2, H, W)
  int64_t p_sb, p_sc, p_sy, p_sx;        // probs' strides (B, ncls, H, W)
  int64_t i_sb, i_sn;                    // index's strides (B, N)
  float half_h, half_w, cell, inv_scale, inv_nc;
};

constexpr int kMaxCells = 16;  // blk <= 4 (the pattern grid's downsampling)

// The cells' sum in ATen's CUDA reduction order (Reduce.cuh over a short contiguous last
// dimension: block.x = w, the largest power of two <= n; thread j sums cells j and j + w; lanes
// then fold with offsets w / 2, ..., 2, 1). So 4 cells are (x0 + x2) + (x1 + x3): on an H100
// (session 30, tools/gpu_reduce_order.py) that order, of the 18 ways to add 4 values, is the one
// that gives every ATen mean; a running sum and (x0 + x1) + (x2 + x3) were 1 ulp off at times.
__device__ __forceinline__ float aten_sum(float (&v)[kMaxCells], int n) {
  int w = 1;
  while (2 * w <= n) w *= 2;
  for (int j = 0; j < w; ++j) {
    float leaf = __fadd_rn(0.0f, v[j]);  // each accumulator starts at 0
    if (j + w < n) leaf = __fadd_rn(leaf, __fadd_rn(0.0f, v[j + w]));
    v[j] = leaf;
  }
  for (int offset = w / 2; offset > 0; offset /= 2)
    for (int j = 0; j < offset; ++j) v[j] = __fadd_rn(v[j], v[j + offset]);
  return v[0];
}

// One warp a (sample, instance, step) row, a lane an output column (columns past 32 loop): each
// lane reads only the cells its column needs (at most blk^2 loads), so the row's 28 dependent loads
// and index divisions are not one thread's chain. (Session 29's kernel gave each row one thread:
// 1,280 rows on 10 blocks, 21-35 us in the H100 and H200 frames of session 32.) The same float32
// operations per output as before (and as ATen's route), so the same bits.
__global__ void instance_inputs_kernel(const float* __restrict__ m0f, const float* __restrict__ probs,
                                       const int64_t* __restrict__ index, float* __restrict__ out,
                                       Params p) {
  const int64_t rows = p.B * p.N * p.T, nc = p.blk * p.blk, width = 2 * nc + p.ncls + 2;
  const int lane = threadIdx.x & 31;
  const int64_t warps = static_cast<int64_t>(gridDim.x) * (blockDim.x / 32);
  for (int64_t r = (blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x) / 32; r < rows; r += warps) {
    const int64_t t = r % p.T, bn = r / p.T, n = bn % p.N, b = bn / p.N;
    const int64_t idx = index[b * p.i_sb + n * p.i_sn];
    const int64_t r0 = idx / p.w_low * p.down + p.off, c0 = idx % p.w_low * p.down + p.off;
    const float* mt = m0f + b * p.m_sb + t * p.m_st;
    float* o = out + r * width;
    const int cells = static_cast<int>(nc);
    for (int64_t col = lane; col < width; col += 32) {
      if (col < 2 * nc) {  // cell k's position along x (col even: rows) or y (col odd: columns)
        const int64_t k = col / 2, comp = col % 2;
        const int64_t y = r0 + k / p.blk, x = c0 + k % p.blk;
        const float d = mt[comp * p.m_sc + y * p.m_sy + x * p.m_sx];
        // (ATen: centre = (rows.float() + 0.5 - H / 2) * cell / scale; moved = centre + disp / scale)
        // __f*_rn: no FMA contraction; ATen rounds the two scaled terms before adding them.
        const float centre = comp == 0
            ? __fmul_rn(__fsub_rn(__fadd_rn(static_cast<float>(y), 0.5f), p.half_h), p.cell)
            : __fmul_rn(__fsub_rn(__fadd_rn(static_cast<float>(x), 0.5f), p.half_w), p.cell);
        o[col] = __fadd_rn(__fmul_rn(centre, p.inv_scale), __fmul_rn(d, p.inv_scale));
        continue;
      }
      float v[kMaxCells];
      if (col < 2 * nc + p.ncls) {  // the cells' mean probability of class c
        const int64_t c = col - 2 * nc;
        for (int64_t k = 0; k < nc; ++k) {
          const int64_t y = r0 + k / p.blk, x = c0 + k % p.blk;
          v[k] = probs[b * p.p_sb + c * p.p_sc + y * p.p_sy + x * p.p_sx];
        }
      } else {  // the cells' mean displacement along x, then y
        const int64_t comp = col - 2 * nc - p.ncls;
        for (int64_t k = 0; k < nc; ++k) {
          const int64_t y = r0 + k / p.blk, x = c0 + k % p.blk;
          v[k] = mt[comp * p.m_sc + y * p.m_sy + x * p.m_sx];
        }
      }
      o[col] = __fmul_rn(aten_sum(v, cells), p.inv_nc);
    }
  }
}

}  // namespace

at::Tensor instance_inputs_cuda(const at::Tensor& m0f, const at::Tensor& probs,
                                const at::Tensor& index, int64_t down, int64_t blk, double cell,
                                double scale) {
  TORCH_CHECK(m0f.is_cuda() && m0f.dim() == 5 && m0f.size(2) == 2 &&
                  m0f.scalar_type() == at::kFloat,
              "instance_inputs_cuda: m0f must be a float32 CUDA (B, T, 2, H, W) tensor, got ",
              describe(m0f));
  const int64_t B = m0f.size(0), T = m0f.size(1), H = m0f.size(3), W = m0f.size(4);
  TORCH_CHECK(probs.dim() == 4 && probs.scalar_type() == at::kFloat && probs.device() == m0f.device() &&
                  probs.size(0) == B && probs.size(2) == H && probs.size(3) == W && probs.size(1) >= 1,
              "instance_inputs_cuda: probs must be float32 (B, ncls, H, W) on m0f's device with its "
              "B, H, W, got ", describe(probs));
  TORCH_CHECK(index.dim() == 2 && index.size(0) == B && index.scalar_type() == at::kLong &&
                  index.device() == m0f.device(),
              "instance_inputs_cuda: index must be int64 (B, N) on m0f's device, got ", describe(index));
  TORCH_CHECK(down >= 1 && blk >= 1 && blk <= down && blk * blk <= kMaxCells && H % down == 0 &&
                  W % down == 0 && cell > 0 && scale > 0,
              "instance_inputs_cuda: down, blk, cell, scale out of range: ", down, ", ", blk, ", ",
              cell, ", ", scale, " (H, W = ", H, ", ", W, ")");
  const c10::cuda::CUDAGuard guard(m0f.device());
  const int64_t N = index.size(1), nc = blk * blk, ncls = probs.size(1);
  at::Tensor out = at::empty({B * N, T, 2 * nc + ncls + 2}, m0f.options());
  if (out.numel() == 0) return out;
  // The cells' indices are the top-k's, so in range by construction; a caller's wrong index would
  // read out of bounds, so the kernel clamps nothing and this entry is the engine's alone.
  Params p{B, N, T, H, W, W / down, down, (down - blk) / 2, blk, ncls,
           m0f.stride(0), m0f.stride(1), m0f.stride(2), m0f.stride(3), m0f.stride(4),
           probs.stride(0), probs.stride(1), probs.stride(2), probs.stride(3),
           index.stride(0), index.stride(1),
           static_cast<float>(H / 2.0), static_cast<float>(W / 2.0), static_cast<float>(cell),
           1.0f / static_cast<float>(scale), 1.0f / static_cast<float>(nc)};
  const int64_t rows = B * N * T;
  constexpr int kThreads = 128, kRowsABlock = kThreads / 32;  // a warp a row
  const int blocks = static_cast<int>(std::min<int64_t>((rows + kRowsABlock - 1) / kRowsABlock, 8192));
  instance_inputs_kernel<<<blocks, kThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
      m0f.const_data_ptr<float>(), probs.const_data_ptr<float>(), index.const_data_ptr<int64_t>(),
      out.mutable_data_ptr<float>(), p);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return out;
}

}  // namespace priormotion::engine
