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
//
// Rows are ordered step-major (anchor, then sample, then step), so the blocks of step t come
// before those of step t + 1. That is what the pipelined launch (fsd_corner_decode_pipelined.h)
// needs: it starts beside the SGRU rollout that writes the hidden maps, each block waits until
// the rollout's counter says its last step is complete, and takes 16, 8 or 4 of the 16 phases.
// Every output is the same sum in either launch, so the same bits.
#include <ATen/core/Tensor.h>
#include <ATen/cuda/CUDAContext.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>
#include <cstdlib>

#include "common/cuda_mma.cuh"
#include "common/cuda_poll.cuh"
#include "ops/fsd_corner_decode/cuda/fsd_corner_decode_pipelined.h"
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
// The pipelined launch's register cap, which lets one of its blocks share an SM with a rollout CTA
// (256 threads at <= 88 registers: 22,528 of the 65,536).
constexpr int kPipelinedRegs = 160;

struct Geometry {
  int B, T, h, w, H, W, anchors_w, anchors;  // anchors = (h + 1) * (w + 1) per map
  int64_t stride_b, stride_t;                // hidden map (b, t) = hidden + b*stride_b + t*stride_t
  int64_t rows;                              // B * T * anchors: the GEMM's M
};

// Where a pipelined block waits (counter nullptr: nowhere).
struct StepWait {
  const unsigned* counter;
  unsigned per_step;
};

template <typename T>
__device__ __forceinline__ uint32_t load_pair(const T* p) {
  return __ldg(reinterpret_cast<const unsigned int*>(p));
}

// The hidden maps: read-only for the whole kernel unless it runs beside the rollout that writes
// them, where the non-coherent path is not allowed; then through L2 (ld.global.cg).
template <bool kBeside, typename T>
__device__ __forceinline__ uint32_t load_hidden_pair(const T* p) {
  if constexpr (kBeside) return __ldcg(reinterpret_cast<const unsigned int*>(p));
  return __ldg(reinterpret_cast<const unsigned int*>(p));
}

// One block: MT x 16 anchors a warp (rows of row block blockIdx.x / (kPhases / PH)), phases
// PH x (blockIdx.x % (kPhases / PH)) onwards.
template <typename T, int MT, int PH, bool kBeside>
__device__ __forceinline__ void corner_decode_block(const T* __restrict__ hidden, const T* __restrict__ wcorner,
                                                    const T* __restrict__ base, const float* __restrict__ w2,
                                                    const float* __restrict__ b2, T* __restrict__ out,
                                                    const Geometry& g, StepWait wait) {
  static_assert(kPhases % PH == 0, "phase groups split the 16 phases evenly");
  extern __shared__ __align__(16) unsigned char smem_raw[];
  T* sw = reinterpret_cast<T*>(smem_raw);  // 2 x (32 x kRowPad): one phase's weights a buffer
  const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5, gr = lane >> 2, q = lane & 3;
  constexpr int kGroups = kPhases / PH;
  const int64_t row_block = blockIdx.x / kGroups;
  const int p0 = static_cast<int>(blockIdx.x % kGroups) * PH;

  const auto issue = [&](int phase, int buf) {  // phase's 32 rows x 256 k -> buffer buf
    const T* src = wcorner + static_cast<int64_t>(phase) * kC * kKdim;
    T* dst = sw + buf * kStageElems;
    for (int i = tid; i < kC * kKdim / 8; i += kWarps * 32) {
      const int r = i / (kKdim / 8), c = i - r * (kKdim / 8);
      cp_async_16(dst + r * kRowPad + c * 8, src + r * kKdim + c * 8);
    }
    cp_async_commit();
  };
  issue(p0, 0);

  // This lane's share of the 1x1: channels nt*8 + 2q, +1 of each n-tile, for each output.
  float wl[kOut][4][2];
#pragma unroll
  for (int k = 0; k < kOut; ++k)
#pragma unroll
    for (int nt = 0; nt < 4; ++nt)
#pragma unroll
      for (int e = 0; e < 2; ++e) wl[k][nt][e] = __ldg(w2 + k * kC + nt * 8 + 2 * q + e);
  const float bias_q = q < kOut ? __ldg(b2 + q) : 0.0f;

  if constexpr (kBeside) {  // until the rollout has finished this block's last step
    const int64_t last = std::min<int64_t>(g.rows, (row_block + 1) * kWarps * 16 * MT) - 1;
    const unsigned step = static_cast<unsigned>(last / g.anchors / g.B);
    if (tid == 0) cuda_poll::wait_at_least(wait.counter, (step + 1) * wait.per_step, 256);
    __syncthreads();
  }

  // The lane's 2 MT anchors (rows gr and gr + 8 of each 16-row tile), their A fragments. Row r is
  // anchor r % anchors of step (r / anchors) / B, sample (r / anchors) % B: map b * T + t.
  const int64_t row0 = (row_block * kWarps + warp) * (16 * MT);
  int ay[MT][2], ax[MT][2], map[MT][2];  // ay = -big for rows past M (never a valid pixel)
  uint32_t a[MT][kKSteps][4];
#pragma unroll
  for (int mt = 0; mt < MT; ++mt) {
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int64_t r = row0 + mt * 16 + half * 8 + gr;
      const bool ok = r < g.rows;
      const int tb = ok ? static_cast<int>(r / g.anchors) : 0;
      const int an = ok ? static_cast<int>(r - static_cast<int64_t>(tb) * g.anchors) : 0;
      const int t = tb / g.B, b = tb - t * g.B;
      map[mt][half] = b * g.T + t;
      ay[mt][half] = ok ? an / g.anchors_w : -(1 << 20);
      ax[mt][half] = an - (an / g.anchors_w) * g.anchors_w;
      const T* hm = hidden + b * g.stride_b + t * g.stride_t;
#pragma unroll
      for (int tap = 0; tap < 4; ++tap) {
        const int y = ay[mt][half] - 1 + (tap >> 1), x = ax[mt][half] - 1 + (tap & 1);
        const bool in = ok && y >= 0 && y < g.h && x >= 0 && x < g.w;
        const T* p = hm + (static_cast<int64_t>(in ? y : 0) * g.w + (in ? x : 0)) * kCin + 2 * q;
#pragma unroll
        for (int j = 0; j < 4; ++j) {  // k-step tap*4 + j: channels j*16 .. j*16 + 15
          a[mt][tap * 4 + j][half] = in ? load_hidden_pair<kBeside>(p + j * 16) : 0u;
          a[mt][tap * 4 + j][half + 2] = in ? load_hidden_pair<kBeside>(p + j * 16 + 8) : 0u;
        }
      }
    }
  }

  const int64_t plane = static_cast<int64_t>(g.H) * g.W;
  for (int i = 0; i < PH; ++i) {
    const int p = p0 + i;
    cp_async_wait<0>();
    __syncthreads();  // phase p's weights are in; every warp is done with phase p - 1's buffer
    if (i + 1 < PH) issue(p + 1, (i + 1) & 1);
    const T* ws = sw + (i & 1) * kStageElems;
    // The phase's base pixels first: their L2 round trip then hides behind the MMAs instead of
    // standing between them and the next phase (0 where the pixel is outside the map: +0.0).
    const int qy = p / kScale, qx = p - qy * kScale;
    // Anchor (mt, half)'s output pixel (Y, X) of this phase, and whether it is inside the map.
    const auto out_pixel = [&](int mt, int half, int& Y, int& X) {
      Y = kScale * ay[mt][half] + qy - 1;
      X = kScale * ax[mt][half] + qx - 1;
      return Y >= 0 && Y < g.H && X >= 0 && X < g.W;
    };
    uint32_t based[MT][2][4];
#pragma unroll
    for (int mt = 0; mt < MT; ++mt) {
#pragma unroll
      for (int half = 0; half < 2; ++half) {
        int Y, X;
        const bool valid = out_pixel(mt, half, Y, X);
        const int b = map[mt][half] / g.T;
        const T* bp = base + ((static_cast<int64_t>(b) * g.H + (valid ? Y : 0)) * g.W + (valid ? X : 0)) * kC + 2 * q;
#pragma unroll
        for (int nt = 0; nt < 4; ++nt) based[mt][half][nt] = valid ? load_pair(bp + nt * 8) : 0u;
      }
    }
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
#pragma unroll
    for (int mt = 0; mt < MT; ++mt) {
#pragma unroll
      for (int half = 0; half < 2; ++half) {
        int Y, X;
        const bool valid = out_pixel(mt, half, Y, X);
        float s[kOut];
#pragma unroll
        for (int k = 0; k < kOut; ++k) s[k] = 0.0f;
#pragma unroll
        for (int nt = 0; nt < 4; ++nt) {
          const float2 bv = unpack2<T>(based[mt][half][nt]);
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

// The op's launch: all 16 phases a block, every step's anchors already computed.
template <typename T, int MT>
__global__ void __launch_bounds__(kWarps * 32, 1)
    fsd_corner_decode_mma_kernel(const T* __restrict__ hidden, const T* __restrict__ wcorner,
                                 const T* __restrict__ base, const float* __restrict__ w2,
                                 const float* __restrict__ b2, T* __restrict__ out, Geometry g) {
  corner_decode_block<T, MT, kPhases, false>(hidden, wcorner, base, w2, b2, out, g, StepWait{nullptr, 0});
}

// The pipelined launch beside the rollout (one anchor tile a warp: MT = 1 keeps the A fragments in
// 64 registers, and the cap lets a block share an SM with a rollout CTA), PH of the 16 phases a block.
template <typename T, int PH>
__global__ void __maxnreg__(kPipelinedRegs)
    fsd_corner_decode_pipelined_kernel(const T* __restrict__ hidden, const T* __restrict__ wcorner,
                                       const T* __restrict__ base, const float* __restrict__ w2,
                                       const float* __restrict__ b2, T* __restrict__ out, Geometry g,
                                       StepWait wait) {
  corner_decode_block<T, 1, PH, true>(hidden, wcorner, base, w2, b2, out, g, wait);
}

// Phases a pipelined block ($PRIORMOTION_FSD_PIPELINED_PHASES = 4, 8 or 16, read at each launch;
// default 16). Fewer phases a block load each block's A fragments more often but cut the work left
// after the rollout's last step. (Session 34, H100: at 4 the kernel took 424 us beside a 223 us
// rollout, one block of 21 us an SM at a time: it fell behind the steps.)
int pipelined_phases() {
  const char* v = std::getenv("PRIORMOTION_FSD_PIPELINED_PHASES");
  const int n = v == nullptr ? 16 : std::atoi(v);
  return n == 4 || n == 8 ? n : 16;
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

// The tensor-core path's operands in its layouts and the output, or fast == false where it does not
// apply (dtype, channels, scale, 1x1 width, alignment, 32-bit indices, or
// $PRIORMOTION_FSD_CORNER_DECODE_COMPOSITE): then the composite runs.
struct Prepared {
  bool fast = false;
  at::Tensor hidden, base, wc, w2, b2, out;
  Geometry g{};
};

Prepared prepare(const at::Tensor& hidden_in, const at::Tensor& corner_weight, const at::Tensor& base_in,
                 const at::Tensor& weight, const at::Tensor& bias, int64_t scale) {
  fsd_corner_decode_detail::check_inputs(hidden_in, corner_weight, base_in, weight, bias, scale);
  TORCH_CHECK(base_in.is_cuda(), "base must be a CUDA tensor here, got ", describe(base_in));
  Prepared r;
  const bool steps = hidden_in.dim() == 5;
  const auto dt = base_in.scalar_type();
  if (!((dt == at::kHalf || dt == at::kBFloat16) && hidden_in.size(steps ? 2 : 1) == kCin &&
        base_in.size(1) == kC && scale == kScale && weight.size(0) == kOut &&
        std::getenv("PRIORMOTION_FSD_CORNER_DECODE_COMPOSITE") == nullptr))
    return r;
  // Each (b, t) hidden map channels-last dense, read in place (fsd_decode's corner-map layout rule
  // holds for any (B, T, channels, rows, cols) maps); else one copy into that layout.
  const fsd_decode_detail::CornerMaps hm = fsd_decode_detail::corner_maps(hidden_in);
  r.hidden = hm.maps;
  r.base = base_in.contiguous(kCL);
  r.wc = corner_weight.contiguous(kCL);  // (N, 2, 2, Cin): the (N, K) B operand
  r.w2 = weight.to(at::kFloat).contiguous();
  r.b2 = bias.to(at::kFloat).contiguous();
  const int64_t B = r.base.size(0), T = hm.maps.size(1), h = hm.maps.size(3), w = hm.maps.size(4);
  const int64_t H = r.base.size(2), W = r.base.size(3);
  const int64_t rows = B * T * (h + 1) * (w + 1);
  // 4-byte pairs of hidden and base, 16-byte cp.async of the weights; 32-bit anchor and map indices.
  r.fast = aligned(hm.maps, 4) && hm.stride_b % 2 == 0 && hm.stride_t % 2 == 0 && aligned(r.base, 4) &&
           aligned(r.wc, 16) && rows < (int64_t{1} << 31) && B * T < (int64_t{1} << 31) &&
           (h + 1) * (w + 1) < (int64_t{1} << 30);
  if (!r.fast) return r;
  r.out = steps ? at::empty({B, T, kOut, H, W}, r.base.options()) : at::empty({B, kOut, H, W}, r.base.options());
  r.g = Geometry{static_cast<int>(B), static_cast<int>(T), static_cast<int>(h), static_cast<int>(w),
                 static_cast<int>(H), static_cast<int>(W), static_cast<int>(w + 1),
                 static_cast<int>((h + 1) * (w + 1)), hm.stride_b, hm.stride_t, rows};
  return r;
}

constexpr size_t kSmemBytes = 2 * kStageElems * sizeof(__half);  // 33.8 KB: no opt-in needed

// f(CUDA element type tag) for the prepared dtype (fp16 or bf16).
template <typename F>
void for_dtype(const Prepared& r, F&& f) {
  if (r.base.scalar_type() == at::kHalf)
    f(c10::Half{});
  else
    f(c10::BFloat16{});
}

at::Tensor fsd_corner_decode_cuda(const at::Tensor& hidden_in, const at::Tensor& corner_weight,
                                  const at::Tensor& base_in, const at::Tensor& weight,
                                  const at::Tensor& bias, int64_t scale) {
  const c10::cuda::CUDAGuard guard(base_in.device());
  const Prepared r = prepare(hidden_in, corner_weight, base_in, weight, bias, scale);
  if (!r.fast)
    return fsd_corner_decode_detail::composite(hidden_in, corner_weight, base_in, weight, bias, scale);
  if (r.g.rows == 0 || r.out.numel() == 0) return r.out;
  const int mt = tiles_per_warp();
  const int64_t per_block = int64_t{kWarps} * 16 * mt;
  const auto blocks = static_cast<unsigned>((r.g.rows + per_block - 1) / per_block);
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  for_dtype(r, [&](auto tag) {
    using A = decltype(tag);
    using T = typename CudaType<A>::type;
    const auto* hp = reinterpret_cast<const T*>(r.hidden.const_data_ptr<A>());
    const auto* wp = reinterpret_cast<const T*>(r.wc.const_data_ptr<A>());
    const auto* bp = reinterpret_cast<const T*>(r.base.const_data_ptr<A>());
    auto* op = reinterpret_cast<T*>(r.out.mutable_data_ptr<A>());
    const float *w2 = r.w2.const_data_ptr<float>(), *b2 = r.b2.const_data_ptr<float>();
    if (mt == 1)
      fsd_corner_decode_mma_kernel<T, 1><<<blocks, kWarps * 32, kSmemBytes, stream>>>(hp, wp, bp, w2, b2, op, r.g);
    else
      fsd_corner_decode_mma_kernel<T, 2><<<blocks, kWarps * 32, kSmemBytes, stream>>>(hp, wp, bp, w2, b2, op, r.g);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return r.out;
}

}  // namespace

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) { m.impl("fsd_corner_decode", &fsd_corner_decode_cuda); }

at::Tensor fsd_cuda::fsd_corner_decode_pipelined(const at::Tensor& hidden, const at::Tensor& corner_weight,
                                                 const at::Tensor& base, const at::Tensor& weight,
                                                 const at::Tensor& bias, int64_t scale,
                                                 const StepProgress& progress) {
  const c10::cuda::CUDAGuard guard(base.device());
  const Prepared r = prepare(hidden, corner_weight, base, weight, bias, scale);
  // Elsewhere, and where the hidden maps were copied into the kernel's layout (the copy ran after
  // the producer on the stream, so there is nothing left to overlap), the op's launch.
  if (!r.fast || !progress || r.hidden.data_ptr() != hidden.data_ptr())
    return fsd_corner_decode_cuda(hidden, corner_weight, base, weight, bias, scale);
  if (r.g.rows == 0 || r.out.numel() == 0) return r.out;
  TORCH_CHECK(static_cast<int64_t>(r.g.T) * progress.per_step < (int64_t{1} << 32),
              "fsd_corner_decode_pipelined: ", r.g.T, " steps of ", progress.per_step,
              " counts overflow the 32-bit step counter");
  constexpr int64_t kPerBlock = int64_t{kWarps} * 16;
  const int ph = pipelined_phases();
  const auto blocks = static_cast<unsigned>((r.g.rows + kPerBlock - 1) / kPerBlock * (kPhases / ph));
  int major = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&major, cudaDevAttrComputeCapabilityMajor, base.get_device()));
  cudaLaunchConfig_t cfg = {};
  cfg.gridDim = dim3(blocks);
  cfg.blockDim = dim3(kWarps * 32);
  cfg.dynamicSmemBytes = kSmemBytes;
  cfg.stream = c10::cuda::getCurrentCUDAStream();
  cudaLaunchAttribute attr[1];
  // Start once every CTA of the kernel before it on the stream (the rollout) allows it; without
  // the attribute (before sm_90) after it, when every wait passes at once.
  attr[0].id = cudaLaunchAttributeProgrammaticStreamSerialization;
  attr[0].val.programmaticStreamSerializationAllowed = 1;
  cfg.attrs = attr;
  cfg.numAttrs = major >= 9 ? 1 : 0;
  const StepWait wait{progress.counter, progress.per_step};
  for_dtype(r, [&](auto tag) {
    using A = decltype(tag);
    using T = typename CudaType<A>::type;
    const auto kernel = ph == 4   ? fsd_corner_decode_pipelined_kernel<T, 4>
                        : ph == 8 ? fsd_corner_decode_pipelined_kernel<T, 8>
                                  : fsd_corner_decode_pipelined_kernel<T, 16>;
    const auto launch = [&] {
      return cudaLaunchKernelEx(&cfg, kernel,
                                reinterpret_cast<const T*>(r.hidden.const_data_ptr<A>()),
                                reinterpret_cast<const T*>(r.wc.const_data_ptr<A>()),
                                reinterpret_cast<const T*>(r.base.const_data_ptr<A>()), r.w2.const_data_ptr<float>(),
                                r.b2.const_data_ptr<float>(), reinterpret_cast<T*>(r.out.mutable_data_ptr<A>()),
                                r.g, wait);
    };
    cudaError_t e = launch();
    if (e != cudaSuccess && cfg.numAttrs > 0) {  // a driver that refuses the attribute here: after
      (void)cudaGetLastError();                  // the rollout, where every wait passes at once
      TORCH_WARN_ONCE("fsd_corner_decode_pipelined: programmatic dependent launch refused (",
                      cudaGetErrorString(e), "); the FSD runs after the rollout");
      cfg.numAttrs = 0;
      e = launch();
    }
    C10_CUDA_CHECK(e);
  });
  return r.out;
}

}  // namespace priormotion
