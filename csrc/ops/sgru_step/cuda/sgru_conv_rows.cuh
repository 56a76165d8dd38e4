// SPDX-License-Identifier: Apache-2.0
// The tensor-core 3 x 3 convolution of 16 pixels that both fused SGRU rollouts run on the maps in
// their shared memory (sgru_rollout_fused.cu's gates and candidate, sgru_rollout_one_barrier.cu's
// r, u and candidate): mma.sync m16n8k16, fp32 accumulators, taps then 16-channel slices in order,
// so both kernels' sums of the same operands are the same bits.
#pragma once

#include <cstdint>

#include "common/cuda_mma.cuh"

namespace priormotion::sgru_cuda {

// acc[n8] = the warp's 16 rows x (NT * 8) output channels of a 3 x 3 convolution over C input
// channels. a_row: this lane's A row, i.e. the top-left tap of its pixel (lane & 7) + 8 *
// ((lane >> 3) & 1) in a source map src_w pixels wide stored [pixel][kPixStride], plus its k half
// (lane >> 4) * 8. B: the weight rows n0.. of w_s stored [n][kWStride] as [tap * C + c], loaded
// without transposition.
template <typename T, int NT, int C, int kPixStride, int kWStride>
__device__ __forceinline__ void conv3x3_rows(const uint16_t* a_row, int src_w, const uint16_t* w_s, int n0,
                                             int lane, float (&acc)[NT][4]) {
  static_assert(NT % 2 == 0, "B fragments are loaded two n8 tiles at a time");
  const int j = lane >> 3, r = lane & 7;
  const uint16_t* b_base = w_s + (n0 + r + (j >> 1) * 8) * kWStride + (j & 1) * 8;
#pragma unroll
  for (int n = 0; n < NT; ++n)
#pragma unroll
    for (int i = 0; i < 4; ++i) acc[n][i] = 0.0f;
#pragma unroll 1
  for (int tap = 0; tap < 9; ++tap) {
    const int dy = tap / 3, dx = tap - dy * 3;
    const uint16_t* a_tap = a_row + (dy * src_w + dx) * kPixStride;
    const uint16_t* b_tap = b_base + tap * C;
#pragma unroll
    for (int c16 = 0; c16 < C / 16; ++c16) {
      uint32_t a[4];
      cuda_mma::ldmatrix_x4(a, a_tap + c16 * 16);
#pragma unroll
      for (int np = 0; np < NT / 2; ++np) {
        uint32_t b[4];
        cuda_mma::ldmatrix_x4(b, b_tap + np * 16 * kWStride + c16 * 16);
        cuda_mma::mma_16816<T>(acc[2 * np], a, b[0], b[1]);
        cuda_mma::mma_16816<T>(acc[2 * np + 1], a, b[2], b[3]);
      }
    }
  }
}

}  // namespace priormotion::sgru_cuda
