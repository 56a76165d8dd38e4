// SPDX-License-Identifier: Apache-2.0
// Tensor-core kernel of window_attention (fp16/bf16, head dim D in {16, 32, 64}, <= 64 keys per tile):
// FlashAttention-style, one warp per (16 query rows, head), the whole key set of the tile at once
// (so one exact softmax pass, no online rescaling).
//
// CTA = (tile, block of nrb*16 query rows, group of hg heads): it gathers the rows of its tile from
// the caller's tensors into shared memory (16-byte loads when aligned), then each warp computes
//   S = Q K^T (mma.sync m16n8k16, fp32 accumulators) -> scale, bias, masks -> softmax in fp32
//   registers -> P (rounded to T) reused in place as the A operand of O = P V -> O / rowsum,
// writes O over its own Q slice in shared memory, and the CTA stores the rows with 16-byte stores.
//
// Shared memory (T = 16-bit elements), CG = hg*D channels of the group:
//   Qs [nrb*16][CG+8]  queries, later the output (each warp overwrites only its own rows x head)
//   Ks [KEYS][CG+8]    keys, row-major: the B operand of Q K^T is a K row pair, one 32-bit load
//   Vt [CG][KEYS+8]    values transposed: the B operand of P V is a key pair of one channel
//   +8 elements per row: the 8 rows x 4 words a fragment load touches fall in 32 distinct banks.
//   int rel_q/rel_k/region[KEYS] (SSA), int key_ok[KEYS] (PCA), float bias[hg][(2w-1)^2] (SSA).
// Padded query rows/keys are zero; padded and invalid keys get score -inf (selected, not added, so
// NaN/Inf in their K cannot leak) and zero V rows (so P = 0 times V is exactly 0).
#pragma once

#include <cstring>

#include "common/cuda_mma.cuh"
#include "ops/window_attention/cuda/window_attention_problems.cuh"

namespace priormotion::window_attention_cuda {

constexpr int kMmaMaxWarps = 16;

using cuda_mma::mma_16816;  // csrc/common/cuda_mma.cuh

// Two floats -> a packed pair of T (lo in the low half, the lower column), and the rounded values.
template <typename T>
__device__ __forceinline__ uint32_t pack_pair(float lo, float hi, float& rlo, float& rhi) {
  uint32_t bits;
  if constexpr (std::is_same_v<T, __half>) {
    const __half2 h = __floats2half2_rn(lo, hi);
    rlo = __low2float(h);
    rhi = __high2float(h);
    memcpy(&bits, &h, 4);
  } else {
    const __nv_bfloat162 h = __floats2bfloat162_rn(lo, hi);
    rlo = __low2float(h);
    rhi = __high2float(h);
    memcpy(&bits, &h, 4);
  }
  return bits;
}

template <typename T>
__device__ __forceinline__ uint32_t lds32(const T* p) {
  return *reinterpret_cast<const uint32_t*>(p);
}

// 8 consecutive 16-bit elements of a read-only global row (16-byte load when `vec`).
template <typename T>
__device__ __forceinline__ uint4 load8(const T* src, bool vec) {
  if (vec) return __ldg(reinterpret_cast<const uint4*>(src));
  uint4 r;
  uint16_t* e = reinterpret_cast<uint16_t*>(&r);
  const uint16_t* s = reinterpret_cast<const uint16_t*>(src);
#pragma unroll
  for (int i = 0; i < 8; ++i) e[i] = __ldg(s + i);
  return r;
}

struct MmaLaunch {
  int heads, hg, nrb;  // heads, heads per CTA, 16-row query blocks per CTA
  int64_t nqb;         // query blocks per tile
  int nb;              // SSA bias table rows (2w-1)^2, else 0
  float scale;
  bool vec_in;         // every gathered row start is 16-byte aligned
};

template <int KEYS>
__host__ __device__ constexpr int mma_smem_bytes(int nrb, int cg, int hg, int nb) {
  return ((nrb * 16 + KEYS) * (cg + 8) + cg * (KEYS + 8)) * 2 + 4 * KEYS * 4 + hg * nb * 4;
}

template <class P, typename T, int D, int KEYS>
__global__ void __launch_bounds__(kMmaMaxWarps * 32)
    attention_mma_kernel(const P p, const MmaLaunch L) {
  static_assert(D % 16 == 0 && KEYS % 16 == 0 && KEYS <= 64, "tile shape");
  constexpr float kNegInf = -__builtin_huge_valf();
  extern __shared__ __align__(16) unsigned char smem_raw[];
  const int CG = L.hg * D, ldq = CG + 8, ldv = KEYS + 8, QR = L.nrb * 16;
  T* Qs = reinterpret_cast<T*>(smem_raw);
  T* Ks = Qs + QR * ldq;
  T* Vt = Ks + KEYS * ldq;
  // Per token of the tile (queries and keys are the same tokens in SSA, nq == nk <= KEYS).
  int* rel_q = reinterpret_cast<int*>(Vt + CG * ldv);
  int* rel_k = rel_q + KEYS;
  int* region = rel_k + KEYS;
  int* key_ok = region + KEYS;
  float* bias_s = reinterpret_cast<float*>(key_ok + KEYS);

  const typename P::Tile tile = p.tile(blockIdx.x / L.nqb);
  const int64_t i0 = (blockIdx.x % L.nqb) * QR;
  const int nq = static_cast<int>(min(static_cast<int64_t>(QR), p.nq(tile) - i0));
  const int nk = static_cast<int>(p.nk(tile));  // <= KEYS (host)
  const int h0 = blockIdx.y * L.hg, hcount = min(L.hg, L.heads - h0);
  const int cw = hcount * D;  // channels of this group that exist
  const T* qg = static_cast<const T*>(p.q) + h0 * D;
  const T* kg = static_cast<const T*>(p.k) + h0 * D;
  const T* vg = static_cast<const T*>(p.v) + h0 * D;
  T* og = static_cast<T*>(p.o) + h0 * D;

  // ---- gather: Q and K row-major, V transposed; absent rows/channels are zero
  const int pieces = CG / 8;
  const uint4 zero = make_uint4(0, 0, 0, 0);
  for (int idx = threadIdx.x; idx < QR * pieces; idx += blockDim.x) {
    const int r = idx / pieces, c = (idx % pieces) * 8;
    uint4 val = zero;
    if (r < nq && c < cw) val = load8(qg + p.q_off(tile, i0 + r) + c, L.vec_in);
    *reinterpret_cast<uint4*>(Qs + r * ldq + c) = val;
  }
  for (int idx = threadIdx.x; idx < KEYS * pieces; idx += blockDim.x) {
    const int j = idx / pieces, c = (idx % pieces) * 8;
    uint4 val = zero;
    if (j < nk && c < cw && p.key_valid(tile, j)) val = load8(kg + p.k_off(tile, j) + c, L.vec_in);
    *reinterpret_cast<uint4*>(Ks + j * ldq + c) = val;
  }
  // V: consecutive lanes take consecutive keys, so the transposed 16-bit stores of a warp fill
  // consecutive words (piece-major would put all 8 pieces of a key in one bank).
  for (int idx = threadIdx.x; idx < KEYS * pieces; idx += blockDim.x) {
    const int j = idx % KEYS, c = (idx / KEYS) * 8;
    uint4 val = zero;
    if (j < nk && c < cw && p.key_valid(tile, j)) val = load8(vg + p.v_off(tile, j) + c, L.vec_in);
    const T* ve = reinterpret_cast<const T*>(&val);
#pragma unroll
    for (int e = 0; e < 8; ++e) Vt[(c + e) * ldv + j] = ve[e];
  }
  for (int j = threadIdx.x; j < KEYS; j += blockDim.x) {
    if constexpr (P::kBias || P::kRegions) {
      rel_q[j] = j < nk ? p.rel_q(j) : 0;
      rel_k[j] = j < nk ? p.rel_k(j) : 0;
      region[j] = j < nk ? p.region(tile, j) : 0;
    }
    key_ok[j] = j < nk && p.key_valid(tile, j);
  }
  if constexpr (P::kBias)
    for (int idx = threadIdx.x; idx < hcount * L.nb; idx += blockDim.x)
      bias_s[idx] = p.template table_at<T>(idx % L.nb, h0 + idx / L.nb);
  __syncthreads();

  // ---- per warp: 16 query rows x one head
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32, g = lane >> 2, t4 = lane & 3;
  const int nwarps = blockDim.x / 32;
  for (int pair = warp; pair < L.nrb * hcount; pair += nwarps) {
    const int rb = pair % L.nrb, hl = pair / L.nrb, cq = hl * D;
    const int r0 = rb * 16 + g, r1 = r0 + 8;

    uint32_t qa[D / 16][4];
#pragma unroll
    for (int kb = 0; kb < D / 16; ++kb) {
      const T* q0 = Qs + r0 * ldq + cq + kb * 16 + t4 * 2;
      const T* q1 = Qs + r1 * ldq + cq + kb * 16 + t4 * 2;
      qa[kb][0] = lds32(q0);
      qa[kb][1] = lds32(q1);
      qa[kb][2] = lds32(q0 + 8);
      qa[kb][3] = lds32(q1 + 8);
    }

    float s[KEYS / 8][4];
#pragma unroll
    for (int nt = 0; nt < KEYS / 8; ++nt) {
      s[nt][0] = s[nt][1] = s[nt][2] = s[nt][3] = 0.f;
      if (nt * 8 < nk) {
#pragma unroll
        for (int kb = 0; kb < D / 16; ++kb) {
          const T* kp = Ks + (nt * 8 + g) * ldq + cq + kb * 16 + t4 * 2;
          mma_16816<T>(s[nt], qa[kb], lds32(kp), lds32(kp + 8));
        }
      }
    }

    // scale, bias, masks; row maxima (row r0: elements 0,1; row r1: elements 2,3)
    // Token index of each row within the tile (the CTA may hold a later block of the queries);
    // padded rows read token 0's entries, their results are never stored.
    const int qr0 = r0 < nq ? static_cast<int>(i0) + r0 : 0;
    const int qr1 = r1 < nq ? static_cast<int>(i0) + r1 : 0;
    float mx0 = kNegInf, mx1 = kNegInf;
#pragma unroll
    for (int nt = 0; nt < KEYS / 8; ++nt) {
#pragma unroll
      for (int e = 0; e < 4; ++e) {
        const int col = nt * 8 + t4 * 2 + (e & 1), row = e < 2 ? qr0 : qr1;
        bool ok = key_ok[col] != 0;
        float x = s[nt][e] * L.scale;
        if constexpr (P::kRegions) ok = ok && region[row] == region[col];
        if constexpr (P::kBias)
          if (ok) x += bias_s[hl * L.nb + rel_q[row] - rel_k[col]];
        x = ok ? x : kNegInf;
        s[nt][e] = x;
        if (e < 2) mx0 = fmaxf(mx0, x);
        else mx1 = fmaxf(mx1, x);
      }
    }
#pragma unroll
    for (int off = 1; off <= 2; off <<= 1) {
      mx0 = fmaxf(mx0, __shfl_xor_sync(0xffffffffu, mx0, off));
      mx1 = fmaxf(mx1, __shfl_xor_sync(0xffffffffu, mx1, off));
    }
    // A row without any allowed key (PCA sample without valid keys) gets P = 0 and O = 0.
    const float m0 = mx0 == kNegInf ? 0.f : mx0, m1 = mx1 == kNegInf ? 0.f : mx1;

    // P = exp(S - m) in fp32, rounded to T as the A operand of P V; the row sums add the rounded
    // values, so the weights the tensor cores apply are exactly normalised.
    uint32_t pa[KEYS / 16][4];
    float l0 = 0.f, l1 = 0.f;
#pragma unroll
    for (int nt = 0; nt < KEYS / 8; ++nt) {
      float a, b, c, d;
      const uint32_t lo = pack_pair<T>(expf(s[nt][0] - m0), expf(s[nt][1] - m0), a, b);
      const uint32_t hi = pack_pair<T>(expf(s[nt][2] - m1), expf(s[nt][3] - m1), c, d);
      l0 += a + b;
      l1 += c + d;
      pa[nt / 2][(nt & 1) * 2 + 0] = lo;  // keys kb*16 + t4*2 (+8 for odd nt), row r0
      pa[nt / 2][(nt & 1) * 2 + 1] = hi;  // same keys, row r1
    }
#pragma unroll
    for (int off = 1; off <= 2; off <<= 1) {
      l0 += __shfl_xor_sync(0xffffffffu, l0, off);
      l1 += __shfl_xor_sync(0xffffffffu, l1, off);
    }

    float o[D / 8][4];
#pragma unroll
    for (int dn = 0; dn < D / 8; ++dn) o[dn][0] = o[dn][1] = o[dn][2] = o[dn][3] = 0.f;
#pragma unroll
    for (int kb = 0; kb < KEYS / 16; ++kb) {
      if (kb * 16 < nk) {
#pragma unroll
        for (int dn = 0; dn < D / 8; ++dn) {
          const T* vp = Vt + (cq + dn * 8 + g) * ldv + kb * 16 + t4 * 2;
          mma_16816<T>(o[dn], pa[kb], lds32(vp), lds32(vp + 8));
        }
      }
    }

    const float inv0 = l0 > 0.f ? 1.f / l0 : 0.f, inv1 = l1 > 0.f ? 1.f / l1 : 0.f;
    __syncwarp();
#pragma unroll
    for (int dn = 0; dn < D / 8; ++dn) {
      float u, w;
      const uint32_t lo = pack_pair<T>(o[dn][0] * inv0, o[dn][1] * inv0, u, w);
      const uint32_t hi = pack_pair<T>(o[dn][2] * inv1, o[dn][3] * inv1, u, w);
      *reinterpret_cast<uint32_t*>(Qs + r0 * ldq + cq + dn * 8 + t4 * 2) = lo;
      *reinterpret_cast<uint32_t*>(Qs + r1 * ldq + cq + dn * 8 + t4 * 2) = hi;
    }
  }
  __syncthreads();

  // ---- scatter: output rows are fresh and contiguous, C % 16 == 0: always 16-byte stores
  for (int idx = threadIdx.x; idx < nq * pieces; idx += blockDim.x) {
    const int r = idx / pieces, c = (idx % pieces) * 8;
    if (c < cw)
      *reinterpret_cast<uint4*>(og + p.o_off(tile, i0 + r) + c) =
          *reinterpret_cast<const uint4*>(Qs + r * ldq + c);
  }
}

}  // namespace priormotion::window_attention_cuda
