// SPDX-License-Identifier: Apache-2.0
// CUDA kernel of fsd_corner_decode: the corner convolution as one tensor-core GEMM whose epilogue is
// fsd_decode, so the corners live only in accumulators.
//
// GEMM: M = the (h+1) x (w+1) anchors of every (b, t) map, N = s*s*C = 16 phases x 32 channels,
// K = 4 taps x Cin (2x2 corner taps of a 64-channel map) = 256. The corner weight, channels-last,
// is exactly the (N, K) row-major B operand (k = tap * Cin + c).
//  - A warp owns MT x 16 anchors. Their A fragments (MT x 16 k-steps x 4 registers) are loaded once,
//    straight from the channels-last hidden map (zeros outside it: the conv's padding), and stay in
//    registers for all 16 phases.
//  - The block streams one phase's 32 x 256 weights at a time through shared memory (cp.async, two
//    buffers, the next phase's copy under this phase's MMAs); every warp reads them with ldmatrix.
//  - Epilogue of a phase (qy, qx): anchor (ay, ax) is output pixel (4 ay + qy - 1, 4 ax + qx - 1).
//    Each lane holds 8 of the phase's 32 channels for 2 anchors (mma's C layout); it adds the base
//    pixel, applies ReLU (keeping NaN) and its part of the 1x1, and the quad's 4 partial sums are
//    reduced with two shuffles; lane q writes output channel q.
// Corners are float32 accumulator sums, never rounded to the input dtype (the unfused path rounds
// them once); the 1x1 sums in another order than fsd_decode's kernel. So the op is held to the
// float64 reference (tests/test_fsd_corner_decode.py), not to fsd_decode's bits.
// Shapes the tensor-core path does not take (and float32) run the composite (fsd_corner_decode.h).
#include <ATen/core/Tensor.h>
#include <ATen/cuda/CUDAContext.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cstdint>
#include <cstdlib>

#include "common/cuda_mma.cuh"
#include "ops/fsd_corner_decode/fsd_corner_decode.h"

namespace priormotion {
namespace {

using namespace cuda_mma;
constexpr auto kCL = at::MemoryFormat::ChannelsLast;

constexpr int kCin = 64;                 // hidden channels
constexpr int kC = 32;                   // FSD channels: one phase = 32 GEMM columns
constexpr int kScale = 4;                // latent grid = 1/4 of the BEV grid
constexpr int kPhases = kScale * kScale;
constexpr int kKdim = 4 * kCin;          // 2 x 2 taps x Cin
constexpr int kKSteps = kKdim / 16;      // mma k-steps
constexpr int kRowPad = kKdim + 8;       // a weight row in shared memory, +16 bytes: the 8 rows of
                                         // an ldmatrix then start 4 banks apart (no conflicts)
constexpr int kStageElems = kC * kRowPad;
constexpr int kWarps = 8;
constexpr int kOut = 2;                  // FSD's 1x1 output channels (the motion's x, y)

struct Geometry {
  int T, h, w, H, W, anchors_w, anchors;  // anchors = (h + 1) * (w + 1) per map
  int64_t stride_b, stride_t;             // hidden map (b, t) = hidden + b*stride_b + t*stride_t
  int64_t rows;                           // B * T * anchors: the GEMM's M
};

template <typename T>
__device__ __forceinline__ uint32_t load_pair(const T* p) {
  return __ldg(reinterpret_cast<const unsigned int*>(p));
}

template <typename T, int MT>
__global__ void __launch_bounds__(kWarps * 32, 1)
    fsd_corner_decode_mma_kernel(const T* __restrict__ hidden, const T* __restrict__ wcorner,
                                 const T* __restrict__ base, const float* __restrict__ w2,
                                 const float* __restrict__ b2, T* __restrict__ out, Geometry g) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  T* sw = reinterpret_cast<T*>(smem_raw);  // 2 x (32 x kRowPad): one phase's weights a buffer
  const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5, gr = lane >> 2, q = lane & 3;

  const auto issue = [&](int phase, int buf) {  // phase's 32 rows x 256 k -> buffer buf
    const T* src = wcorner + static_cast<int64_t>(phase) * kC * kKdim;
    T* dst = sw + buf * kStageElems;
    for (int i = tid; i < kC * kKdim / 8; i += kWarps * 32) {
      const int r = i / (kKdim / 8), c = i - r * (kKdim / 8);
      cp_async_16(dst + r * kRowPad + c * 8, src + r * kKdim + c * 8);
    }
    cp_async_commit();
  };
  issue(0, 0);

  // This lane's share of the 1x1: channels nt*8 + 2q, +1 of each n-tile, for each output.
  float wl[kOut][4][2];
#pragma unroll
  for (int k = 0; k < kOut; ++k)
#pragma unroll
    for (int nt = 0; nt < 4; ++nt)
#pragma unroll
      for (int e = 0; e < 2; ++e) wl[k][nt][e] = __ldg(w2 + k * kC + nt * 8 + 2 * q + e);
  const float bias_q = q < kOut ? __ldg(b2 + q) : 0.0f;

  // The lane's 2 MT anchors (rows gr and gr + 8 of each 16-row tile), their A fragments.
  const int64_t row0 = (static_cast<int64_t>(blockIdx.x) * kWarps + warp) * (16 * MT);
  int ay[MT][2], ax[MT][2], map[MT][2];  // ay = -big for rows past M (never a valid pixel)
  uint32_t a[MT][kKSteps][4];
#pragma unroll
  for (int mt = 0; mt < MT; ++mt) {
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int64_t r = row0 + mt * 16 + half * 8 + gr;
      const bool ok = r < g.rows;
      const int m = ok ? static_cast<int>(r / g.anchors) : 0;
      const int an = ok ? static_cast<int>(r - static_cast<int64_t>(m) * g.anchors) : 0;
      map[mt][half] = m;
      ay[mt][half] = ok ? an / g.anchors_w : -(1 << 20);
      ax[mt][half] = an - (an / g.anchors_w) * g.anchors_w;
      const int b = m / g.T, t = m - b * g.T;
      const T* hm = hidden + b * g.stride_b + t * g.stride_t;
#pragma unroll
      for (int tap = 0; tap < 4; ++tap) {
        const int y = ay[mt][half] - 1 + (tap >> 1), x = ax[mt][half] - 1 + (tap & 1);
        const bool in = ok && y >= 0 && y < g.h && x >= 0 && x < g.w;
        const T* p = hm + (static_cast<int64_t>(in ? y : 0) * g.w + (in ? x : 0)) * kCin + 2 * q;
#pragma unroll
        for (int j = 0; j < 4; ++j) {  // k-step tap*4 + j: channels j*16 .. j*16 + 15
          a[mt][tap * 4 + j][half] = in ? load_pair(p + j * 16) : 0u;
          a[mt][tap * 4 + j][half + 2] = in ? load_pair(p + j * 16 + 8) : 0u;
        }
      }
    }
  }

  const int64_t plane = static_cast<int64_t>(g.H) * g.W;
  for (int p = 0; p < kPhases; ++p) {
    cp_async_wait<0>();
    __syncthreads();  // phase p's weights are in; every warp is done with phase p - 1's buffer
    if (p + 1 < kPhases) issue(p + 1, (p + 1) & 1);
    const T* ws = sw + (p & 1) * kStageElems;
    float acc[MT][4][4];
#pragma unroll
    for (int mt = 0; mt < MT; ++mt)
#pragma unroll
      for (int nt = 0; nt < 4; ++nt)
#pragma unroll
        for (int e = 0; e < 4; ++e) acc[mt][nt][e] = 0.0f;
    // ldmatrix: lane l addresses row l % 8 of matrix l / 8 = (n-tile 2 pair + (l/8 >> 1),
    // k-half (l/8 & 1)): r[0], r[1] = b0, b1 of n-tile 2 pair, r[2], r[3] those of 2 pair + 1.
    const T* lrow = ws + ((lane >> 4) * 8 + (lane & 7)) * kRowPad + ((lane >> 3) & 1) * 8;
#pragma unroll
    for (int kk = 0; kk < kKSteps; ++kk) {
      uint32_t bf[2][4];
#pragma unroll
      for (int pair = 0; pair < 2; ++pair) ldmatrix_x4(bf[pair], lrow + pair * 16 * kRowPad + kk * 16);
#pragma unroll
      for (int mt = 0; mt < MT; ++mt)
#pragma unroll
        for (int nt = 0; nt < 4; ++nt)
          mma_16816<T>(acc[mt][nt], a[mt][kk], bf[nt >> 1][(nt & 1) * 2], bf[nt >> 1][(nt & 1) * 2 + 1]);
    }
    // Epilogue: phase (qy, qx) of each anchor.
    const int qy = p / kScale, qx = p - qy * kScale;
#pragma unroll
    for (int mt = 0; mt < MT; ++mt) {
#pragma unroll
      for (int half = 0; half < 2; ++half) {
        const int Y = kScale * ay[mt][half] + qy - 1, X = kScale * ax[mt][half] + qx - 1;
        const bool valid = Y >= 0 && Y < g.H && X >= 0 && X < g.W;
        const int b = map[mt][half] / g.T;
        const T* bp = base + ((static_cast<int64_t>(b) * g.H + (valid ? Y : 0)) * g.W + (valid ? X : 0)) * kC + 2 * q;
        float s[kOut];
#pragma unroll
        for (int k = 0; k < kOut; ++k) s[k] = 0.0f;
#pragma unroll
        for (int nt = 0; nt < 4; ++nt) {
          const float2 bv = valid ? unpack2<T>(load_pair(bp + nt * 8)) : make_float2(0.0f, 0.0f);
          const float v0 = relu_keep_nan(acc[mt][nt][half * 2] + bv.x);
          const float v1 = relu_keep_nan(acc[mt][nt][half * 2 + 1] + bv.y);
#pragma unroll
          for (int k = 0; k < kOut; ++k) s[k] = fmaf(wl[k][nt][1], v1, fmaf(wl[k][nt][0], v0, s[k]));
        }
#pragma unroll
        for (int k = 0; k < kOut; ++k) {
          s[k] += __shfl_xor_sync(0xffffffffu, s[k], 1);
          s[k] += __shfl_xor_sync(0xffffffffu, s[k], 2);
        }
        float mine = s[0];
#pragma unroll
        for (int k = 1; k < kOut; ++k) mine = q == k ? s[k] : mine;
        if (valid && q < kOut)
          out[(static_cast<int64_t>(map[mt][half]) * kOut + q) * plane + static_cast<int64_t>(Y) * g.W + X] =
              from_float<T>(mine + bias_q);
      }
    }
  }
}

// The kernel's CUDA element type of an ATen dtype.
template <typename A>
struct CudaType;
template <>
struct CudaType<c10::Half> { using type = __half; };
template <>
struct CudaType<c10::BFloat16> { using type = __nv_bfloat16; };

bool aligned(const at::Tensor& t, int bytes) {
  return reinterpret_cast<uintptr_t>(t.const_data_ptr()) % bytes == 0;
}

// MT anchor tiles a warp: 2 (default; each weight fragment from shared memory feeds two MMAs) or 1
// (PRIORMOTION_FSD_FUSED_TILES=1, half the registers, read per call for measurements).
int tiles_per_warp() {
  const char* v = std::getenv("PRIORMOTION_FSD_FUSED_TILES");
  return v != nullptr && v[0] == '1' ? 1 : 2;
}

at::Tensor fsd_corner_decode_cuda(const at::Tensor& hidden_in, const at::Tensor& corner_weight,
                                  const at::Tensor& base_in, const at::Tensor& weight,
                                  const at::Tensor& bias, int64_t scale) {
  fsd_corner_decode_detail::check_inputs(hidden_in, corner_weight, base_in, weight, bias, scale);
  TORCH_CHECK(base_in.is_cuda(), "base must be a CUDA tensor here, got ", describe(base_in));
  const c10::cuda::CUDAGuard guard(base_in.device());
  const bool steps = hidden_in.dim() == 5;
  const auto dt = base_in.scalar_type();
  const bool fast = (dt == at::kHalf || dt == at::kBFloat16) && hidden_in.size(steps ? 2 : 1) == kCin &&
                    base_in.size(1) == kC && scale == kScale && weight.size(0) == kOut &&
                    std::getenv("PRIORMOTION_FSD_CORNER_DECODE_COMPOSITE") == nullptr;
  if (!fast)
    return fsd_corner_decode_detail::composite(hidden_in, corner_weight, base_in, weight, bias, scale);
  // Each (b, t) hidden map channels-last dense, read in place (fsd_decode's corner-map layout rule
  // holds for any (B, T, channels, rows, cols) maps); else one copy into that layout.
  const fsd_decode_detail::CornerMaps hm = fsd_decode_detail::corner_maps(hidden_in);
  const at::Tensor base = base_in.contiguous(kCL);
  const at::Tensor wc = corner_weight.contiguous(kCL);  // (N, 2, 2, Cin): the (N, K) B operand
  const at::Tensor w2 = weight.to(at::kFloat).contiguous(), b2 = bias.to(at::kFloat).contiguous();
  const int64_t B = base.size(0), T = hm.maps.size(1), h = hm.maps.size(3), w = hm.maps.size(4);
  const int64_t H = base.size(2), W = base.size(3);
  at::Tensor out = steps ? at::empty({B, T, kOut, H, W}, base.options()) : at::empty({B, kOut, H, W}, base.options());
  const int64_t rows = B * T * (h + 1) * (w + 1);
  if (rows == 0 || out.numel() == 0) return out;
  // 4-byte pairs of hidden and base, 16-byte cp.async of the weights; 32-bit anchor and map indices.
  const bool ok = aligned(hm.maps, 4) && hm.stride_b % 2 == 0 && hm.stride_t % 2 == 0 && aligned(base, 4) &&
                  aligned(wc, 16) && rows < (int64_t{1} << 31) && B * T < (int64_t{1} << 31) &&
                  (h + 1) * (w + 1) < (int64_t{1} << 30);
  if (!ok)
    return fsd_corner_decode_detail::composite(hidden_in, corner_weight, base_in, weight, bias, scale);
  const Geometry g{static_cast<int>(T), static_cast<int>(h), static_cast<int>(w), static_cast<int>(H),
                   static_cast<int>(W), static_cast<int>(w + 1), static_cast<int>((h + 1) * (w + 1)),
                   hm.stride_b, hm.stride_t, rows};
  const int mt = tiles_per_warp();
  const int64_t per_block = int64_t{kWarps} * 16 * mt;
  const auto blocks = static_cast<unsigned>((rows + per_block - 1) / per_block);
  constexpr size_t smem = 2 * kStageElems * sizeof(__half);  // 33.8 KB: no opt-in needed
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const auto launch = [&](auto tag) {
    using A = decltype(tag);
    using T = typename CudaType<A>::type;
    const auto* hp = reinterpret_cast<const T*>(hm.maps.const_data_ptr<A>());
    const auto* wp = reinterpret_cast<const T*>(wc.const_data_ptr<A>());
    const auto* bp = reinterpret_cast<const T*>(base.const_data_ptr<A>());
    auto* op = reinterpret_cast<T*>(out.mutable_data_ptr<A>());
    if (mt == 1)
      fsd_corner_decode_mma_kernel<T, 1><<<blocks, kWarps * 32, smem, stream>>>(
          hp, wp, bp, w2.const_data_ptr<float>(), b2.const_data_ptr<float>(), op, g);
    else
      fsd_corner_decode_mma_kernel<T, 2><<<blocks, kWarps * 32, smem, stream>>>(
          hp, wp, bp, w2.const_data_ptr<float>(), b2.const_data_ptr<float>(), op, g);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  if (dt == at::kHalf)
    launch(c10::Half{});
  else
    launch(c10::BFloat16{});
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("fsd_corner_decode", &fsd_corner_decode_cuda); }

}  // namespace priormotion
