// SPDX-License-Identifier: Apache-2.0
#include "engine/packed_conv.h"

#include <ATen/TensorOperators.h>
#include <ATen/core/List.h>
#include <ATen/ops/add.h>
#include <ATen/ops/conv2d.h>
#include <ATen/ops/conv3d.h>
#include <ATen/ops/cudnn_convolution.h>
#include <ATen/ops/cudnn_convolution_add_relu.h>
#include <ATen/ops/cudnn_convolution_relu.h>
#include <ATen/ops/relu.h>
#include <ATen/Context.h>
#include <c10/util/Exception.h>

#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>

#include "common/onednn.h"
#include "engine/conv3x3_wgmma.h"
#include "engine/conv_epilogue.h"
#include "engine/cuda_graph.h"
#include "ops/conv3x3_fused/conv3x3_fused.h"
#include "ops/conv3x3_winograd/conv3x3_winograd.h"
#include "ops/ops.h"

#if PRIORMOTION_WITH_CUDA
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_runtime_api.h>
#endif

namespace priormotion::engine {
using onednn::ops;

bool onednn_supports(at::ScalarType t) { return ops().serves(t); }
bool onednn_widens(at::ScalarType t) { return ops().widens(t); }

CudnnBenchmarkScope::CudnnBenchmarkScope(bool on) : active_(on) {
  if (!active_) return;
  old_ = at::globalContext().benchmarkCuDNN();
  at::globalContext().setBenchmarkCuDNN(true);
}

CudnnBenchmarkScope::~CudnnBenchmarkScope() {
  if (active_) at::globalContext().setBenchmarkCuDNN(old_);
}

PackedConv::PackedConv(const at::Tensor& weight, const std::optional<at::Tensor>& bias,
                       std::vector<int64_t> stride, std::vector<int64_t> padding,
                       at::ScalarType dtype, c10::Device device, bool tf32)
    : stride_(std::move(stride)), padding_(std::move(padding)) {
  const int64_t dims = weight.dim() - 2;
  TORCH_CHECK(dims == 2 || dims == 3, "PackedConv: weight must be 4-D or 5-D, got ",
              weight.sizes());
  TORCH_CHECK(static_cast<int64_t>(stride_.size()) == dims &&
                  static_cast<int64_t>(padding_.size()) == dims,
              "PackedConv: stride and padding need ", dims, " entries");
  dilation_.assign(dims, 1);
  format_ = dims == 2 ? at::MemoryFormat::ChannelsLast : at::MemoryFormat::ChannelsLast3d;
  TORCH_CHECK(!tf32 || (device.is_cuda() && dtype == at::kFloat),
              "PackedConv: TF32 is a CUDA float32 mode");
  weight_ = weight.to(device, dtype).contiguous(format_);
  if (bias) bias_ = bias->to(device, dtype).contiguous();
  onednn_ = device.is_cpu() && onednn_supports(dtype);
  widen_ = onednn_ && onednn_widens(dtype);
  if (widen_) {  // the dtype's values (rounded above) in float32: exact
    wide_weight_ = weight_.to(at::kFloat);
    if (bias_) wide_bias_ = bias_->to(at::kFloat);
  }
  cuda_ = device.is_cuda();
  tf32_ = tf32;
  const bool shape3x3 = dims == 2 && weight_.size(2) == 3 && weight_.size(3) == 3 &&
                        stride_ == std::vector<int64_t>{1, 1} && padding_ == std::vector<int64_t>{1, 1};
  // CPU: Winograd F(4x4, 3x3) where the route says (its rule, shared with the Python plans), unless
  // a transformed weight is not finite (then the direct convolution, which keeps inf/NaN local).
  if (device.is_cpu() && shape3x3 &&
      conv3x3_winograd_detail::engine_route(dtype, weight_.size(1), weight_.size(0)))
    winograd_ = conv3x3_winograd_detail::transform(weight_);
  if (cuda_ && shape3x3 && (dtype == at::kHalf || dtype == at::kBFloat16)) {
    const char* v = std::getenv("PRIORMOTION_CONV3X3");
    if (v && std::strcmp(v, "1") == 0) fused3x3_ = Fused3x3::kOn;
    if (v && std::strcmp(v, "auto") == 0) fused3x3_ = Fused3x3::kTimed;
    if (bias_) bias_f32_ = bias_->to(at::kFloat);
#if PRIORMOTION_WITH_CUDA
    const char* w = std::getenv("PRIORMOTION_CONV_WGMMA");
    if (w && std::strcmp(w, "1") == 0 &&
        conv3x3_wgmma_route::applies(weight_.size(1), weight_.size(0), dtype))
      wgmma_weight_ = conv3x3_wgmma_route::pack_weight(weight_);
#endif
  }
}

std::string PackedConv::describe() const {
  if (winograd_.defined())
    return "conv3x3_winograd (Winograd F(4x4, 3x3) in float32" +
           std::string(weight_.scalar_type() == at::kFloat ? "" : " on widened operands, rounded once") +
           ", bias/add/ReLU fused; PRIORMOTION_CONV3X3_WINOGRAD)";
  if (widen_)
    return "oneDNN prepacked in float32 on widened " + std::string(c10::toString(weight_.scalar_type())) +
           " operands, rounded once (no native " + c10::toString(weight_.scalar_type()) +
           " oneDNN on this CPU; mkldnn::_convolution_pointwise, ReLU/add post-ops)";
  if (onednn_) return "oneDNN prepacked (mkldnn::_convolution_pointwise, ReLU/add post-ops)";
  if (!cuda_) return "at::conv2d/conv3d (no oneDNN for this dtype)";
  const std::string prec = tf32_ ? "TF32" : c10::toString(weight_.scalar_type());
  if (wgmma_weight_.defined())
    return "conv3x3_wgmma (Hopper wgmma implicit GEMM, bias/add/ReLU fused, float32 sums rounded once; "
           "PRIORMOTION_CONV_WGMMA=1) on sm_90 where the input fits (H, W multiples of 8), else cuDNN, " +
           prec + ", channels-last";
  int fused = 0;
  for (const auto& [shape, pick] : fused3x3_pick_) fused += pick;
  if (fused3x3_ == Fused3x3::kOn)
    return "conv3x3_fused (implicit GEMM on tensor cores, bias/add/ReLU fused; PRIORMOTION_CONV3X3=1) "
           "where its kernel applies, else cuDNN, " + prec + ", channels-last";
  if (fused3x3_ == Fused3x3::kTimed && fused > 0)
    return "conv3x3_fused, timed faster than cuDNN (" + fused3x3_times_ + "; PRIORMOTION_CONV3X3=auto), " +
           prec + ", channels-last";
  const std::string timed = fused3x3_times_.empty() ? "" : " (conv3x3_fused timed slower: " + fused3x3_times_ + ")";
  if (weight_.scalar_type() != at::kFloat && cuda_fused_)
    return "cuDNN fused conv+bias(+add)+ReLU where ReLU follows (else cuDNN conv + one-pass "
           "bias/add epilogue, engine/conv_epilogue.h), " + prec + ", channels-last" + timed;
  std::string d = "cuDNN conv, " + prec + ", channels-last, then bias/add/ReLU in one pass "
                  "(engine/conv_epilogue.h)";
  if (!unfused_why_.empty()) d += " (fused form refused: " + unfused_why_ + ")";
  return d + timed;
}

at::Tensor PackedConv::run_cuda(const at::Tensor& x_in, bool relu,
                                const std::optional<at::Tensor>& add) {
  TORCH_CHECK(x_in.device() == weight_.device(), "PackedConv: input on ", x_in.device(),
              ", weights on ", weight_.device());
  const at::Tensor x = x_in.contiguous(format_);
#if PRIORMOTION_WITH_CUDA
  if (wgmma_weight_.defined()) {
    const std::optional<at::Tensor> a = add ? std::optional<at::Tensor>(add->contiguous(format_)) : std::nullopt;
    if (std::optional<at::Tensor> y =
            conv3x3_wgmma_route::run(x, wgmma_weight_, weight_.size(0), bias_f32_, a, relu))
      return *y;
  }
#endif
  if (fused3x3_ != Fused3x3::kOff && takes_fused3x3(x, relu, add)) return run_fused3x3(x, relu, add);
  return run_cudnn(x, relu, add);
}

at::Tensor PackedConv::run_fused3x3(const at::Tensor& x, bool relu,
                                    const std::optional<at::Tensor>& add) {
  return ops::conv3x3_fused(x, weight_, bias_f32_,
                            add ? std::optional<at::Tensor>(add->contiguous(format_)) : std::nullopt,
                            relu);
}

bool PackedConv::takes_fused3x3(const at::Tensor& x, bool relu, const std::optional<at::Tensor>& add) {
  if (!conv3x3_fused_detail::kernel_applies(x, weight_)) return false;
  if (fused3x3_ == Fused3x3::kOn) return true;
  const std::vector<int64_t> key = x.sizes().vec();
  const auto it = fused3x3_pick_.find(key);
  if (it != fused3x3_pick_.end()) return it->second;
#if PRIORMOTION_WITH_CUDA
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  cudaStreamCaptureStatus status = cudaStreamCaptureStatusNone;
  C10_CUDA_CHECK(cudaStreamIsCapturing(stream, &status));
  if (status != cudaStreamCaptureStatusNone) return false;  // no timing inside a capture: cuDNN
  // GPU time a call, in ms, as the frame's graph runs it: `reps` back-to-back calls captured in one
  // CUDA graph (after one eager warm-up batch, which also runs cuDNN's algorithm search in benchmark
  // mode), the best of 3 replays. A graph, because eager calls measure the host as well where a
  // call's launch overhead exceeds its GPU time: cuDNN's short layers (6-8 us) would then look
  // slower than they are in the frame. The device is idle first: during an engine's warm-up frame
  // its side streams may still be running kernels, and events on this stream would count the time
  // those hold the SMs against whichever route ran beside them (the first H200 run of this route,
  // session 22, made frames slower, which timing under contention would explain). Where the
  // capture fails, the same best of 3 over eager batches.
  const auto gpu_ms = [&](auto&& fn) {
    constexpr int reps = 10;
    const auto batch = [&] {
      at::Tensor y;
      for (int i = 0; i < reps; ++i) y = fn();
      return std::vector<at::Tensor>{y};
    };
    std::unique_ptr<CudaGraphRunner> graph;
    try {
      graph = std::make_unique<CudaGraphRunner>(batch, x.device(), /*warmup=*/1);
      timed_in_graphs_ = true;
    } catch (const c10::Error&) {
      graph.reset();
      (void)cudaGetLastError();  // a failed capture's error is not sticky; do not let it surface later
      timed_in_graphs_ = false;
      fn();  // the warm-up the runner would have done
    }
    C10_CUDA_CHECK(cudaDeviceSynchronize());
    cudaEvent_t e0, e1;
    C10_CUDA_CHECK(cudaEventCreate(&e0));
    C10_CUDA_CHECK(cudaEventCreate(&e1));
    float best = 0.0f;
    for (int round = 0; round < 3; ++round) {
      C10_CUDA_CHECK(cudaEventRecord(e0, stream));
      if (graph)
        graph->replay();
      else
        batch();
      C10_CUDA_CHECK(cudaEventRecord(e1, stream));
      C10_CUDA_CHECK(cudaEventSynchronize(e1));
      float ms = 0.0f;
      C10_CUDA_CHECK(cudaEventElapsedTime(&ms, e0, e1));
      if (round == 0 || ms < best) best = ms;
    }
    C10_CUDA_CHECK(cudaEventDestroy(e0));
    C10_CUDA_CHECK(cudaEventDestroy(e1));
    return best / reps;
  };
  const float lib = gpu_ms([&] { return run_cudnn(x, relu, add); });
  const float ours = gpu_ms([&] { return run_fused3x3(x, relu, add); });
  const bool pick = ours < lib;
  fused3x3_pick_.emplace(key, pick);
  // Every timed shape, picked or not, for describe() (and so for the engine's report).
  char buf[176];
  std::snprintf(buf, sizeof buf, "%s%lldx%lld %lld->%lld: %.1f us, cuDNN %.1f us%s%s",
                fused3x3_times_.empty() ? "" : "; ", static_cast<long long>(x.size(2)),
                static_cast<long long>(x.size(3)), static_cast<long long>(x.size(1)),
                static_cast<long long>(weight_.size(0)), 1e3 * ours, 1e3 * lib,
                timed_in_graphs_ ? "" : " (eager: the capture failed)", pick ? " (taken)" : "");
  fused3x3_times_ += buf;
  return pick;
#else
  (void)relu;
  (void)add;
  return false;
#endif
}

at::Tensor PackedConv::run_cudnn(const at::Tensor& x, bool relu,
                                 const std::optional<at::Tensor>& add) {
  if (relu && cuda_fused_ && weight_.scalar_type() != at::kFloat) {
    try {
      if (add)
        return at::cudnn_convolution_add_relu(x, weight_, add->contiguous(format_), 1.0, bias_,
                                              stride_, padding_, dilation_, 1);
      return at::cudnn_convolution_relu(x, weight_, bias_, stride_, padding_, dilation_, 1);
    } catch (const c10::Error& e) {
      cuda_fused_ = false;
      unfused_why_ = e.what_without_backtrace();
      unfused_why_ = unfused_why_.substr(0, unfused_why_.find('\n'));
    }
  }
  at::Tensor y = at::cudnn_convolution(x, weight_, padding_, stride_, dilation_, 1,
                                       at::globalContext().benchmarkCuDNN(),
                                       /*deterministic=*/false, /*allow_tf32=*/tf32_);
  conv_epilogue(y, bias_, add, relu);
  return y;
}

void conv_epilogue(at::Tensor& y, const std::optional<at::Tensor>& bias,
                   const std::optional<at::Tensor>& add, bool relu) {
  if (!bias && !add && !relu) return;  // a plain conv (the split decoder's skip halves)
  const char* env = std::getenv("PRIORMOTION_CONV_EPILOGUE");
  const bool aten = env != nullptr && std::strcmp(env, "aten") == 0;
#if PRIORMOTION_WITH_CUDA
  if (!aten && conv_epilogue_cuda(y, bias, add, relu)) return;
#else
  (void)aten;
#endif
  if (bias) {
    std::vector<int64_t> shape(y.dim(), 1);
    shape[1] = -1;
    y.add_(bias->view(shape));
  }
  if (add) y.add_(*add);
  if (relu) y.relu_();
}

const at::Tensor& PackedConv::pack(const at::Tensor& x) {
  const std::vector<int64_t> key = x.sizes().vec();
  auto it = packs_.find(key);
  if (it != packs_.end()) return it->second;
  return packs_
      .emplace(key, onednn::reorder_weight(widen_ ? wide_weight_ : weight_, padding_, stride_,
                                           dilation_, key))
      .first->second;
}

at::Tensor PackedConv::operator()(const at::Tensor& x_in, bool relu,
                                  const std::optional<at::Tensor>& add) {
  TORCH_CHECK(x_in.scalar_type() == weight_.scalar_type(), "PackedConv: input dtype ",
              x_in.scalar_type(), " != the engine's ", weight_.scalar_type());
  if (cuda_) return run_cuda(x_in, relu, add);
  if (winograd_.defined())
    return conv3x3_winograd_detail::forward_cpu(x_in, weight_, bias_, add, relu, winograd_);
  if (!onednn_) {
    at::Tensor y = weight_.dim() == 4
                       ? at::conv2d(x_in, weight_, bias_, stride_, padding_)
                       : at::conv3d(x_in, weight_, bias_, stride_, padding_);
    if (add) y = y + *add;
    return relu ? at::relu(y) : y;
  }
  // Widened: the operands in float32 (exact), the float32 primitive, one rounding at the end.
  const at::Tensor x = (widen_ ? x_in.to(at::kFloat) : x_in).contiguous(format_);
  const std::optional<at::Tensor>& bias = widen_ ? wide_bias_ : bias_;
  const at::Tensor& w = pack(x);
  at::Tensor y;
  if (!add) {
    y = ops().conv->call(x, w, bias, padding_, stride_, dilation_, 1, relu ? "relu" : "none",
                         c10::List<std::optional<at::Scalar>>(), "");
  } else {
    const at::Tensor a = (widen_ ? add->to(at::kFloat) : *add).contiguous(format_);
    y = ops().conv_add->call(x, a, w, bias, padding_, stride_, dilation_, 1, "add", std::nullopt,
                             relu ? std::optional<c10::string_view>("relu") : std::nullopt,
                             c10::List<std::optional<at::Scalar>>(), "");
  }
  return widen_ ? y.to(weight_.scalar_type()) : y;
}

}  // namespace priormotion::engine
