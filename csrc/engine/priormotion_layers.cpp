// SPDX-License-Identifier: Apache-2.0
// Building blocks of the PriorMotion engine: strict weight reading, BN folding, linears (oneDNN
// prepacked on the CPU), LayerNorm, the FSD corner weight.
#include <ATen/TensorOperators.h>
#include <ATen/core/List.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/ops/cat.h>
#include <ATen/ops/einsum.h>
#include <ATen/ops/gelu.h>
#include <ATen/ops/linear.h>
#include <ATen/ops/sqrt.h>
#include <ATen/ops/sum.h>
#include <ATen/ops/zeros.h>
#include <c10/util/Exception.h>

#include "common/onednn.h"
#include "engine/priormotion_parts.h"
#include "ops/ops.h"

namespace priormotion::engine::pm_detail {

const at::Tensor& Weights::at(const std::string& key, at::IntArrayRef shape) {
  used_.insert(key);
  return tensor_at(sd_, key, shape);  // "checkpoint: missing key '...'" / "must have shape"
}

std::pair<at::Tensor, at::Tensor> Weights::fold(const std::string& conv, const std::string& bn,
                                                at::IntArrayRef wshape) {
  at::Tensor w = f64(conv + ".weight", wshape);
  at::Tensor b = f64(conv + ".bias", {wshape[0]});
  if (bn.empty()) return {w, b};
  const int64_t n = wshape[0];
  // Eval BatchNorm: y = s * (x - mean) + beta, s = gamma / sqrt(var + eps), rounded once later.
  at::Tensor s = f64(bn + ".weight", {n}) / at::sqrt(f64(bn + ".running_var", {n}) + 1e-5);
  mark(bn + ".num_batches_tracked");
  std::vector<int64_t> bshape(w.dim(), 1);
  bshape[0] = n;
  return {w * s.view(bshape), (b - f64(bn + ".running_mean", {n})) * s + f64(bn + ".bias", {n})};
}

Linear::Linear(const at::Tensor& weight, const std::optional<at::Tensor>& bias, const Target& t)
    : weight_(weight.to(t.device, t.dtype).contiguous()),
      onednn_(t.device.is_cpu() && onednn_supports(t.dtype) && onednn::linear_ops().ok()),
      widen_(onednn_ && onednn_widens(t.dtype)) {
  if (bias) bias_ = bias->to(t.device, t.dtype).contiguous();
  if (widen_ && bias_) wide_bias_ = bias_->to(at::kFloat);
}

at::Tensor Linear::operator()(const at::Tensor& x, bool gelu, const std::optional<at::Tensor>& add) {
  TORCH_CHECK(x.dim() == 2 && x.size(1) == weight_.size(1), "Linear: input must be (rows, ",
              weight_.size(1), "), got ", x.sizes());
  if (!onednn_) {
    at::Tensor y = at::linear(x, weight_, bias_);
    if (gelu) y = at::gelu(y);  // exact (erf) GELU, F.gelu's default
    if (add) y.add_(*add);
    return y;
  }
  // Widened: float32 operands (exact), the float32 primitive, one rounding at the end.
  const at::Tensor xc = (widen_ ? x.to(at::kFloat) : x).contiguous();
  auto it = packs_.find(xc.size(0));
  if (it == packs_.end())
    it = packs_.emplace(xc.size(0), onednn::linear_ops().reorder->call(
                                        widen_ ? weight_.to(at::kFloat) : weight_, xc.size(0)))
             .first;
  const std::optional<at::Tensor>& bias = widen_ ? wide_bias_ : bias_;
  at::Tensor y =
      add ? onednn::linear_ops().binary->call(
                xc, (widen_ ? add->to(at::kFloat) : *add).contiguous(), it->second, bias, "add")
          : onednn::linear_ops().unary->call(xc, it->second, bias, gelu ? "gelu" : "none",
                                             c10::List<std::optional<at::Scalar>>(), "none");
  return widen_ ? y.to(weight_.scalar_type()) : y;
}

LayerNorm::LayerNorm(Weights& w, const std::string& prefix, int64_t channels, const Target& t)
    : weight(w.at(prefix + ".weight", {channels}).to(t.device, t.dtype)),
      bias(w.at(prefix + ".bias", {channels}).to(t.device, t.dtype)) {}

at::Tensor LayerNorm::operator()(const at::Tensor& x) const {
  // CUDA: a warp per row (ATen's kernel gives PriorMotion's short 64-channel rows a block each);
  // CPU: a row in AVX-512 registers (ATen's took 2-3x as long).
  return ops::layer_norm_rows(x, weight, bias, 1e-5);
}

AttentionBlock::AttentionBlock(Weights& w, const std::string& p, int64_t c, int64_t hidden,
                               const Target& t)
    : norm1(w, p + ".norm1", c, t),
      norm2(w, p + ".norm2", c, t),
      qkv(w.at(p + ".qkv.weight", {3 * c, c}), w.at(p + ".qkv.bias", {3 * c}), t),
      proj(w.at(p + ".proj.weight", {c, c}), w.at(p + ".proj.bias", {c}), t),
      fc1(w.at(p + ".mlp.fc1.weight", {hidden, c}), w.at(p + ".mlp.fc1.bias", {hidden}), t),
      fc2(w.at(p + ".mlp.fc2.weight", {c, hidden}), w.at(p + ".mlp.fc2.bias", {c}), t) {}

at::Tensor corner_weight(const at::Tensor& w, int64_t scale) {
  TORCH_CHECK(scale >= 2 && w.dim() == 4 && w.size(2) == 3 && w.size(3) == 3,
              "corner_weight: needs a (C, Cin, 3, 3) weight and scale >= 2");
  // Phase q of an axis: which of the 3 taps land on corner tap 0 (low row a-1) or 1 (row a).
  at::Tensor a = at::zeros({scale, 2, 3}, w.options());
  auto acc = a.accessor<double, 3>();
  acc[0][0][0] = acc[0][0][1] = acc[0][1][2] = 1;  // q = 0: output row s*a - 1
  acc[1][0][0] = acc[1][1][1] = acc[1][1][2] = 1;  // q = 1: output row s*a
  for (int64_t q = 2; q < scale; ++q) acc[q][1][0] = acc[q][1][1] = acc[q][1][2] = 1;  // inner
  at::Tensor c = at::einsum("yud,xve,cide->yxciuv", {a, a, w});  // (s, s, C, Cin, 2, 2)
  return c.reshape({scale * scale * w.size(0), w.size(1), 2, 2});
}

at::Tensor tapsum_weight(const at::Tensor& w) {
  TORCH_CHECK(w.dim() == 4 && w.size(2) == 3 && w.size(3) == 3,
              "tapsum_weight: needs a (C, Cin, 3, 3) weight");
  // Tap types along an axis, as the sums' blocks: all three taps, tap 0 (before), tap 2 (after).
  const std::vector<std::pair<int64_t, int64_t>> types{{0, 3}, {0, 1}, {2, 3}};
  std::vector<at::Tensor> blocks;
  for (const auto& [y0, y1] : types)
    for (const auto& [x0, x1] : types)
      blocks.push_back(w.slice(2, y0, y1).slice(3, x0, x1).sum({2, 3}));
  return at::cat(blocks).unsqueeze(-1).unsqueeze(-1);
}

}  // namespace priormotion::engine::pm_detail
