// SPDX-License-Identifier: Apache-2.0
// RVpE of the PriorMotion engine, ported from priormotion_rt/models/rvpe.py (and the runtime's
// frozen/rvpe.py plans). Shapes: B batch, H x W grid, h = H/4, w = W/4, Tf steps, D pattern
// channels, N = B*h*w cells, Nins instances.
#include <ATen/TensorOperators.h>
#include <ATen/ops/arange.h>
#include <ATen/ops/avg_pool2d.h>
#include <ATen/ops/cat.h>
#include <ATen/ops/cumsum.h>
#include <ATen/ops/floor_divide.h>
#include <ATen/ops/linear.h>
#include <ATen/ops/max_pool2d.h>
#include <ATen/ops/mean.h>
#include <ATen/ops/remainder.h>
#include <ATen/ops/rsub.h>
#include <ATen/ops/softmax.h>
#include <ATen/ops/sort.h>
#include <ATen/ops/stack.h>
#include <ATen/ops/where.h>
#include <ATen/ops/zeros.h>
#include <c10/util/Exception.h>

#include <cmath>
#include <cstdlib>
#include <string>
#include <tuple>
#include <utility>

#include "engine/cuda_graph.h"
#include "engine/cumulative_motion.h"
#include "engine/instance_inputs.h"
#include "engine/priormotion_parts.h"
#include "engine/tsa_tokens.h"
#include "ops/attention_mlp/attention_mlp.h"
#include "ops/ops.h"

namespace priormotion::engine::pm_detail {
namespace {
constexpr int64_t kDown = 4;  // rvpe.DOWNSAMPLE: the pattern grid is 1/4 of the BEV grid
int64_t strided_len(int64_t n) { return (n - 1) / 2 + 1; }  // after a k3 s2 p1 convolution

// Whether cumulative_motion_cpu takes its one-pass kernel here (it needs AVX-512 F/BW/VL or AVX2
// and runs ATen's cumsum + cast without them): what the route flag and the report go by.
bool cpu_m0_pass_runs() { return cumulative_motion_cpu_pass(); }

// A Conv3d (k3 over time, stride 2, padding 1) weight (Cout, Cin, 3, kh, kw) and bias over `steps`
// input steps as the equivalent 2-D conv over time-folded channels, (t, c) order on both sides:
// weight (To * Cout, steps * Cin, kh, kw) with block (o, i) = w[:, :, kt] where i = 2o - 1 + kt
// (zero elsewhere: the padding steps and the steps the kernel does not reach), bias repeated.
std::pair<at::Tensor, at::Tensor> time_banded(const at::Tensor& w, const at::Tensor& b,
                                              int64_t steps) {
  const int64_t co = w.size(0), ci = w.size(1), kt = w.size(2), to = strided_len(steps);
  TORCH_CHECK(kt == 3, "time_banded: a k3 Conv3d weight, got ", w.sizes());
  at::Tensor out = at::zeros({to, co, steps, ci, w.size(3), w.size(4)}, w.options());
  for (int64_t o = 0; o < to; ++o)
    for (int64_t k = 0; k < kt; ++k) {
      const int64_t i = 2 * o - 1 + k;
      if (i >= 0 && i < steps) out.select(0, o).select(1, i).copy_(w.select(2, k));
    }
  return {out.view({to * co, steps * ci, w.size(3), w.size(4)}), b.repeat({to})};
}

}  // namespace

RVpE::RVpE(const PriorMotionConfig& cfg, Weights& w, const Target& t) : cfg_(cfg), t_(t) {
  const int64_t d = cfg.pattern_channels, tf = cfg.out_seq_len;
  const int64_t c1 = cfg.local_motion_channels[0], c2 = cfg.local_motion_channels[1];
  const int64_t ncs = cfg.num_classes + cfg.num_states, hv = cfg.instance_hidden;
  auto conv = [&t](std::pair<at::Tensor, at::Tensor> wb, std::vector<int64_t> stride,
                   std::vector<int64_t> pad) {
    return PackedConv(wb.first, wb.second, std::move(stride), std::move(pad), t.dtype, t.device,
                      t.tf32);
  };
  const std::string p = "rvpe.";
  // LocalMotionEncoder: two Conv3d (k3, s2, p1) + BN + ReLU, then fold_proj (a 1x1 over the
  // folded (c, t) channels). Two forms, the same function:
  // - 3-D (the CPU): channels-last-3d Conv3d (ATen's CPU Conv3d would take its slow im2col path);
  //   fold_proj as one Conv3d with kernel (t, 1, 1) over the (B, c2, t, h, w) map.
  // - time-folded 2-D (CUDA): time folded into channels, (t, c) order, and each Conv3d as a 2-D
  //   conv whose weight is banded over time (output step o reads input steps 2o-1 .. 2o+1). cuDNN
  //   has no tensor-core Conv3d for 2 input channels and took a generic kernel (57 us at
  //   256 x 256 on an H200) for the first; the banded 2-D convs have 40 and 80 input channels.
  //   More multiply-adds (the zero bands), but tensor-core ones; M0 (B, Tf, 2, H, W) is already
  //   (B, Tf * 2, H, W) in (t, c) order. PRIORMOTION_LOCAL_MOTION_2D=1/0 forces a form (tests).
  lm_2d_ = t.device.is_cuda();
  if (const char* env = std::getenv("PRIORMOTION_LOCAL_MOTION_2D")) lm_2d_ = std::string(env) == "1";
  // M0 in one pass (engine/cumulative_motion.h, the same bits as ATen's cumsum + cast on the same
  // device); the default on both, PRIORMOTION_M0_ATEN=1 keeps ATen's (tests compare the two).
  // CUDA: the pass also writes the class/state softmaxes; since its run-per-cell kernel reads the
  // heads' 48-channel cells in place, the frame's replay is 21-58 us faster than with ATen's
  // passes (H100, session 30, 6/6 in-process rounds; sessions 16-17 had measured the generic
  // kernel, slower). (The CPU pass needs AVX-512; cumulative_motion_cpu runs ATen's path without
  // it, and the report says so.)
  m0_fused_ = !env_is("PRIORMOTION_M0_ATEN", "1") &&
              (t.device.is_cpu() ? cpu_m0_pass_runs() : t.device.is_cuda() && cuda_built());
  // The vector and local branches on side streams beside the global one (CUDA; on unless
  // $PRIORMOTION_SIDE_STREAMS=0, engine/cuda_graph.h: side_streams_requested).
  side_streams_ = t.device.is_cuda() && side_streams_requested();
  // The PCA's queries on a stream of their own inside the vector branch (operator()); off with
  // $PRIORMOTION_PCA_QUERY_SIDE=0 (a measurement switch: the same launches on one stream).
  query_side_ = side_streams_ && !env_is("PRIORMOTION_PCA_QUERY_SIDE", "0");
  // The instances' top-k: priormotion::stable_topk (CUDA: one bitonic-sort launch a sample) or
  // ATen's stable sort of every cell; the same cells, so the same bits. CUDA's default is the op
  // ($PRIORMOTION_TOPK_ATEN=1: ATen's): its kernel alone was slower than ATen's radix sort (37
  // against 27 us on an H200, session 29), but with the graph's priorities it is the chain's
  // shorter launch sequence that counts: 12 us off the replay on top of the other RVpE routes
  // (H200, session 32, 6 of 6 in-process rounds). The CPU keeps ATen's ($PRIORMOTION_TOPK_ATEN=0:
  // the op), unmeasured there.
  topk_aten_ = t.device.is_cuda() ? env_is("PRIORMOTION_TOPK_ATEN", "1")
                                  : !env_is("PRIORMOTION_TOPK_ATEN", "0");
  // CUDA: the instances' LSTM inputs (cells, gathers, means, positions) in one launch
  // (engine/instance_inputs.h, ATen's bits), 23-36 us faster a frame (H100, session 30);
  // $PRIORMOTION_INSTANCE_INPUTS_ATEN=1 keeps ATen's ops.
#if PRIORMOTION_WITH_CUDA
  instance_inputs_cuda_ = t.device.is_cuda() && cuda_built() &&
                          !env_is("PRIORMOTION_INSTANCE_INPUTS_ATEN", "1");
#endif
  fused_mlp_ = t.device.is_cuda() && cuda_built() && !env_is("PRIORMOTION_ATTENTION_MLP", "0");
  // The token embedding and the mean over time around the TSA in one pass each (CPU, AVX-512/AVX2);
  // PRIORMOTION_TSA_ATEN=1 keeps ATen's ops (tests compare the two).
  tsa_fused_ = !env_is("PRIORMOTION_TSA_ATEN", "1") &&
               tsa_tokens_supported(t.device, t.dtype, cfg.pattern_channels);
  auto [w1, b1] = w.fold(p + "local_motion.conv3d_1", p + "local_motion.bn3d_1", {c1, 2, 3, 3, 3});
  auto [w2, b2] = w.fold(p + "local_motion.conv3d_2", p + "local_motion.bn3d_2", {c2, c1, 3, 3, 3});
  const int64_t t2 = strided_len(tf), t4 = strided_len(t2);
  auto [fw, fb] = w.fold(p + "local_motion.fold_proj", "", {d, c2 * t4, 1, 1});
  if (lm_2d_) {
    auto [w1b, b1b] = time_banded(w1, b1, tf);
    auto [w2b, b2b] = time_banded(w2, b2, t2);
    lm_conv1_ = conv({w1b, b1b}, {2, 2}, {1, 1});
    lm_conv2_ = conv({w2b, b2b}, {2, 2}, {1, 1});
    // fold_proj's input channels from (c, t) order to the (t, c) order of the banded convs.
    lm_fold_ = conv({fw.view({d, c2, t4}).transpose(1, 2).reshape({d, t4 * c2, 1, 1}), fb}, {1, 1},
                    {0, 0});
  } else {
    lm_conv1_ = conv({w1, b1}, {2, 2, 2}, {1, 1, 1});
    lm_conv2_ = conv({w2, b2}, {2, 2, 2}, {1, 1, 1});
    lm_fold_ = conv({fw.view({d, c2, t4, 1, 1}), fb}, {1, 1, 1}, {0, 0, 0});
  }
  const int64_t lcs = cfg.local_class_state_channels;
  cs_conv1_ = conv(w.fold(p + "local_class_state.conv1", p + "local_class_state.bn1", {lcs, ncs, 3, 3}),
                   {2, 2}, {1, 1});
  cs_conv2_ = conv(w.fold(p + "local_class_state.conv2", p + "local_class_state.bn2", {d, lcs, 3, 3}),
                   {2, 2}, {1, 1});
  // MotionTokenEmbedding: Linear(2 -> D) + time embedding; the bias and the embedding summed once.
  tok_weight_ = w.at(p + "motion_tokens.proj.weight", {d, 2}).to(t.device, t.dtype);
  tok_bias_ = (w.f64(p + "motion_tokens.proj.bias", {d}) +
               w.f64(p + "motion_tokens.time_embedding", {tf, d}))
                  .to(t.device, t.dtype);
  tsa_ = AttentionBlock(w, p + "tsa", d, cfg.tsa_mlp_hidden, t);
  // CUDA's default ($PRIORMOTION_TSA_ATEN=1 keeps ATen's linear + add + LayerNorm). Alone it did
  // not gain (H100, session 30: median 1 us; H200, session 29: slower): RVpE's two branches end
  // together. With the graph's priorities and the vector branch's routes it takes 14-17 us more
  // off the replay (H200, session 32, 6 of 6 in-process rounds).
#if PRIORMOTION_WITH_CUDA
  tsa_cuda_ = !env_is("PRIORMOTION_TSA_ATEN", "1") && cuda_built() &&
              tsa_tokens_cuda_supported(t.device, t.dtype, d);
  tsa_pooled_ = tsa_cuda_ && !env_is("PRIORMOTION_TSA_POOL_ATEN", "1");
#endif
  if (tsa_cuda_ || tokens_in_float32()) {  // the dtype-rounded parameters, as the CPU pass reads them
    tok_weight_t_f_ = tok_weight_.to(at::kFloat).t().contiguous();
    tok_bias_f_ = tok_bias_.to(at::kFloat).contiguous();
  }
  if (tsa_cuda_) {
    tsa_ln1_w_f_ = tsa_.norm1.weight.to(at::kFloat).contiguous();
    tsa_ln1_b_f_ = tsa_.norm1.bias.to(at::kFloat).contiguous();
  }
  ssa_proj_ = Linear(w.at(p + "ssa_proj.weight", {d, d + ncs, 1, 1}).reshape({d, d + ncs}),
                     w.at(p + "ssa_proj.bias", {d}), t);
  const int64_t win = cfg.ssa_window;
  for (int i = 0; i < 2; ++i) {
    const std::string b = p + "ssa." + std::to_string(i);
    ssa_.emplace_back(w, b, d, cfg.ssa_mlp_hidden, t);
    // float32 tables (the kernels take float32 or qkv's dtype): no bf16 rounding of the bias.
    ssa_bias_.push_back(w.at(b + ".relative_position_bias", {(2 * win - 1) * (2 * win - 1), cfg.ssa_heads})
                            .to(t.device, at::kFloat)
                            .contiguous());
  }
  const double logit = w.at(p + "adaptive_weighting.rho_logit", {}).item<double>();
  rho_ = 1.0 / (1.0 + std::exp(-logit));  // a constant of the checkpoint: no per-frame sigmoid
  const int64_t nc = cfg.instance_block * cfg.instance_block;
  const int64_t in = 2 * nc + cfg.num_classes + 2;
  const std::string l = p + "instances.lstm.";
  lstm_wih_ = w.at(l + "weight_ih_l0", {4 * hv, in}).to(t.device, at::kFloat).contiguous();
  lstm_whh_ = w.at(l + "weight_hh_l0", {4 * hv, hv}).to(t.device, at::kFloat).contiguous();
  lstm_bih_ = w.at(l + "bias_ih_l0", {4 * hv}).to(t.device, at::kFloat);
  lstm_bhh_ = w.at(l + "bias_hh_l0", {4 * hv}).to(t.device, at::kFloat);
  bf_down_ = conv(w.fold(p + "bf_down.0", p + "bf_down.1", {d, cfg.feature_channels, kDown, kDown}),
                  {kDown, kDown}, {0, 0});
  pca_norm_q_ = LayerNorm(w, p + "pca.norm_query", d, t);
  pca_norm_kv_ = LayerNorm(w, p + "pca.norm_context", hv, t);
  pca_q_ = Linear(w.at(p + "pca.q_proj.weight", {d, d}), w.at(p + "pca.q_proj.bias", {d}), t);
  pca_kv_ = Linear(w.at(p + "pca.kv_proj.weight", {2 * d, hv}), w.at(p + "pca.kv_proj.bias", {2 * d}), t);
  pca_out_ = Linear(w.at(p + "pca.out_proj.weight", {d, d}), w.at(p + "pca.out_proj.bias", {d}), t);
  integrate_ = conv(w.fold(p + "integrate.0", p + "integrate.1", {cfg.prior_channels, 3 * d, 1, 1}),
                    {1, 1}, {0, 0});
}

// InstanceEncoder in float32 (a few thousand values): peaks of P(moving) * (1 - P(bg)) at 1/4
// resolution, the top Nins by a stable sort (ties -> lower index; fixed sizes, no host sync), the
// LSTM over their Tf-step trajectories. m0 (B, Tf, 2, H, W), probs (B, 5, H, W), p_moving
// (B, H, W) -> P_V (B, Nins, Hv); `valid` (B, Nins) bool.
at::Tensor RVpE::instances(const at::Tensor& m0, const at::Tensor& probs,
                           const at::Tensor& p_moving, at::Tensor& valid) {
  const int64_t b = m0.size(0), tf = m0.size(1), hh = m0.size(3), ww = m0.size(4);
  const int64_t n_ins = cfg_.num_instances, blk = cfg_.instance_block, ncls = probs.size(1);
  at::Tensor score =
      at::max_pool2d((p_moving * at::rsub(probs.select(1, 0), 1)).unsqueeze(1), {kDown, kDown})
          .squeeze(1);  // (B, h, w)
  const int64_t w = score.size(2), cells = score.size(1) * w;
  // select_instances: a peak equals the max of its 3x3 neighbourhood (plateaus keep all cells).
  at::Tensor peak = score == at::max_pool2d(score.unsqueeze(1), {3, 3}, {1, 1}, {1, 1}).squeeze(1);
  at::Tensor key = at::where(peak, score, -1.0).reshape({b, cells});
  const int64_t n = std::min(n_ins, cells);
  at::Tensor index, top;  // (B, n) the best keys' cells and the keys
  if (topk_aten_) {
    index = std::get<1>(at::sort(-key, /*stable=*/true, 1, false)).slice(1, 0, n);
    top = key.gather(1, index);
  } else {  // the same cells (the keys hold no -0.0): one launch on CUDA, not a sort of every cell
    std::tie(top, index) = ops::stable_topk(key, n);
  }
  valid = top >= cfg_.instance_threshold;
  if (n < n_ins) {  // tiny grids: invalid entries pointing at cell 0
    index = at::cat({index, at::zeros({b, n_ins - n}, index.options())}, 1);
    valid = at::cat({valid, at::zeros({b, n_ins - n}, valid.options())}, 1);
  }
  const double cell = cfg_.cell_size, scale = cfg_.position_scale;
#if PRIORMOTION_WITH_CUDA
  if (instance_inputs_cuda_ && m0.is_cuda()) {  // everything up to the LSTM in one launch
    const at::Tensor x = instance_inputs_cuda(m0, probs, index, kDown, blk, cell, scale);
    const at::Tensor h =
        std::get<0>(ops::lstm_final_state(x, lstm_wih_, lstm_whh_, lstm_bih_, lstm_bhh_));
    return h.view({b, n_ins, h.size(1)});
  }
#endif
  // The central blk x blk cells of each instance's 4x4 footprint at full resolution.
  const int64_t off = (kDown - blk) / 2, nc = blk * blk;
  at::Tensor d = at::arange(blk, index.options());
  at::Tensor rows = ((at::floor_divide(index, w) * kDown + off).view({b, n_ins, 1, 1}) +
                     d.view({1, 1, blk, 1}))
                        .expand({b, n_ins, blk, blk})
                        .reshape({b, n_ins, nc});
  at::Tensor cols = ((at::remainder(index, w) * kDown + off).view({b, n_ins, 1, 1}) +
                     d.view({1, 1, 1, blk}))
                        .expand({b, n_ins, blk, blk})
                        .reshape({b, n_ins, nc});
  at::Tensor lin = (rows * ww + cols).reshape({b, 1, n_ins * nc});
  at::Tensor disp = m0.reshape({b, tf * 2, hh * ww})
                        .gather(2, lin.expand({b, tf * 2, n_ins * nc}))
                        .view({b, tf, 2, n_ins, nc})
                        .permute({0, 3, 1, 4, 2});  // (B, Nins, Tf, nc, 2) metres
  at::Tensor cp = probs.reshape({b, ncls, hh * ww})
                      .gather(2, lin.expand({b, ncls, n_ins * nc}))
                      .view({b, ncls, n_ins, nc})
                      .mean(-1)
                      .transpose(1, 2);  // (B, Nins, 5)
  // Cell centres in metres (x along H, y along W, origin at the grid centre), as the reference.
  at::Tensor centre = at::stack({(rows.to(at::kFloat) + 0.5 - hh / 2.0) * cell,
                                 (cols.to(at::kFloat) + 0.5 - ww / 2.0) * cell},
                                -1) /
                      scale;  // (B, Nins, nc, 2)
  at::Tensor moved = centre.unsqueeze(2) + disp / scale;  // (B, Nins, Tf, nc, 2)
  at::Tensor x = at::cat({moved.flatten(3), cp.unsqueeze(2).expand({b, n_ins, tf, ncls}),
                          disp.mean(3)},
                         -1)
                     .reshape({b * n_ins, tf, 2 * nc + ncls + 2});
  // nn.LSTM (one layer, gates i, f, g, o), float32 (graph-capturable): the op runs all Tf steps
  // in one CUDA launch; on the CPU it is ATen's LSTM layer.
  const at::Tensor h = std::get<0>(ops::lstm_final_state(x, lstm_wih_, lstm_whh_, lstm_bih_, lstm_bhh_));
  return h.view({b, n_ins, h.size(1)});
}

// x + proj(attn) then + fc2(GELU(fc1(LN2(.)))). CUDA fp16/bf16 at the kernel's shapes: one
// attention_mlp launch (the rows stay in registers from attn to the output); otherwise the linears
// with both residual adds fused into them (oneDNN post-ops on the CPU).
at::Tensor RVpE::attention_mlp(AttentionBlock& blk, const at::Tensor& x2, const at::Tensor& attn) {
  if (fused_mlp_ && blk.proj.bias() && blk.fc1.bias() && blk.fc2.bias() &&
      attention_mlp_detail::kernel_applies(t_.dtype, x2.size(1), blk.fc1.weight().size(0)))
    return ops::attention_mlp(x2, attn, blk.proj.weight(), *blk.proj.bias(), blk.norm2.weight,
                              blk.norm2.bias, blk.fc1.weight(), *blk.fc1.bias(), blk.fc2.weight(),
                              *blk.fc2.bias(), 1e-5);
  at::Tensor y = blk.proj(attn, false, x2);
  return blk.fc2(blk.fc1(blk.norm2(y), true), false, y);
}

RVpEOutput RVpE::operator()(const at::Tensor& features, const at::Tensor& inc,
                            const at::Tensor& cls_logits, const at::Tensor& state_logits) {
  const at::ScalarType dt = t_.dtype;
  const int64_t b = features.size(0), hh = features.size(2), ww = features.size(3);
  const int64_t tf = cfg_.out_seq_len, d = cfg_.pattern_channels;
  const int64_t h = hh / kDown, w = ww / kDown, n = b * h * w;
  const int64_t ncs = cfg_.num_classes + cfg_.num_states;
  // Probabilities and M0 (cumulative) in float32: cheap, and they feed the float32 instance path.
  at::Tensor cls_p, st_p, cs;  // (B, 5, H, W), (B, 2, H, W) and both as (B, 7, H, W), float32
  at::Tensor m0f, m0;          // (B, Tf, 2, H, W) float32 and dt
  if (m0_fused_ && inc.is_cpu()) {
    std::tie(m0f, m0) = cumulative_motion_cpu(inc, dt);
#if PRIORMOTION_WITH_CUDA
  } else if (m0_fused_ && inc.is_cuda()) {
    // With the heads' map (the engine's own stage 1): both softmaxes in the same pass, written as
    // one (B, 7, H, W) map whose channel slices are cls_p and st_p (no cat); ATen's bits.
    std::tie(cs, m0f, m0) =
        heads_front_cuda(inc, cls_logits, state_logits, dt, /*m0_cells_last=*/lm_2d_);
    if (cs.defined()) {
      cls_p = cs.slice(1, 0, cls_logits.size(1));
      st_p = cs.slice(1, cls_logits.size(1));
    }
#endif
  } else {
    m0f = at::cumsum(inc, 1, at::kFloat);
    m0 = m0f.to(dt);
  }
  if (!cs.defined()) {
    cls_p = at::softmax(cls_logits, 1, at::kFloat);
    st_p = at::softmax(state_logits, 1, at::kFloat);
    cs = at::cat({cls_p, st_p}, 1);
  }  // (B, 7, H, W)

  // Three branches meet only at the integration: the vector prior (instances, LSTM, PCA), the
  // local raster branch and the global one (TSA, SSA). With side streams (CUDA) the first two run
  // beside the third, each a chain of small launches that leaves most SMs idle; the same launches
  // either way, so the same bits.
  // The vector branch is as long as the global one (the frame's own stream): both critical for the
  // graph's priorities (cuda_graph.h); the local branch and the PCA's queries are not.
  SideStream vector_side(t_.device, side_streams_, /*critical=*/true), local_side(t_.device, side_streams_);

  // Vector prior: instances, their LSTM states, and the PCA of the cells (bf_down) over them.
  const std::vector<at::Tensor> vec = vector_side.run([&] {
    // The PCA's queries depend on the features only: with side streams (CUDA) on a stream of their
    // own beside the instance path (the vector branch's longest chain: sort, ~20 index kernels,
    // gathers, the LSTM), which they followed on one stream (~22 us at the end of RVpE's longest
    // branch on an H200, session 29). The same launches either way, so the same bits.
    SideStream query_side(t_.device, query_side_);
    const std::vector<at::Tensor> bq = query_side.run([&] {
      at::Tensor bf_down = bf_down_(features, true);  // (B, D, h, w) channels-last
      at::Tensor q = pca_q_(pca_norm_q_(bf_down.permute({0, 2, 3, 1}).reshape({n, d})));
      return std::vector<at::Tensor>{bf_down, q.view({b, h * w, d})};
    });
    at::Tensor valid;
    at::Tensor p_v = instances(m0f, cls_p, st_p.select(1, 1), valid);  // (B, Nins, Hv) float32
    const int64_t n_ins = p_v.size(1), hv = p_v.size(2);
    at::Tensor kv = pca_kv_(pca_norm_kv_(p_v.to(dt).reshape({b * n_ins, hv}))).view({b, n_ins, 2 * d});
    query_side.join();  // into the vector branch's stream
    const at::Tensor& bf_down = bq[0];
    const at::Tensor& q = bq[1];
    at::Tensor pa = ops::window_attention_pca(q, kv.slice(2, 0, d), kv.slice(2, d), cfg_.pca_heads, valid);
    // Zero (not out_proj's bias) for a sample without valid instances, as the reference.
    at::Tensor pca = pca_out_(pa.reshape({n, d})).view({b, h, w, d}) *
                     valid.any(1).to(dt).view({b, 1, 1, 1});
    return std::vector<at::Tensor>{bf_down, pca.permute({0, 3, 1, 2})};
  });

  // Local branch: F_local = F_M_local + F_CS_local (B, D, h, w).
  const at::Tensor f_local = local_side.run([&] {
    at::Tensor f_cs = cs_conv2_(cs_conv1_(cs.to(dt), true), true);
    if (lm_2d_) {  // (B, Tf * 2, H, W) -> (B, t2 * c1, H/2, W/2) -> (B, t4 * c2, h, w) -> (B, D, h, w)
      at::Tensor xm = lm_conv2_(lm_conv1_(m0.reshape({b, tf * 2, hh, ww}), true), true);
      return lm_fold_(xm, false, f_cs);
    }
    at::Tensor xm = lm_conv2_(lm_conv1_(m0.permute({0, 2, 1, 3, 4}), true), true);  // (B, c2, t, h, w)
    return at::Tensor(lm_fold_(xm, false).select(2, 0) + f_cs);
  });

  // Global branch: TSA over each cell's Tf motion tokens, mean over time.
  // CUDA: the tokens and TSA's first LayerNorm in one pass (engine/tsa_tokens.h), by default
  // pooling M0's 4 x 4 windows itself (ATen's pool's bits; $PRIORMOTION_TSA_POOL_ATEN=1 pools
  // with ATen first). CPU: one pass, float32 math rounded once.
  at::Tensor x2, x2_norm;
#if PRIORMOTION_WITH_CUDA
  if (tsa_pooled_)
    std::tie(x2, x2_norm) = motion_tokens_ln_pooled_cuda(m0, kDown, tok_weight_t_f_, tok_bias_f_,
                                                         tsa_ln1_w_f_, tsa_ln1_b_f_, 1e-5);
#endif
  // (B, Tf * 2, h, w) -> (B*h*w, Tf, 2): a view where pooled is channels-last (CUDA M0 cells-last).
  // One 2-D product: at B = 1 `seq` is a permuted view, on which a 3-D at::linear runs one small
  // bmm per cell (4096 of them).
  at::Tensor seq;
  if (!x2.defined())
    seq = at::avg_pool2d(m0.reshape({b, tf * 2, hh, ww}), {kDown, kDown})
              .permute({0, 2, 3, 1})
              .reshape({n, tf, 2});
#if PRIORMOTION_WITH_CUDA
  if (tsa_cuda_ && !x2.defined())
    std::tie(x2, x2_norm) = motion_tokens_ln_cuda(seq, tok_weight_t_f_, tok_bias_f_, tsa_ln1_w_f_,
                                                  tsa_ln1_b_f_, 1e-5, dt);
#endif
  if (!x2.defined()) {
    if (tsa_fused_) {
      x2 = motion_tokens_cpu(seq, tok_weight_, tok_bias_);
    } else if (tokens_in_float32()) {
      x2 = at::linear(seq.reshape({n * tf, 2}).to(at::kFloat), tok_weight_t_f_.t())
               .view({n, tf, d})
               .add_(tok_bias_f_)
               .to(dt)
               .view({n * tf, d});
    } else {
      x2 = at::linear(seq.reshape({n * tf, 2}), tok_weight_)
               .view({n, tf, d})
               .add_(tok_bias_)
               .view({n * tf, d});
    }
    x2_norm = tsa_.norm1(x2);
  }
  at::Tensor qkv = tsa_.qkv(x2_norm).view({n, tf, 3 * d});
  at::Tensor attn = ops::window_attention_tsa(qkv, cfg_.tsa_heads).reshape({n * tf, d});
  at::Tensor tokens = attention_mlp(tsa_, x2, attn).view({n, tf, d});
  // The mean over time (B*h*w, D). On the CPU one pass (engine/tsa_tokens.h): ATen's bf16 mean
  // first copies the whole (N, Tf, D) map to float32 (3-7 ms of a bf16 frame).
  at::Tensor f_m_global = tsa_fused_ ? time_mean_cpu(tokens)
                          : tokens.is_cpu() && dt != at::kFloat
                              ? at::mean(tokens, {1}, false, at::kFloat).to(dt)
                              : tokens.mean(1);
  // SSA: the 1x1 projection of [F_M_global, pooled C0/S0 probabilities] as a linear over cells,
  // then two Swin blocks on the (B, h, w, D) token map (the second shifted by window / 2).
  at::Tensor cs_pool = at::avg_pool2d(cs, {kDown, kDown}).to(dt).permute({0, 2, 3, 1}).reshape({n, ncs});
  at::Tensor xs = ssa_proj_(at::cat({f_m_global, cs_pool}, 1));  // (N, D)
  for (size_t i = 0; i < ssa_.size(); ++i) {
    AttentionBlock& blk = ssa_[i];
    const int64_t shift = i ? cfg_.ssa_window / 2 : 0;
    at::Tensor q = blk.qkv(blk.norm1(xs)).view({b, h, w, 3 * d});
    at::Tensor a = ops::window_attention_ssa(q, cfg_.ssa_heads, cfg_.ssa_window, shift, ssa_bias_[i])
                       .reshape({n, d});
    xs = attention_mlp(blk, xs, a);
  }
  at::Tensor f_global = xs.view({b, h, w, d}).permute({0, 3, 1, 2});  // channels-last view

  local_side.join();
  vector_side.join();
  at::Tensor raster = at::add(f_local * (1.0 - rho_), f_global, rho_);  // P_R
  at::Tensor prior = integrate_(at::cat({vec[0], raster, vec[1]}, 1), true);
  at::Tensor p_moving = at::avg_pool2d(st_p.slice(1, 1, 2), {kDown, kDown}).to(dt);
  return {prior, p_moving};
}

std::vector<std::string> RVpE::describe() const {
  const bool cpu = t_.device.is_cpu();
  std::vector<std::string> r;
  r.push_back(std::string("RVpE local branches (") +
              (lm_2d_ ? "local motion: time folded into channels, 2-D convs with time-banded "
                        "weights x2 + 1x1 fold (+ F_CS_local fused)"
                      : "local motion: Conv3d x2 + fold as a (t,1,1) Conv3d") +
              "; class/state: 2-D convs x2), bf_down, integrate: " + lm_conv1_.describe());
  r.push_back(std::string("RVpE linears (motion tokens, TSA, SSA, PCA): ") +
              (tsa_.qkv.widened() ? "oneDNN prepacked in float32 on widened operands, rounded "
                                    "once (mkldnn::_linear_pointwise, GELU/residual post-ops)"
               : tsa_.qkv.onednn() ? "oneDNN prepacked (mkldnn::_linear_pointwise, GELU/residual "
                                     "post-ops)"
                                 : (cpu ? "at::linear" : "at::linear (cuBLAS)")) +
              "; LayerNorm priormotion::layer_norm_rows");
  r.push_back(std::string("RVpE M0: ") +
              (m0_fused_ ? (cpu ? "one CPU pass (engine/cumulative_motion.h, ATen's bits)"
                                : "one CUDA pass, with the class/state softmaxes on the heads' "
                                  "map (engine/cumulative_motion_cuda.cu, ATen's bits)")
                         : "at::cumsum (float64 accumulation on the CPU) + cast") +
              "; motion tokens and TSA mean over time: " +
              (tsa_fused_ ? "one vector pass each (engine/tsa_tokens.h: AVX-512 or AVX2)"
               : tsa_cuda_ ? std::string("tokens + TSA's first LayerNorm in one CUDA pass "
                                         "(engine/tsa_tokens_cuda.cu") +
                                 (tsa_pooled_ ? ", M0's 4 x 4 pool in the same pass" : "") + "), at::mean"
               : tokens_in_float32() ? "at::linear + add in float32, rounded once, at::mean"
                   : "at::linear + add, at::mean"));
  r.push_back("RVpE attention cores: priormotion::window_attention_tsa / _ssa (shifted windows, "
              "float32 bias tables) / _pca");
  if (fused_mlp_ && attention_mlp_detail::kernel_applies(t_.dtype, cfg_.pattern_channels,
                                                         cfg_.tsa_mlp_hidden))
    r.push_back("RVpE attention block tails (proj + residual + LN2 + MLP + residual): one "
                "priormotion::attention_mlp launch each (TSA; the Swin blocks where their hidden "
                "width fits the kernel too)");
  if (side_streams_)
    r.push_back(std::string("RVpE branches: the vector prior (instances, LSTM, PCA") +
                (query_side_ ? "; the PCA's queries on a stream of their own beside the instances"
                             : "") +
                ") and the local branch each on a side stream beside the global one (TSA, SSA), "
                "joined before the integration");
  r.push_back(std::string("RVpE instances: float32 peak score + ") +
              (topk_aten_ ? "stable at::sort top-k" : "priormotion::stable_topk") +
              (instance_inputs_cuda_ ? " (fixed size, no host sync) + the LSTM inputs in one CUDA "
                                       "pass (engine/instance_inputs.h); LSTM in float32: "
                                     : " (fixed size, no host sync) + gathers; LSTM in float32: ") +
              "priormotion::lstm_final_state (CUDA: all steps in one kernel; CPU: ATen's LSTM layer)");
  return r;
}

}  // namespace priormotion::engine::pm_detail
