// SPDX-License-Identifier: Apache-2.0
// Host side of the wgmma 3x3 convolution route (engine/conv3x3_wgmma.h): the instantiation table,
// the weight packing and the launch.
#include "engine/conv3x3_wgmma.h"

#include <ATen/cuda/CUDAContext.h>
#include <ATen/ops/arange.h>
#include <ATen/ops/bitwise_and.h>
#include <ATen/ops/bitwise_xor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_runtime_api.h>

#include <cstdlib>
#include <cstring>
#include <type_traits>

#include "common/cuda_launch.cuh"
#include "engine/conv3x3_wgmma_kernel.cuh"
#include "engine/conv3x3_wgmma_bulk_kernel.cuh"

namespace priormotion::engine::conv3x3_wgmma_route {
namespace {

using conv3x3_wgmma::Args;
constexpr int kStages = 4;

// Output channels a CTA: 128 CTAs over a 64 x 64 map's 64 tiles where C_out allows.
int slice_of(int64_t cout) { return cout == 192 ? 96 : cout == 96 ? 48 : cout == 64 ? 32 : 0; }

// $PRIORMOTION_CONV_WGMMA_CLUSTER (read at each call; graphs keep what their capture read): the CTAs that share each weight tap by multicast,
// 1 (none: the single-CTA kernel, the default: the one run on a GPU so far, session 35), 2 or 4.
// Grids whose pixel tiles are not a multiple of it take the single-CTA kernel.
int cluster_size() {
  const char* v = std::getenv("PRIORMOTION_CONV_WGMMA_CLUSTER");
  const int n = v ? std::atoi(v) : 1;
  return n == 2 || n == 4 ? n : 1;
}

// $PRIORMOTION_CONV_WGMMA_LAYOUT (read at construction by PackedConv, which packs for it, and at each
// call here): unset = no swizzle; "sw128" = 128-byte swizzle, descriptor base offset 0; "sw128b" =
// base offset dx (which of the two the hardware wants is what the probe measures). fp16 only.
int layout() {
  const char* v = std::getenv("PRIORMOTION_CONV_WGMMA_LAYOUT");
  if (v && std::strcmp(v, "sw128") == 0) return conv3x3_wgmma::kSw128;
  if (v && std::strcmp(v, "sw128b") == 0) return conv3x3_wgmma::kSw128Base;
  return conv3x3_wgmma::kInterleave;
}

// A launch of `kernel` (128 * wg threads a CTA) in clusters of `cs` CTAs along x (1: none).
template <typename Kernel>
void launch_kernel(Kernel kernel, int smem, const dim3& grid, const Args& a, int dev, cudaStream_t stream,
                   int cs = 1, int wg = 1) {
  cuda_launch::allow_dynamic_shared_memory(reinterpret_cast<const void*>(kernel), smem, dev);
  cudaLaunchConfig_t cfg = {};
  cfg.gridDim = grid;
  cfg.blockDim = dim3(conv3x3_wgmma::kThreads * wg);
  cfg.dynamicSmemBytes = static_cast<size_t>(smem);
  cfg.stream = stream;
  cudaLaunchAttribute attr[1];
  attr[0].id = cudaLaunchAttributeClusterDimension;
  attr[0].val.clusterDim.x = static_cast<unsigned>(cs);
  attr[0].val.clusterDim.y = 1;
  attr[0].val.clusterDim.z = 1;
  cfg.attrs = attr;
  cfg.numAttrs = cs > 1 ? 1 : 0;
  C10_CUDA_CHECK(cudaLaunchKernelEx(&cfg, kernel, a));
}

template <typename T, int CIN, int NT, int CS, int L>
void launch_bulk(const dim3& grid, const Args& a, int dev, cudaStream_t stream) {
  using namespace conv3x3_wgmma;
  launch_kernel(conv3x3_wgmma_bulk_kernel<T, CIN, NT, CS, L>, bulk_smem_bytes<CIN, NT, L>(), grid, a, dev, stream, CS);
}

// The cp.async kernel unless a cluster or the swizzled layout is asked for (the swizzled one in
// fp16 only: a measurement route, 2-CTA clusters at most).
template <typename T, int CIN, int NT>
void launch(const Args& a, int dev, cudaStream_t stream) {
  using namespace conv3x3_wgmma;
  const int tiles = a.B * (a.H / 8) * (a.W / 8), cs = cluster_size(), l = layout();
  const dim3 grid(tiles, a.cout / NT);
  if constexpr (std::is_same_v<T, __half>) {
    if (l != kInterleave) {
      const bool two = cs >= 2 && tiles % 2 == 0;
      if (l == kSw128Base)
        return two ? launch_bulk<T, CIN, NT, 2, kSw128Base>(grid, a, dev, stream)
                   : launch_bulk<T, CIN, NT, 1, kSw128Base>(grid, a, dev, stream);
      return two ? launch_bulk<T, CIN, NT, 2, kSw128>(grid, a, dev, stream)
                 : launch_bulk<T, CIN, NT, 1, kSw128>(grid, a, dev, stream);
    }
  }
  if (cs == 4 && tiles % 4 == 0) return launch_bulk<T, CIN, NT, 4, kInterleave>(grid, a, dev, stream);
  if (cs >= 2 && tiles % 2 == 0) return launch_bulk<T, CIN, NT, 2, kInterleave>(grid, a, dev, stream);
  launch_kernel(conv3x3_wgmma_kernel<T, CIN, NT, kStages>, smem_bytes<CIN, NT, kStages>(), grid, a, dev, stream);
}

// The table of instantiated (C_in, NT): with `a` null it only says whether (cin, nt) is one of
// them (applies() and run() ask so); otherwise it launches. Built only with an sm_90a target
// (setup.py's PRIORMOTION_SM90A): elsewhere the kernels trap, and the table is empty.
template <typename T>
bool dispatch(int64_t cin, int nt, const Args* a, int dev = 0, cudaStream_t s = nullptr) {
#ifdef PRIORMOTION_SM90A
  const auto go = [&](auto launcher) { return a ? (launcher(*a, dev, s), true) : true; };
  if (cin == 192 && nt == 96) return go(launch<T, 192, 96>);
  if (cin == 128 && nt == 96) return go(launch<T, 128, 96>);
  if (cin == 32 && nt == 96) return go(launch<T, 32, 96>);
  if (cin == 96 && nt == 48) return go(launch<T, 96, 48>);
  if (cin == 128 && nt == 48) return go(launch<T, 128, 48>);
  if (cin == 128 && nt == 32) return go(launch<T, 128, 32>);
#else
  (void)cin, (void)nt, (void)a, (void)dev, (void)s;
#endif
  return false;
}

bool instantiated(int64_t cin, int nt) { return dispatch<__half>(cin, nt, nullptr); }

}  // namespace

bool applies(int64_t cin, int64_t cout, at::ScalarType dtype) {
  return (dtype == at::kHalf || dtype == at::kBFloat16) && instantiated(cin, slice_of(cout));
}

at::Tensor pack_weight(const at::Tensor& weight) {
  const int64_t cout = weight.size(0), cin = weight.size(1), nt = slice_of(cout);
  TORCH_CHECK(nt > 0 && weight.dim() == 4 && weight.size(2) == 3 && weight.size(3) == 3 && cin % 8 == 0,
              "conv3x3_wgmma: no kernel for weight ", weight.sizes());
  if (weight.scalar_type() == at::kHalf && layout() != conv3x3_wgmma::kInterleave) {
    // (cout/nt, 9, cin/64 blocks, nt, 8 chunks, 8): chunk c of row n at c ^ (n % 8), zero past cin.
    const int64_t cb = (cin + 63) / 64;
    at::Tensor w = at::zeros({cout, 9, cb * 64}, weight.options());
    w.narrow(2, 0, cin).copy_(weight.permute({0, 2, 3, 1}).reshape({cout, 9, cin}));
    w = w.view({cout / nt, nt, 9, cb, 8, 8}).permute({0, 2, 3, 1, 4, 5});  // (s, 9, cb, n, c, 8)
    at::Tensor n = at::arange(nt, weight.options().dtype(at::kLong)).view({nt, 1});
    at::Tensor c = at::arange(8, weight.options().dtype(at::kLong)).view({1, 8});
    at::Tensor logical = at::bitwise_xor(c, at::bitwise_and(n, 7));  // physical chunk p holds c = p ^ (n % 8)
    return w.gather(4, logical.view({1, 1, 1, nt, 8, 1}).expand(w.sizes())).contiguous();
  }
  // (cout, cin, 3, 3) -> (cout/nt, nt, 9, cin/8, 8) -> (cout/nt, 9, cin/8, nt, 8)
  return weight.permute({0, 2, 3, 1})
      .reshape({cout / nt, nt, 9, cin / 8, 8})
      .permute({0, 2, 3, 1, 4})
      .contiguous();
}

std::optional<at::Tensor> run(const at::Tensor& x, const at::Tensor& packed, int64_t cout,
                              const std::optional<at::Tensor>& bias_f32,
                              const std::optional<at::Tensor>& add, bool relu) {
  if (!x.is_cuda() || x.dim() != 4 || !packed.defined()) return std::nullopt;
  const int64_t B = x.size(0), cin = x.size(1), H = x.size(2), W = x.size(3);
  const int nt = slice_of(cout);
  if (!instantiated(cin, nt) || H % 8 || W % 8 || B * (H / 8) * (W / 8) > INT32_MAX || B == 0 ||
      !x.is_contiguous(at::MemoryFormat::ChannelsLast) || x.scalar_type() != packed.scalar_type() ||
      (packed.numel() != cout * cin * 9 && packed.numel() != cout * ((cin + 63) / 64) * 64 * 9) ||
      !cuda_launch::is_aligned16(x) || !cuda_launch::is_aligned16(packed))
    return std::nullopt;
  if (add && (add->sizes() != at::IntArrayRef({B, cout, H, W}) || add->scalar_type() != x.scalar_type() ||
              add->device() != x.device() || !add->is_contiguous(at::MemoryFormat::ChannelsLast) ||
              !cuda_launch::is_aligned16(*add)))
    return std::nullopt;
  if (bias_f32 && (bias_f32->scalar_type() != at::kFloat || bias_f32->numel() != cout || !bias_f32->is_contiguous()))
    return std::nullopt;
  const int dev = x.device().index();
  if (at::cuda::getDeviceProperties(dev)->major != 9) return std::nullopt;  // ATen caches the properties
  c10::cuda::CUDAGuard guard(x.device());
  at::Tensor out = at::empty({B, cout, H, W}, x.options().memory_format(at::MemoryFormat::ChannelsLast));
  Args a{x.const_data_ptr(), packed.const_data_ptr(),
         bias_f32 ? bias_f32->const_data_ptr<float>() : nullptr, add ? add->const_data_ptr() : nullptr,
         out.mutable_data_ptr(), static_cast<int>(B), static_cast<int>(H), static_cast<int>(W),
         static_cast<int>(cout), relu ? 1 : 0};
  const cudaStream_t s = c10::cuda::getCurrentCUDAStream();
  const bool ran = x.scalar_type() == at::kHalf ? dispatch<__half>(cin, nt, &a, dev, s)
                                                : dispatch<__nv_bfloat16>(cin, nt, &a, dev, s);
  if (!ran) return std::nullopt;
  return out;
}

}  // namespace priormotion::engine::conv3x3_wgmma_route
