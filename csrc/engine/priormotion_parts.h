// SPDX-License-Identifier: Apache-2.0
// Internal to the PriorMotion engine (priormotion_engine.h): the weight reader that enforces a
// strict state dict, the linear/LayerNorm building blocks and the RVpE / DSpG stages. Not installed.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/core/Device.h>

#include <map>
#include <optional>
#include <set>
#include <string>
#include <utility>
#include <vector>

#include "engine/env.h"
#include "engine/packed_conv.h"
#include "engine/priormotion_engine.h"
#include "engine/state_dict.h"

namespace priormotion::engine::pm_detail {

// Where and in what the engine runs (EngineOptions, minus what only the frame needs).
struct Target {
  at::ScalarType dtype;
  c10::Device device;
  bool tf32;
};

// Reads tensors of a state dict by key and shape (errors name the key), remembering what it read
// so that the engine can refuse keys the model does not have (strict loading, as ckpt.strict_load).
class Weights {
 public:
  explicit Weights(const StateDict& sd) : sd_(sd) {}
  const at::Tensor& at(const std::string& key, at::IntArrayRef shape);
  at::Tensor f64(const std::string& key, at::IntArrayRef shape) { return at(key, shape).to(at::kDouble); }
  // conv `conv` (+ eval BatchNorm `bn`, eps 1e-5), folded in float64; bn "" = no BN.
  std::pair<at::Tensor, at::Tensor> fold(const std::string& conv, const std::string& bn,
                                         at::IntArrayRef wshape);
  bool used(const std::string& key) const { return used_.count(key) > 0; }
  void mark(const std::string& key) { used_.insert(key); }

 private:
  const StateDict& sd_;
  std::set<std::string> used_;
};

// y = act(x W^T + b) [+ add] on 2-D x (rows, in). CPU with oneDNN for the dtype: the weight
// prepacked per row count (mkldnn::_linear_pointwise, GELU and the residual add as post-ops, what
// frozen/rvpe.PackedLinear runs); elsewhere at::linear, then GELU / add.
class Linear {
 public:
  Linear() = default;
  Linear(const at::Tensor& weight, const std::optional<at::Tensor>& bias, const Target& t);
  at::Tensor operator()(const at::Tensor& x, bool gelu = false,
                        const std::optional<at::Tensor>& add = {});
  bool onednn() const { return onednn_; }
  bool widened() const { return widen_; }  // oneDNN's float32 linears, rounded once
  const at::Tensor& weight() const { return weight_; }
  const std::optional<at::Tensor>& bias() const { return bias_; }

 private:
  at::Tensor weight_;
  std::optional<at::Tensor> bias_;
  bool onednn_ = false;
  bool widen_ = false;  // a bf16 engine on oneDNN's float32 linears (common/onednn.h)
  std::optional<at::Tensor> wide_bias_;
  std::map<int64_t, at::Tensor> packs_;
};

struct LayerNorm {
  at::Tensor weight, bias;
  LayerNorm() = default;
  LayerNorm(Weights& w, const std::string& prefix, int64_t channels, const Target& t);
  at::Tensor operator()(const at::Tensor& x) const;  // over the last axis, eps 1e-5
};

// Pre-norm attention block around one of our attention cores: x + proj(core(qkv(LN1(x)))), then
// + fc2(GELU(fc1(LN2(.)))) (models/attention.TemporalSelfAttentionBlock / SwinBlock).
struct AttentionBlock {
  LayerNorm norm1, norm2;
  Linear qkv, proj, fc1, fc2;
  AttentionBlock() = default;
  AttentionBlock(Weights& w, const std::string& prefix, int64_t channels, int64_t hidden,
                 const Target& t);
};

struct RVpEOutput {
  at::Tensor prior;     // B_prior (B, prior, h, w) channels-last, engine dtype
  at::Tensor p_moving;  // (B, 1, h, w) engine dtype
};

class RVpE {
 public:
  RVpE(const PriorMotionConfig& cfg, Weights& w, const Target& t);
  // features Bf (B, 32, H, W) channels-last, increments (B, Tf, 2, H, W), class / state logits
  // (B, 5 | 2, H, W), all in the engine dtype (stage 1's outputs).
  RVpEOutput operator()(const at::Tensor& features, const at::Tensor& increments,
                        const at::Tensor& class_logits, const at::Tensor& state_logits);
  std::vector<std::string> describe() const;

 private:
  at::Tensor instances(const at::Tensor& m0, const at::Tensor& class_probs,
                       const at::Tensor& p_moving, at::Tensor& valid);
  at::Tensor attention_mlp(AttentionBlock& b, const at::Tensor& x2, const at::Tensor& attn);

  PriorMotionConfig cfg_;
  Target t_;
  PackedConv lm_conv1_, lm_conv2_, lm_fold_, cs_conv1_, cs_conv2_, bf_down_, integrate_;
  bool lm_2d_ = false;  // the local motion convs in their time-folded 2-D form (CUDA)
  bool m0_fused_ = false;  // M0 by cumulative_motion_cpu / _cuda, else ATen's cumsum + cast
  bool tsa_fused_ = false;  // motion tokens / time mean by engine/tsa_tokens.h (CPU)
  // CUDA, unless $PRIORMOTION_TSA_ATEN=1: the motion tokens and TSA's first LayerNorm in one pass
  // (engine/tsa_tokens.h: motion_tokens_ln_cuda) with these float32 copies of the parameters;
  // otherwise ATen's linear + add and layer_norm_rows.
  bool tsa_cuda_ = false;
  bool tsa_pooled_ = false;  // ... pooling M0 itself (motion_tokens_ln_pooled_cuda), else ATen pools first
  at::Tensor tok_weight_t_f_, tok_bias_f_, tsa_ln1_w_f_, tsa_ln1_b_f_;
  // A low-precision CPU engine without the one-pass kernel: the tokens as float32 math (the
  // copies above) rounded once, as that pass does (ATen's CPU bf16 GEMM took a scalar path on
  // Zen 3: 75 ms for the 81,920 x 2 x 64 product, against 2 ms in float32).
  bool tokens_in_float32() const {
    return t_.device.is_cpu() && t_.dtype != at::kFloat && !tsa_fused_;
  }
  bool side_streams_ = false;  // CUDA: the vector and local branches beside the global one
  bool query_side_ = false;  // CUDA: the PCA's queries beside the instance path (operator())
  bool instance_inputs_cuda_ = false;  // CUDA: the LSTM inputs in one pass (instances())
  // CUDA: each attention block's tail (proj, residual, LN2, MLP, residual) as one
  // ops::attention_mlp launch where its kernel applies; $PRIORMOTION_ATTENTION_MLP=0 (read at
  // construction) keeps the ATen ops, for measurements.
  bool fused_mlp_ = false;
  bool topk_aten_ = true;  // the instances' top-k by ATen's stable sort (the CPU's default), else stable_topk
  at::Tensor tok_weight_, tok_bias_;  // motion tokens: Linear(2 -> D) and bias + time embedding
  AttentionBlock tsa_;
  Linear ssa_proj_;
  std::vector<AttentionBlock> ssa_;
  std::vector<at::Tensor> ssa_bias_;  // relative position bias tables, float32
  double rho_ = 0.5;
  // LSTM in float32, as stored: weights (4Hv, In), (4Hv, Hv), biases (4Hv,) (ops::lstm_final_state).
  at::Tensor lstm_wih_, lstm_whh_, lstm_bih_, lstm_bhh_;
  LayerNorm pca_norm_q_, pca_norm_kv_;
  Linear pca_q_, pca_kv_, pca_out_;
};

class DSpG {
 public:
  DSpG(const PriorMotionConfig& cfg, Weights& w, const Target& t);
  // features Bf (B, 32, H, W), RVpE's prior and p_moving -> (increments (B, Tf, 2, H, W), class
  // logits (B, 5, H, W), state logits (B, 2, H, W)) in the engine dtype.
  std::tuple<at::Tensor, at::Tensor, at::Tensor> operator()(const at::Tensor& features,
                                                            const RVpEOutput& r);
  std::vector<std::string> describe() const;

 private:
  struct Branch {
    PackedConv stem;
    std::vector<std::pair<PackedConv, PackedConv>> blocks;
    std::optional<PackedConv> proj;
  };
  Branch branch(Weights& w, const std::string& p, int64_t in, int64_t width, int64_t blocks,
                int64_t out, int64_t padded);
  at::Tensor run_body(Branch& b, const at::Tensor& x);
  // The FSD's increments (B, n, 2, H, W) of the hidden maps hs (B, n, hid, h, w) and the base.
  at::Tensor fsd(const at::Tensor& hs, const at::Tensor& base);

  PriorMotionConfig cfg_;
  Target t_;
  bool side_streams_ = false;  // CUDA: independent parts beside the rollout (operator())
  Branch dynamic_, static_;
  PackedConv mu_, h0_, fsd_base_, fsd_corner_, to_feature_, head1_, head2_;
  at::Tensor gate_w_, gate_b_, cand_w_, cand_b_;  // SGRU, engine dtype
  // CUDA: the rollout's step-invariant terms from the engine (sgru_rollout_terms.h): both Z0
  // halves as one conv of Z0 to 3 * hid channels with the biases fused, and the h halves of the
  // weights, channels-last, laid out once. Off with $PRIORMOTION_SGRU_TERMS=op (the op's per-call
  // terms: 2 weight re-layouts, 2 convs and 2 bias adds a frame, then 2 more weight copies).
  bool sgru_terms_ = false;
  PackedConv sgru_z_terms_;
  at::Tensor gate_wh_, cand_wh_;
  at::Tensor fsd_w2_, fsd_b2_;                    // FSD 1x1 output conv, float32
  // CUDA fp16/bf16 at FSD's shapes: the corner conv and the decode as one op (fsd_corner_decode,
  // no corners in memory) with this channels-last corner weight; undefined where the corner conv
  // + fsd_decode run (the default: without $PRIORMOTION_FSD_FUSED=1; the CPU, fp32/tf32, other
  // widths).
  at::Tensor fsd_corner_w_;
  // With fsd_corner_w_ and the engine's rollout terms ($PRIORMOTION_FSD_PIPELINED=1, which implies
  // the fused FSD): the FSD kernel launched beside the rollout, consuming its steps as they finish
  // (ops/fsd_corner_decode/cuda/fsd_corner_decode_pipelined.h); the same bits as after it.
  bool fsd_pipelined_ = false;
  // The FSD's route: the tap-sum maps (a 1x1 conv of h_t, 9 * fsd channels) + fsd_tapsum_decode
  // (7.1x fewer MACs than the corner conv), or the corner conv + fsd_decode. Tap sums on the CPU
  // by default, corners on CUDA until measured there; $PRIORMOTION_FSD_TAPSUM=1 / =0 at
  // construction picks either on any device.
  bool fsd_tapsum_on_ = false;
  PackedConv fsd_tapsum_;
  bool split_cuda_ = false;  // the bodies' inputs by dspg_split_cuda
  int64_t static_width_ = 0;  // the static body's channels as run ($PRIORMOTION_DSPG_STATIC_PAD)
};

// fsd_corner_weight (ops/fsd_decode.py) of a (C, Cin, 3, 3) float64 weight for nearest x scale.
at::Tensor corner_weight(const at::Tensor& w, int64_t scale);
// fsd_tapsum_weight (ops/fsd_tapsum_decode.py) of a (C, Cin, 3, 3) float64 weight: (9 * C, Cin, 1, 1).
at::Tensor tapsum_weight(const at::Tensor& w);

}  // namespace priormotion::engine::pm_detail
