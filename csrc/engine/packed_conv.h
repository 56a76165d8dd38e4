// SPDX-License-Identifier: Apache-2.0
// One frozen convolution for the C++ engine (the C++ twin of priormotion_rt/frozen/conv.py):
// BatchNorm folded in float64 and rounded once, the weight reordered once per input shape into
// oneDNN's layout (mkldnn::_reorder_convolution_weight) and run as mkldnn::_convolution_pointwise
// with ReLU and/or a residual add as post-ops; a bf16 engine on a CPU where oneDNN has only
// float32 runs the float32 primitive on widened operands and rounds once (common/onednn.h:
// widening); at::conv2d/conv3d where oneDNN is absent. 3x3 stride-1 padding-1 convolutions that
// conv3x3_winograd's route takes (float32, channels multiples of the CPU's lanes, C_in * C_out <=
// 256^2; $PRIORMOTION_CONV3X3_WINOGRAD) run as that op instead (Winograd F(4x4, 3x3), 2-3.5x faster).
// On CUDA: channels-last weights for cuDNN; fp16/bf16 with ReLU run as cuDNN's fused
// convolution + bias (+ residual) + ReLU (at::cudnn_convolution_relu / _add_relu); fp32 runs
// at::cudnn_convolution with TF32 explicitly on or off (the engine's precision, not the process's
// global flag), then bias/add/ReLU. If cuDNN refuses the fused form for a shape, the first call
// falls back to the unfused one for good and describe() says why.
// $PRIORMOTION_CONV3X3 (read when the convolution is built): "1" runs every fp16/bf16 3x3, stride 1,
// padding 1 convolution that conv3x3_fused's kernel takes (C_in, C_out multiples of 32) as that op
// instead of cuDNN; "auto" times both on each new input shape (outside graph capture: CUDA events,
// after a warm-up call of each) and keeps the faster; unset or anything else: cuDNN only (the
// default until the kernel has run on a GPU). describe() says which ran.
// $PRIORMOTION_CONV_WGMMA=1 (read when built): fp16/bf16 3x3 convolutions of the shapes
// engine/conv3x3_wgmma.h lists run its Hopper kernel on sm_90 devices (cuDNN elsewhere).
// Not thread-safe by itself: the pack cache fills on first use of a shape (the engine serialises).
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/core/Device.h>

#include <map>
#include <optional>
#include <string>
#include <vector>

namespace priormotion::engine {

class PackedConv {
 public:
  PackedConv() = default;
  // weight (Cout, Cin, k...) and bias (Cout,) in float64 (folded); 2-D or 3-D.
  PackedConv(const at::Tensor& weight, const std::optional<at::Tensor>& bias,
             std::vector<int64_t> stride, std::vector<int64_t> padding, at::ScalarType dtype,
             c10::Device device = c10::Device(c10::kCPU), bool tf32 = false);

  // act(conv(x) + bias [+ add]); x in the engine's dtype; channels-last output.
  at::Tensor operator()(const at::Tensor& x, bool relu, const std::optional<at::Tensor>& add = {});

  int64_t out_channels() const { return weight_.size(0); }
  // Which library routine runs this convolution (for the engine's report).
  std::string describe() const;

 private:
  const at::Tensor& pack(const at::Tensor& x);
  at::Tensor run_cuda(const at::Tensor& x, bool relu, const std::optional<at::Tensor>& add);
  at::Tensor run_cudnn(const at::Tensor& x, bool relu, const std::optional<at::Tensor>& add);
  at::Tensor run_fused3x3(const at::Tensor& x, bool relu, const std::optional<at::Tensor>& add);
  // Whether this input shape runs conv3x3_fused (PRIORMOTION_CONV3X3), timing it once if "auto".
  bool takes_fused3x3(const at::Tensor& x, bool relu, const std::optional<at::Tensor>& add);

  at::Tensor weight_;
  std::optional<at::Tensor> bias_;
  std::vector<int64_t> stride_, padding_, dilation_;
  at::MemoryFormat format_ = at::MemoryFormat::ChannelsLast;
  bool onednn_ = false;
  at::Tensor winograd_;       // CPU, 3x3: conv3x3_winograd's weight transform where it runs
  bool widen_ = false;        // oneDNN in float32 for a bf16 engine (common/onednn.h)
  at::Tensor wide_weight_;    // widen_: weight_ and bias_ as float32 (exact)
  std::optional<at::Tensor> wide_bias_;
  bool cuda_ = false, tf32_ = false;
  bool cuda_fused_ = true;    // fp16/bf16 + ReLU: cuDNN's fused form until it refuses a shape
  std::string unfused_why_;  // cuDNN's message when it did
  std::map<std::vector<int64_t>, at::Tensor> packs_;
  enum class Fused3x3 { kOff, kOn, kTimed } fused3x3_ = Fused3x3::kOff;
  std::optional<at::Tensor> bias_f32_;                 // bias_ widened, for conv3x3_fused
  std::map<std::vector<int64_t>, bool> fused3x3_pick_;  // kTimed: the faster, per input shape
  std::string fused3x3_times_;                          // kTimed: every shape's timing, for describe()
  at::Tensor wgmma_weight_;  // PRIORMOTION_CONV_WGMMA=1: the wgmma route's packed weight (conv3x3_wgmma.h)
  bool timed_in_graphs_ = true;                         // kTimed: the last timing ran in a CUDA graph
};

// cuDNN benchmark mode for the duration of an engine call on CUDA: cuDNN times the candidate
// algorithms of each new convolution shape once and keeps the fastest (its heuristics picked
// algorithms 2x slower for fp32 MotionNet on an H100). The flag is ATen's process-wide one and is
// restored on exit; `on` = false leaves it alone.
class CudnnBenchmarkScope {
 public:
  explicit CudnnBenchmarkScope(bool on);
  ~CudnnBenchmarkScope();
  CudnnBenchmarkScope(const CudnnBenchmarkScope&) = delete;
  CudnnBenchmarkScope& operator=(const CudnnBenchmarkScope&) = delete;

 private:
  bool active_, old_ = false;
};

// Whether oneDNN prepacked convolutions serve this dtype on this build and CPU: natively or
// widened to float32 (common/onednn.h).
bool onednn_supports(at::ScalarType dtype);
// Whether they serve it widened: float32 primitives, the result rounded to the dtype once.
bool onednn_widens(at::ScalarType dtype);


}  // namespace priormotion::engine
