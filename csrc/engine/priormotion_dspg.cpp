// SPDX-License-Identifier: Apache-2.0
// DSpG of the PriorMotion engine, ported from priormotion_rt/models/dspg.py (deterministic: Z0 = mu
// of p(Z | B_prior); log_sigma and the free latent head are not needed) with the runtime's plans
// (frozen/dspg.py): BN-folded branches with fused residual add + ReLU, the SGRU rollout op, the FSD
// as a 2x2 corner conv at 1/4 resolution batched over steps + one fsd_decode over those steps.
#include <ATen/TensorOperators.h>
#include <ATen/ops/cat.h>
#include <ATen/ops/rsub.h>
#include <ATen/ops/upsample_nearest2d.h>
#include <ATen/ops/zeros.h>
#include <c10/util/Exception.h>

#include <algorithm>
#include <cstdlib>
#include <string>
#include <tuple>

#include "engine/cuda_graph.h"
#include "engine/dspg_split.h"
#include "engine/priormotion_parts.h"
#include "ops/fsd_corner_decode/cuda/fsd_corner_decode_pipelined.h"
#include "ops/ops.h"
#include "ops/sgru_step/cuda/sgru_rollout_terms.h"

namespace priormotion::engine::pm_detail {
namespace {
constexpr int64_t kUp = 4;  // the latent grid is 1/4 of the BEV grid
// Hidden maps per batched FSD corner conv (fp16 corners: 4.3 MB a map). CUDA: all 20 steps of a
// batch-1 frame in one call (~86 MB). CPU: one step at a time (one map alive): there one pass
// over 20 steps was slower than 20 one-step passes (2 threads, the kernel bench's fsd_decode case:
// 22.9-24.7 against 21.7-22.9 ms bf16, 29.6-31.7 against 25.3-28.6 fp32, two runs; cpu-2core.md,
// session 9).
// $PRIORMOTION_FSD_CORNER_MAPS (read once, > 0) replaces both, for measurements.
constexpr int64_t kCornerMapsCuda = 20, kCornerMapsCpu = 1;
int64_t corner_maps(bool cuda) {
  static const int64_t fixed = [] {
    const char* v = std::getenv("PRIORMOTION_FSD_CORNER_MAPS");
    return v ? std::max<int64_t>(0, std::atoll(v)) : int64_t{0};
  }();
  return fixed > 0 ? fixed : cuda ? kCornerMapsCuda : kCornerMapsCpu;
}
}

namespace {
// (weight, bias) with zero output channels up to `outs` and zero input channels up to `ins`.
std::pair<at::Tensor, at::Tensor> zero_padded(std::pair<at::Tensor, at::Tensor> wb, int64_t outs,
                                              int64_t ins) {
  const at::Tensor& w = wb.first;
  if (w.size(0) == outs && w.size(1) == ins) return wb;
  at::Tensor pw = at::zeros({outs, ins, w.size(2), w.size(3)}, w.options());
  pw.slice(0, 0, w.size(0)).slice(1, 0, w.size(1)).copy_(w);
  at::Tensor pb = at::zeros({outs}, wb.second.options());
  pb.slice(0, 0, wb.second.size(0)).copy_(wb.second);
  return {pw, pb};
}
}  // namespace

// `padded` >= width: the body carried at that many channels, the extra ones zero (zero weights
// and biases: ReLU(0) and the residual adds keep them exactly zero, and the projection reads them
// with zero weights), for convolution libraries that run some widths much slower than others.
DSpG::Branch DSpG::branch(Weights& w, const std::string& p, int64_t in, int64_t width,
                          int64_t blocks, int64_t out, int64_t padded) {
  auto conv = [this](std::pair<at::Tensor, at::Tensor> wb, int64_t pad) {
    return PackedConv(wb.first, wb.second, {1, 1}, {pad, pad}, t_.dtype, t_.device, t_.tf32);
  };
  Branch b{conv(zero_padded(w.fold(p + ".stem.0", p + ".stem.1", {width, in, 3, 3}), padded, in), 1),
           {}, std::nullopt};
  for (int64_t i = 0; i < blocks; ++i) {
    const std::string q = p + ".blocks." + std::to_string(i);
    b.blocks.emplace_back(
        conv(zero_padded(w.fold(q + ".conv1", q + ".bn1", {width, width, 3, 3}), padded, padded), 1),
        conv(zero_padded(w.fold(q + ".conv2", q + ".bn2", {width, width, 3, 3}), padded, padded), 1));
  }
  if (out != width)
    b.proj = conv(zero_padded(w.fold(p + ".proj", "", {out, width, 1, 1}), out, padded), 0);
  return b;
}

DSpG::DSpG(const PriorMotionConfig& cfg, Weights& w, const Target& t) : cfg_(cfg), t_(t) {
  side_streams_ = t.device.is_cuda() && side_streams_requested();  // on by default (cuda_graph.h)
  const int64_t pc = cfg.prior_channels, dyn = cfg.dynamic_channels, lat = cfg.latent_channels;
  const int64_t hid = cfg.hidden_channels, fc = cfg.feature_channels, fsd = cfg.fsd_channels;
  auto conv = [&t](const at::Tensor& wt, const std::optional<at::Tensor>& bias, int64_t pad) {
    return PackedConv(wt, bias, {1, 1}, {pad, pad}, t.dtype, t.device, t.tf32);
  };
  const std::string p = "dspg.";
  dynamic_ = branch(w, p + "dynamic_branch", pc, dyn, cfg.dynamic_blocks, dyn, dyn);
  // $PRIORMOTION_DSPG_STATIC_PAD=N (read at construction, N >= the static width; a measurement
  // switch): the static body carried at N channels, the extra ones zero. cuDNN runs the design's
  // 96-channel 3x3 convs at 64 x 64 as sm80 kernels at 22-29 us each (H100, session 32), where the
  // dynamic body's 192-channel ones take 14 us for twice the FLOPs.
  // (Only where the static body has its projection: without one it is added to the dynamic
  // output as it is, at the dynamic width.)
  static_width_ = cfg.static_channels;
  if (const char* v = std::getenv("PRIORMOTION_DSPG_STATIC_PAD"); v && cfg.static_channels != dyn)
    static_width_ = std::max<int64_t>(static_width_, std::atoll(v));
  static_ = branch(w, p + "static_branch", pc, cfg.static_channels, cfg.static_blocks, dyn,
                   static_width_);
  // latent_head (no hidden layers): the 1x1 conv's first `latent` rows are mu; log_sigma is unused.
  auto [mw, mb] = w.fold(p + "latent_head.out", "", {2 * lat, dyn, 1, 1});
  mu_ = conv(mw.slice(0, 0, lat), mb.slice(0, 0, lat), 0);
  auto [hw, hb] = w.fold(p + "h0_conv", "", {hid, pc, 3, 3});
  h0_ = conv(hw, hb, 1);
  // SGRU weights over [Z0, h] as stored; the op splits off the Z0 halves itself.
  auto [gw, gb] = w.fold(p + "sgru.gates", "", {2 * hid, lat + hid, 3, 3});
  auto [cw, cb] = w.fold(p + "sgru.candidate", "", {hid, lat + hid, 3, 3});
  gate_w_ = gw.to(t.device, t.dtype).contiguous();
  gate_b_ = gb.to(t.device, t.dtype);
  cand_w_ = cw.to(t.device, t.dtype).contiguous();
  cand_b_ = cb.to(t.device, t.dtype);
#if PRIORMOTION_WITH_CUDA
  sgru_terms_ = t.device.is_cuda() && cuda_built() && !env_is("PRIORMOTION_SGRU_TERMS", "op");
  if (sgru_terms_) {
    // One conv for both z terms: two (PRIORMOTION_SGRU_TERMS=split, session 29's branch) were
    // 11-36 us slower a frame (H100, session 30, 6/6 in-process rounds).
    sgru_z_terms_ = conv(at::cat({gw.slice(1, 0, lat), cw.slice(1, 0, lat)}), at::cat({gb, cb}), 1);
    const auto cl = at::MemoryFormat::ChannelsLast;
    gate_wh_ = gw.slice(1, lat).to(t.device, t.dtype).contiguous(cl);
    cand_wh_ = cw.slice(1, lat).to(t.device, t.dtype).contiguous(cl);
  }
#endif
  // FSD: conv1 over [up4(h_t), Bf] = corner conv of h_t (all 16 phases) + a step-invariant base.
  auto [f1w, f1b] = w.fold(p + "fsd.conv1", "", {fsd, hid + fc, 3, 3});
  // The tap-sum route (9 * fsd channels of a 1x1 conv, fsd_tapsum_decode) on the CPU: the corner
  // conv's 64 -> 512 channels of 2x2 taps at 65 x 65 were ~130 ms of a 2-thread fp32 frame
  // (cpu-2core.md, session 21). On CUDA the corners stay the default: there the corner conv is a
  // tensor-core cuDNN kernel and the tap sums' decode the slower one (95 against 110 us for 20
  // steps, frames 15-25 us slower on an H100: nvidia-h100-80gb-hbm3.md, session 28).
  fsd_tapsum_on_ = env_is("PRIORMOTION_FSD_TAPSUM", "1") ||
                   (!t.device.is_cuda() && !env_is("PRIORMOTION_FSD_TAPSUM", "0"));
  if (fsd_tapsum_on_) fsd_tapsum_ = conv(tapsum_weight(f1w.slice(1, 0, hid)), std::nullopt, 0);
  const at::Tensor corner_w = corner_weight(f1w.slice(1, 0, hid), kUp);
  if (!fsd_tapsum_on_) fsd_corner_ = conv(corner_w, std::nullopt, 1);
  // The fused FSD where its tensor-core kernel applies (fsd_corner_decode's CUDA kernel: Cin 64,
  // C 32, scale 4, 2 outputs; fp16/bf16), only with $PRIORMOTION_FSD_FUSED=1: on an H200 (session
  // 17) it took 134 us over PriorMotion's 20 steps against 88 us for cuDNN's corner conv +
  // fsd_decode (its mma.sync GEMM reads each weight fragment from shared memory for two anchor
  // tiles only; a wgmma version would be the next step). Its corners are float32 sums, never
  // rounded to the engine dtype as the conv's output is, so its frames differ in the last bits.
  const bool half = t.dtype == at::kHalf || t.dtype == at::kBFloat16;
  const bool pipelined = env_is("PRIORMOTION_FSD_PIPELINED", "1");
  if (!fsd_tapsum_on_ && t.device.is_cuda() && half && hid == 64 && fsd == 32 && kUp == 4 &&
      (env_is("PRIORMOTION_FSD_FUSED", "1") || pipelined))
    fsd_corner_w_ = corner_w.to(t.device, t.dtype).contiguous(at::MemoryFormat::ChannelsLast);
  fsd_pipelined_ = pipelined && fsd_corner_w_.defined() && sgru_terms_;
  fsd_base_ = conv(f1w.slice(1, hid), f1b, 1);
  // The bodies' inputs in one CUDA pass (engine/dspg_split.h), 6 us faster a replay than ATen's
  // three launches (H200, session 32: 6 of 6 in-process rounds); $PRIORMOTION_DSPG_SPLIT_ATEN=1
  // keeps those (the tests compare the two).
  split_cuda_ = t.device.is_cuda() && cuda_built() && !env_is("PRIORMOTION_DSPG_SPLIT_ATEN", "1");
  auto [f2w, f2b] = w.fold(p + "fsd.conv2", "", {2, fsd, 1, 1});
  fsd_w2_ = f2w.reshape({2, fsd}).to(t.device, at::kFloat).contiguous();
  fsd_b2_ = f2b.to(t.device, at::kFloat);
  auto [lw, lb] = w.fold(p + "latent_to_feature", "", {fc, lat, 3, 3});
  to_feature_ = conv(lw, lb, 1);
  // Refined heads as MotionNetEngine's: both 3x3 conv1 in one (fc -> 2 fc), block-diagonal 1x1.
  std::vector<at::Tensor> w1, b1, w2, b2;
  const std::vector<std::pair<std::string, int64_t>> heads{
      {"refined_cell_classify", cfg.num_classes}, {"refined_state_classify", cfg.num_states}};
  for (const auto& [name, outs] : heads) {
    auto [a, ab] = w.fold(p + name + ".conv1", p + name + ".bn1", {fc, fc, 3, 3});
    auto [c, cb2] = w.fold(p + name + ".conv2", "", {outs, fc, 1, 1});
    w1.push_back(a);
    b1.push_back(ab);
    w2.push_back(c);
    b2.push_back(cb2);
  }
  head1_ = conv(at::cat(w1), at::cat(b1), 1);
  // On CUDA padded with zero output channels to a multiple of 8, as MotionNetEngine's heads: cuDNN
  // takes 7 channels-last channels through a channel-padding pass and an align-1 GEMM.
  const int64_t outs = cfg.num_classes + cfg.num_states;
  const int64_t rows = t.device.is_cuda() ? (outs + 7) / 8 * 8 : outs;
  at::Tensor wd = at::zeros({rows, 2 * fc, 1, 1}, w2[0].options());
  wd.slice(0, 0, cfg.num_classes).slice(1, 0, fc).copy_(w2[0]);
  wd.slice(0, cfg.num_classes, outs).slice(1, fc).copy_(w2[1]);
  b2.push_back(at::zeros({rows - outs}, b2[0].options()));
  head2_ = conv(wd, at::cat(b2), 0);
}

at::Tensor DSpG::run_body(Branch& b, const at::Tensor& x_in) {
  at::Tensor x = b.stem(x_in, true);
  for (auto& [c1, c2] : b.blocks) x = c2(c1(x, true), true, x);  // relu(x + bn2(conv2(...)))
  return x;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> DSpG::operator()(const at::Tensor& features,
                                                                const RVpEOutput& r) {
  const int64_t hh = features.size(2), ww = features.size(3);
  // With side streams (CUDA): the FSD base (of the features only) from the start, the dynamic body
  // and h0 beside the static body, and the refined heads (of Z0 only) beside the rollout and the
  // FSD decode, a chain of small launches. The same launches either way, so the same bits.
  // The dynamic body is as long as the static one (the frame's own stream): both critical for the
  // graph's priorities (cuda_graph.h); the FSD base and the refined heads are not.
  SideStream base_side(t_.device, side_streams_), body_side(t_.device, side_streams_, /*critical=*/true),
      heads_side(t_.device, side_streams_);
  const at::Tensor base = base_side.run([&] { return fsd_base_(features, false); });  // (B, fsd, H, W)
  // Dynamic/static split; the static projection adds the dynamic output as a fused post-op.
  // On CUDA both products in one pass before the fork (engine/dspg_split.h, ATen's bits), else
  // ATen's broadcasts, each on its branch's stream.
  at::Tensor dyn_in, sta_in;
#if PRIORMOTION_WITH_CUDA
  if (split_cuda_ && dspg_split_cuda_applies(r.prior, r.p_moving))
    std::tie(dyn_in, sta_in) = dspg_split_cuda(r.prior, r.p_moving);
#endif
  const std::vector<at::Tensor> dyn_h0 = body_side.run([&] {
    return std::vector<at::Tensor>{
        run_body(dynamic_, dyn_in.defined() ? dyn_in : r.prior * r.p_moving), h0_(r.prior, false)};
  });
  at::Tensor sta = run_body(static_, sta_in.defined() ? sta_in : r.prior * at::rsub(r.p_moving, 1));
  body_side.join();
  const at::Tensor& dyn = dyn_h0[0];
  at::Tensor split = static_.proj ? (*static_.proj)(sta, false, dyn) : dyn + sta;
  at::Tensor z0 = mu_(split, false);  // (B, latent, h, w): Z0 = mu
  // B' = Bf + up4(latent_to_feature(Z0)), then the refined heads. (In session 32's H100 trace the
  // heads' 3x3 conv was still resident when the rollout's cooperative launch became ready, which
  // waited ~12 us for SMs. Forking the heads after the z terms' conv took 14.6 us off an H200
  // replay, but nothing on top of the graph's priorities (cuda_graph.h), which give the rollout's
  // chain the SMs first; forking them after the rollout gained nothing. So they fork here.)
  const at::Tensor y = heads_side.run([&] {
    at::Tensor up = at::upsample_nearest2d(to_feature_(z0, false), {hh, ww});
    return head2_(head1_(features + up, true), false);  // (B, 7 or 8, H, W) channels-last
  });
  // (B, Tf, hid, h, w) over a (Tf, B, h, w, hid) buffer: each step a dense channels-last map.
  const auto slices = [&](at::Tensor inc) -> std::tuple<at::Tensor, at::Tensor, at::Tensor> {
    heads_side.join();
    return {inc, y.slice(1, 0, cfg_.num_classes),
            y.slice(1, cfg_.num_classes, cfg_.num_classes + cfg_.num_states)};
  };
  at::Tensor hs;
#if PRIORMOTION_WITH_CUDA
  if (sgru_terms_) {  // [gate z | cand z] (B, 3 * hid, h, w) channels-last, read in place
    const at::Tensor zt = sgru_z_terms_(z0, false);
    const int64_t gates = gate_wh_.size(0);
    // (The rollout as k launches with each chunk's FSD on a side stream beside the next chunk's
    // rollout, PRIORMOTION_FSD_OVERLAP=k on session 29's branch, was 41-83 us slower a frame for
    // k = 2 and 4: H100, session 30, 6/6 in-process rounds. The pipelined FSD below runs beside
    // one rollout launch instead, taking only what its resident CTAs leave of the SMs.)
    // The FSD base joins first there: nothing may come between the rollout and its consumer.
    if (fsd_pipelined_) base_side.join();
    StepProgress progress;
    hs = sgru_cuda::sgru_rollout_from_terms_cuda(dyn_h0[1], zt.slice(1, 0, gates), zt.slice(1, gates),
                                                 gate_wh_, cand_wh_, cfg_.out_seq_len,
                                                 cfg_.sgru_candidate, fsd_pipelined_ ? &progress : nullptr);
    if (fsd_pipelined_)
      return slices(fsd_cuda::fsd_corner_decode_pipelined(hs, fsd_corner_w_, base, fsd_w2_, fsd_b2_, kUp,
                                                          progress));
  }
#endif
  if (!hs.defined())
    hs = ops::sgru_rollout(z0, dyn_h0[1], gate_w_, gate_b_, cand_w_, cand_b_, cfg_.out_seq_len,
                           cfg_.sgru_candidate);
  base_side.join();
  if (fsd_corner_w_.defined())  // one launch, the rollout buffer read in place
    return slices(ops::fsd_corner_decode(hs, fsd_corner_w_, base, fsd_w2_, fsd_b2_, kUp));
  return slices(fsd(hs, base));
}

// The FSD's increments (B, n, 2, H, W) of hidden maps hs (B, n, hid, h, w) over a (n, B, h, w, hid)
// buffer. The corner conv (or the tap-sum 1x1) of many steps in one library call (step by step it
// was 20 convs of a 64 x 64 map each, too small to fill a GPU): the buffer viewed as
// (n * B, hid, h, w) channels-last (no copy), whole steps per call, at most corner_maps() maps
// alive at once; then one decode over those steps' maps, viewed (B, steps, ...) in place: on CUDA
// one launch (it was one per step, then a stack), and its output is (B, steps, 2, H, W) already.
at::Tensor DSpG::fsd(const at::Tensor& hs, const at::Tensor& base) {
  const int64_t bsz = hs.size(0), steps = hs.size(1);
  const at::Tensor maps = hs.transpose(0, 1).flatten(0, 1);
  const int64_t per_call = std::max<int64_t>(1, corner_maps(hs.is_cuda()) / bsz);
  std::vector<at::Tensor> chunks;
  for (int64_t t0 = 0; t0 < steps; t0 += per_call) {
    const int64_t n = std::min(per_call, steps - t0);
    const at::Tensor step_maps = maps.narrow(0, t0 * bsz, n * bsz);
    const auto by_sample = [&](const at::Tensor& x) {  // (n * B, ...) -> (B, n, ...), no copy
      return x.view({n, bsz, x.size(1), x.size(2), x.size(3)}).transpose(0, 1);
    };
    chunks.push_back(
        fsd_tapsum_on_
            ? ops::fsd_tapsum_decode(by_sample(fsd_tapsum_(step_maps, false)), base, fsd_w2_, fsd_b2_, kUp)
            : ops::fsd_decode(by_sample(fsd_corner_(step_maps, false)), base, fsd_w2_, fsd_b2_, kUp));
  }
  return chunks.size() == 1 ? chunks[0] : at::cat(chunks, 1);  // (B, n, 2, H, W)
}

std::vector<std::string> DSpG::describe() const {
  std::vector<std::string> r{
      "DSpG branches, latent mu, h0, latent_to_feature, refined heads (32->64 3x3 + "
      "block-diagonal 64->7 1x1): " + head1_.describe(),
      std::string(sgru_terms_ ? "DSpG rollout: sgru_rollout from the engine's terms (both Z0 "
                                "halves as one prepacked conv to 3 * hid channels, bias fused, "
                                "read in place; $PRIORMOTION_SGRU_TERMS=op: the op's own)"
                              : "DSpG rollout: priormotion::sgru_rollout (Z0 halves once)") +
      "; CUDA fp16/bf16 at hid 64: all steps in one persistent kernel unless "
      "$PRIORMOTION_SGRU_FUSED=0; FSD: " +
      std::string(fsd_tapsum_on_
                      ? "1x1 conv of h_t to the 9 tap-sum maps at 1/4 resolution (CUDA: up to 20 "
                        "maps per call; CPU: per step) + priormotion::fsd_tapsum_decode over those "
                        "steps in one pass (the phase's signed sum of 1-9 values + base + ReLU + "
                        "1x1)"
                  : fsd_pipelined_
                      ? "fsd_corner_decode's kernel pipelined beside the rollout (each step's "
                        "blocks start once the rollout has finished it; programmatic dependent "
                        "launch; $PRIORMOTION_FSD_PIPELINED=1)"
                  : fsd_corner_w_.defined()
                      ? "priormotion::fsd_corner_decode over all steps (the 2x2 corner conv of h_t "
                        "as one tensor-core GEMM with fsd_decode as its epilogue; no corners in "
                        "memory; $PRIORMOTION_FSD_FUSED=1)"
                      : "2x2 corner conv of h_t at 1/4 resolution (CUDA: up to 20 maps per call; "
                        "CPU: per step) + priormotion::fsd_decode over those steps in one pass "
                        "(phase pick + base + ReLU + 1x1)")};
  if (!dynamic_.blocks.empty())
    r.push_back("DSpG bodies' 3x3 convs (the dynamic body's, as the static body, h0 and the SGRU z "
                "terms): " + dynamic_.blocks[0].first.describe());
  if (split_cuda_)
    r.push_back("DSpG split: prior * P and prior * (1 - P) in one CUDA pass (engine/dspg_split.h)");
  if (static_width_ != cfg_.static_channels)
    r.push_back("DSpG static body carried at " + std::to_string(static_width_) + " channels (" +
                std::to_string(cfg_.static_channels) + " of the checkpoint, the rest zero)");
  if (side_streams_)
    r.push_back("DSpG side streams: the FSD base from the start, the dynamic body and h0 beside "
                "the static body, the refined heads beside the rollout and the FSD decode");
  return r;
}

}  // namespace priormotion::engine::pm_detail
