// SPDX-License-Identifier: Apache-2.0
// Probe of the wgmma 3x3 convolution (csrc/engine/conv3x3_wgmma_kernel.cuh) on its own, before it
// is wired into the engine: against a float32 reference kernel on random data, then timed in a
// CUDA graph (20 launches a replay). No torch needed:
//   nvcc -std=c++17 -O3 -gencode=arch=compute_90a,code=sm_90a -I csrc -o /tmp/wconv \
//        tools/gpu_probe_wgmma_conv.cu && /tmp/wconv
// Prints, per shape: max |out - ref|, max |ref|, the mean time a launch and TFLOP/s. Under Nsight
// Compute: PROBE_NO_TIMING=1 ncu --section SpeedOfLight --section WarpStateStats -c 5 /tmp/wconv
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <random>
#include <vector>

#include "engine/conv3x3_wgmma_kernel.cuh"
#include "engine/conv3x3_wgmma_bulk_kernel.cuh"

using namespace priormotion;

#define CK(x)                                                                            \
  do {                                                                                   \
    cudaError_t e_ = (x);                                                                \
    if (e_ != cudaSuccess) {                                                             \
      std::printf("CUDA error %s at %s:%d\n", cudaGetErrorString(e_), __FILE__, __LINE__); \
      std::exit(1);                                                                      \
    }                                                                                    \
  } while (0)

// out[p][o] = act(sum_{tap, c} x[p + tap][c] * w[o][tap][c] + bias[o] + add[p][o]), float32.
__global__ void reference_conv(const __half* x, const __half* w, const float* bias, const __half* add,
                               float* out, int B, int H, int W, int cin, int cout, int relu) {
  const int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x;
  if (i >= int64_t(B) * H * W * cout) return;
  const int o = i % cout;
  const int64_t p = i / cout;
  const int xx = p % W, yy = (p / W) % H, b = p / (int64_t(W) * H);
  float s = 0.0f;
  for (int t = 0; t < 9; ++t) {
    const int sy = yy + t / 3 - 1, sx = xx + t % 3 - 1;
    if (sy < 0 || sy >= H || sx < 0 || sx >= W) continue;
    const __half* xp = x + ((int64_t(b) * H + sy) * W + sx) * cin;
    const __half* wp = w + (int64_t(o) * 9 + t) * cin;
    for (int c = 0; c < cin; ++c) s += __half2float(xp[c]) * __half2float(wp[c]);
  }
  s += bias[o];
  if (add) s += __half2float(add[p * cout + o]);
  if (relu && s < 0.0f) s = 0.0f;
  out[i] = s;
}

// STAGES 3 or 4: the single-CTA kernel; CS (2 or 4, STAGES ignored): the cluster-multicast one;
// SW = 1 or 2: the 128-byte-swizzled kernel (CS 1, 2 or 4) with base offset 0 (SW 1) or dx (SW 2);
// WG = 2: the bulk kernel with two warpgroups a CTA (8 x 16-pixel tiles).
template <int CIN, int NT, int STAGES, int CS = 0, int SW = 0, int WG = 1>
void run(int cout, bool with_add, int B = 1, int H = 64, int W = 64) {
  using namespace conv3x3_wgmma;
  {  // a variant that does not fit this GPU's shared memory is reported, not run
    constexpr int need = (SW || CS) ? bulk_smem_bytes<CIN, NT, SW, WG>() : smem_bytes<CIN, NT, STAGES>();
    int optin = 0;
    CK(cudaDeviceGetAttribute(&optin, cudaDevAttrMaxSharedMemoryPerBlockOptin, 0));
    if (need > optin) {
      std::printf("cin %3d cout %3d NT %3d cs %d sw %d wg %d: needs %d bytes of shared memory, %d here: not run\n",
                  CIN, cout, NT, CS, SW, WG, need, optin);
      return;
    }
  }
  std::mt19937 rng(1234 + CIN + NT);
  std::uniform_real_distribution<float> U(-1.0f, 1.0f);
  const int64_t nx = int64_t(B) * H * W * CIN, nw = int64_t(cout) * 9 * CIN, no = int64_t(B) * H * W * cout;
  std::vector<__half> hx(nx), hw(nw), hadd(no), hwp(nw);
  std::vector<float> hb(cout);
  const float ws = 1.0f / std::sqrt(9.0f * CIN);
  for (auto& v : hx) v = __float2half(U(rng));
  for (auto& v : hw) v = __float2half(U(rng) * ws);
  for (auto& v : hadd) v = __float2half(U(rng));
  for (auto& v : hb) v = U(rng) * 0.1f;
  // Pack: (cout / NT, 9, CIN / 8, NT, 8) from (cout, 9, CIN).
  for (int s = 0; s < cout / NT; ++s)
    for (int t = 0; t < 9; ++t)
      for (int c8 = 0; c8 < CIN / 8; ++c8)
        for (int n = 0; n < NT; ++n)
          for (int e = 0; e < 8; ++e)
            hwp[((((int64_t(s) * 9 + t) * (CIN / 8) + c8) * NT + n) * 8) + e] =
                hw[(int64_t(s * NT + n) * 9 + t) * CIN + c8 * 8 + e];
  // The swizzled packing: (cout / NT, 9, CIN / 64 blocks, NT, 8 chunks at c ^ (n % 8), 8), zero past CIN.
  constexpr int CB = (CIN + 63) / 64;
  if (SW) {
    hwp.assign(int64_t(cout / NT) * 9 * CB * NT * 64, __float2half(0.0f));
    for (int s = 0; s < cout / NT; ++s)
      for (int t = 0; t < 9; ++t)
        for (int b = 0; b < CB; ++b)
          for (int n = 0; n < NT; ++n)
            for (int c = 0; c < 8; ++c)
              for (int e = 0; e < 8; ++e) {
                const int ch = b * 64 + c * 8 + e;
                if (ch < CIN)
                  hwp[((((int64_t(s) * 9 + t) * CB + b) * NT + n) * 8 + (c ^ (n & 7))) * 8 + e] =
                      hw[(int64_t(s * NT + n) * 9 + t) * CIN + ch];
              }
  }
  const int64_t nwp = int64_t(hwp.size());
  __half *dx, *dw, *dwp, *dadd, *dout;
  float *db, *dref;
  CK(cudaMalloc(&dx, nx * 2));
  CK(cudaMalloc(&dw, nw * 2));
  CK(cudaMalloc(&dwp, nwp * 2));
  CK(cudaMalloc(&dadd, no * 2));
  CK(cudaMalloc(&dout, no * 2));
  CK(cudaMalloc(&db, cout * 4));
  CK(cudaMalloc(&dref, no * 4));
  CK(cudaMemcpy(dx, hx.data(), nx * 2, cudaMemcpyHostToDevice));
  CK(cudaMemcpy(dw, hw.data(), nw * 2, cudaMemcpyHostToDevice));
  CK(cudaMemcpy(dwp, hwp.data(), nwp * 2, cudaMemcpyHostToDevice));
  CK(cudaMemcpy(dadd, hadd.data(), no * 2, cudaMemcpyHostToDevice));
  CK(cudaMemcpy(db, hb.data(), cout * 4, cudaMemcpyHostToDevice));
  CK(cudaMemset(dout, 0xff, no * 2));  // NaN pattern: unwritten outputs show
  reference_conv<<<(no + 255) / 256, 256>>>(dx, dw, db, with_add ? dadd : nullptr, dref, B, H, W, CIN, cout, 1);
  CK(cudaGetLastError());
  Args a{dx, dwp, db, with_add ? dadd : nullptr, dout, B, H, W, cout, 1};
  // (SW 1 / 2 = the bulk kernel's kSw128 / kSw128Base layouts.)
  const auto kernel = (SW || CS) ? conv3x3_wgmma_bulk_kernel<__half, CIN, NT, (CS ? CS : 1), SW, WG>
                                 : conv3x3_wgmma_kernel<__half, CIN, NT, STAGES>;
  constexpr int smem = (SW || CS) ? bulk_smem_bytes<CIN, NT, SW, WG>() : smem_bytes<CIN, NT, STAGES>();
  constexpr int threads = kThreads * WG;
  CK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, smem));
  const dim3 grid(B * (H / 8) * (W / (8 * WG)), cout / NT);
  // In clusters of CS along x where CS > 1 (the bulk kernel has no __cluster_dims__).
  cudaLaunchAttribute attr[1];
  attr[0].id = cudaLaunchAttributeClusterDimension;
  attr[0].val.clusterDim.x = CS > 1 ? CS : 1;
  attr[0].val.clusterDim.y = attr[0].val.clusterDim.z = 1;
  const auto launch = [&](cudaStream_t stream) {
    cudaLaunchConfig_t cfg = {};
    cfg.gridDim = grid;
    cfg.blockDim = dim3(threads);
    cfg.dynamicSmemBytes = smem;
    cfg.stream = stream;
    cfg.attrs = attr;
    cfg.numAttrs = CS > 1 ? 1 : 0;
    CK(cudaLaunchKernelEx(&cfg, kernel, a));
  };
  launch(0);
  CK(cudaGetLastError());
  CK(cudaDeviceSynchronize());
  std::vector<__half> ho(no);
  std::vector<float> hr(no);
  CK(cudaMemcpy(ho.data(), dout, no * 2, cudaMemcpyDeviceToHost));
  CK(cudaMemcpy(hr.data(), dref, no * 4, cudaMemcpyDeviceToHost));
  double err = 0, mref = 0;
  int64_t bad = 0, first_bad = -1;
  for (int64_t i = 0; i < no; ++i) {
    const double o = __half2float(ho[i]), r = hr[i];
    const double e = std::fabs(o - r);
    if (!(e <= 0.02 + 0.01 * std::fabs(r))) {
      if (first_bad < 0) first_bad = i;
      ++bad;
    }
    if (e > err || std::isnan(e)) err = std::isnan(e) ? INFINITY : e;
    mref = std::fmax(mref, std::fabs(r));
  }
  // Timing: 20 launches a graph, 50 replays after 5 (PROBE_NO_TIMING=1: none, so that a profiler's
  // launch count names the cases in order: `ncu -c 5` = the first five variants, one launch each).
  if (const char* v = std::getenv("PROBE_NO_TIMING"); v && v[0] == '1') {
    std::printf("cin %3d cout %3d NT %3d cs %d sw %d wg %d: max|err| %.3e (%lld bad)\n", CIN, cout, NT, CS, SW, WG,
                err, static_cast<long long>(bad));
    cudaFree(dx); cudaFree(dw); cudaFree(dwp); cudaFree(dadd); cudaFree(dout); cudaFree(db); cudaFree(dref);
    return;
  }
  cudaStream_t st;
  CK(cudaStreamCreate(&st));
  cudaGraph_t graph;
  cudaGraphExec_t exec;
  CK(cudaStreamBeginCapture(st, cudaStreamCaptureModeGlobal));
  for (int i = 0; i < 20; ++i) launch(st);
  CK(cudaStreamEndCapture(st, &graph));
  CK(cudaGraphInstantiate(&exec, graph, 0));
  for (int i = 0; i < 5; ++i) CK(cudaGraphLaunch(exec, st));
  cudaEvent_t e0, e1;
  CK(cudaEventCreate(&e0));
  CK(cudaEventCreate(&e1));
  CK(cudaEventRecord(e0, st));
  for (int i = 0; i < 50; ++i) CK(cudaGraphLaunch(exec, st));
  CK(cudaEventRecord(e1, st));
  CK(cudaEventSynchronize(e1));
  float ms = 0;
  CK(cudaEventElapsedTime(&ms, e0, e1));
  const double us = ms * 1e3 / (50 * 20), flop = 2.0 * B * H * W * cout * 9.0 * CIN;
  std::printf("cin %3d cout %3d NT %3d st %d cs %d sw %d wg %d add %d  grid %4d x %d  smem %6d  max|err| %.3e (max|ref| %.2f, %lld bad%s%lld)  "
              "%7.2f us  %6.1f TFLOP/s\n",
              CIN, cout, NT, STAGES, CS, SW, WG, int(with_add), grid.x, grid.y, smem, err, mref, static_cast<long long>(bad),
              bad ? ", first at " : "", static_cast<long long>(bad ? first_bad : 0), us, flop / us * 1e-6);
  if (bad) {
    const int64_t i = first_bad;
    std::printf("  first bad: out %.4f ref %.4f (pixel %lld, channel %lld)\n", __half2float(ho[i]), hr[i],
                static_cast<long long>(i / cout), static_cast<long long>(i % cout));
  }
  cudaFree(dx); cudaFree(dw); cudaFree(dwp); cudaFree(dadd); cudaFree(dout); cudaFree(db); cudaFree(dref);
  cudaGraphExecDestroy(exec); cudaGraphDestroy(graph); cudaStreamDestroy(st);
}

int main() {
  cudaDeviceProp p;
  CK(cudaGetDeviceProperties(&p, 0));
  std::printf("%s, %d SMs, %zu KB shared memory a block (opt-in)\n", p.name, p.multiProcessorCount,
              p.sharedMemPerBlockOptin / 1024);
  run<192, 96, 4, 1, 1>(192, false);   // swizzled, base offset 0 / dx: which does the hardware want
  run<192, 96, 4, 1, 2>(192, false);
  run<96, 48, 4, 1, 1>(96, false);
  run<96, 48, 4, 1, 2>(96, false);
  run<192, 96, 4, 2, 1>(192, true);     // swizzled + 2- and 4-CTA multicast
  run<192, 96, 4, 2, 2>(192, true);
  run<192, 96, 4, 4, 2>(192, true);
  run<192, 96, 4, 4, 1>(192, true);
  run<128, 96, 4, 2, 2>(192, false);
  run<128, 96, 4, 2, 1>(192, false);
  run<96, 48, 4, 2, 2>(96, false);
  run<96, 48, 4, 2, 1>(96, false);
  run<32, 96, 4, 2, 2>(192, false);
  run<32, 96, 4, 2, 1>(192, false);
  run<192, 96, 4, 2, 2>(192, false, 2, 32, 48);
  run<128, 96, 4, 1, 2, 2>(192, false);  // two warpgroups a CTA (64 CTAs): swizzled, no swizzle
  run<128, 96, 4, 2, 2, 2>(192, false);
  run<192, 96, 4, 1, 0, 2>(192, true);
  run<192, 96, 4, 2, 0, 2>(192, true);
  run<96, 48, 4, 1, 2, 2>(96, false);
  run<192, 96, 4>(192, true);          // no swizzle: the cp.async kernel, the bulk one, multicast
  run<192, 96, 4, 1, 0>(192, true);
  run<192, 96, 4, 2>(192, true);
  run<192, 96, 4, 4>(192, true);
  run<96, 48, 4, 2>(96, false);
  run<128, 96, 4, 2>(192, false);
  run<32, 96, 4, 2>(192, false);
  run<128, 32, 4, 2>(64, false);
  return 0;
}
