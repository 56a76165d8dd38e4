// SPDX-License-Identifier: Apache-2.0
// The public C++ API of the priormotion ops, for libtorch hosts. Each call goes through the
// dispatcher (torch::Dispatcher), so CPU and CUDA inputs reach their kernels, and the same ops are
// reachable from Python as torch.ops.priormotion.<name>.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/ArrayRef.h>
#include <c10/util/string_view.h>

#include <optional>
#include <tuple>

namespace priormotion::ops {

// points: T tensors (N_t, >=3) float32 (x, y, z, extra columns ignored), or one (N, >=3) tensor with
//   sweep_index (N,) int32/int64 giving each point's sweep in [0, num_sweeps);
// transforms: optional (num_sweeps, 4, 4) float64, each sweep's pose into the current frame, applied
//   in float64 and rounded to float32 before binning;
// voxel_size (3,) metres; extents (6,) = x_min, x_max, y_min, y_max, z_min, z_max (strict crop);
// dtype: uint8, bool, float32, float16 or bfloat16; layout: "bev" -> (T, X, Y, Z) (MotionNet's
//   layout), "frames" -> (T, Z, X, Y) (what the 2D convolutions read).
// Returns the dense occupancy; NaN/Inf points and points outside the crop are dropped.
at::Tensor voxel_scatter(at::TensorList points, const std::optional<at::Tensor>& sweep_index,
                         int64_t num_sweeps, const std::optional<at::Tensor>& transforms,
                         at::ArrayRef<double> voxel_size, at::ArrayRef<double> extents,
                         at::ScalarType dtype, c10::string_view layout);

// The sparse twin of voxel_scatter, with the same arguments except dtype (int32 or int64): for each
// point, in order (the list's tensors concatenated, or the indexed form's rows), the flat offset of
// the cell it marks in voxel_scatter's C-contiguous grid of the same arguments, or -1 where
// voxel_scatter drops it. Returns (N,) of dtype; int32 is refused when offsets could exceed it.
at::Tensor voxel_cells(at::TensorList points, const std::optional<at::Tensor>& sweep_index,
                       int64_t num_sweeps, const std::optional<at::Tensor>& transforms,
                       at::ArrayRef<double> voxel_size, at::ArrayRef<double> extents,
                       at::ScalarType dtype, c10::string_view layout);

// increments (B, T, 2, H, W) float32/float16/bfloat16: per-step motion; class_logits (B, C, H, W);
// state_logits (B, 2, H, W). Returns (displacement (B, T, 2, H, W) float32: the cumulative sum
// (accumulated in float64) zeroed where the cell is not kept, keep_mask (B, H, W) bool: state argmax
// is moving, class argmax is not background, and |cumulative step T| > threshold).
std::tuple<at::Tensor, at::Tensor> motion_postprocess(const at::Tensor& increments,
                                                      const at::Tensor& class_logits,
                                                      const at::Tensor& state_logits,
                                                      double threshold);

// A frame's five float32 outputs from the heads in any float dtype (motion_postprocess's input
// forms): (increments (B, T, 2, H, W), class_logits (B, C, H, W), state_logits (B, 2, H, W)) as
// fresh contiguous float32 copies, then motion_postprocess(increments, class_logits, state_logits,
// threshold) of the inputs as given, in motion_heads' output order. CUDA: one pass, which can write
// a captured graph's fresh outputs (ops/motion_heads/motion_heads_graph.h).
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> motion_outputs(
    const at::Tensor& increments, const at::Tensor& class_logits, const at::Tensor& state_logits,
    double threshold);

// Windowed attention read straight from the feature map (softmax accumulated in float32; inputs and
// output share a dtype: float32, bfloat16 or float16). Semantics: priormotion_rt/models/attention.py.
// TSA: qkv (N, T, 3*C), last axis [q | k | v], C = heads * d -> (N, T, C).
at::Tensor window_attention_tsa(const at::Tensor& qkv, int64_t heads);
// SSA: qkv (B, H, W, 3*C) channels-last, w x w windows, cyclic shift 0 <= shift < w with the region
// mask of shifted windows, rel_bias_table ((2w-1)^2, heads) -> (B, H, W, C).
at::Tensor window_attention_ssa(const at::Tensor& qkv, int64_t heads, int64_t window, int64_t shift,
                                const at::Tensor& rel_bias_table);
// PCA: q (B, Nq, C), k, v (B, Nk, C), key_valid (B, Nk) bool -> (B, Nq, C); zeros for a sample
// without a valid key.
at::Tensor window_attention_pca(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                int64_t heads, const at::Tensor& key_valid);

// One SGRU step with the step-invariant Z0 terms precomputed. h (B, hid, H, W) float32/bfloat16/
// float16; gate_z (B, 2*hid, H, W) = conv3x3(Z0, gates.weight[:, :latent]) + gates.bias; cand_z
// (B, hid, H, W) likewise for the candidate conv; gate_weight (2*hid, hid, 3, 3), cand_weight
// (hid, hid, 3, 3) = the h halves (padding 1); candidate "tanh" or "relu".
// Returns h_next (B, hid, H, W) in h's dtype and memory format.
at::Tensor sgru_step(const at::Tensor& h, const at::Tensor& gate_z, const at::Tensor& cand_z,
                     const at::Tensor& gate_weight, const at::Tensor& cand_weight,
                     c10::string_view candidate);

// The whole rollout (dspg.SGRU.forward): z (B, latent, H, W), h0 (B, hid, H, W); the full conv
// weights over [Z0, h] (Z0 channels first) and optional biases. Returns (B, steps, hid, H, W), a
// permuted (steps, B, H, W, hid) buffer: each [:, t] is a dense channels-last map.
at::Tensor sgru_rollout(const at::Tensor& z, const at::Tensor& h0, const at::Tensor& gate_weight,
                        const std::optional<at::Tensor>& gate_bias, const at::Tensor& cand_weight,
                        const std::optional<at::Tensor>& cand_bias, int64_t steps,
                        c10::string_view candidate);

// The STPN decoder's input: cat((nearest-upsample(low, scale), max over skip_frames of skip), 1).
// low (B, C_low, h, w); skip (B*skip_frames, C_skip, h*scale, w*scale), frames of one sample
// consecutive; float32/bfloat16/float16. Returns (B, C_low + C_skip, h*scale, w*scale) dense
// channels-last in the input dtype; the max propagates NaN (torch.amax).
at::Tensor upsample_concat(const at::Tensor& low, const at::Tensor& skip, int64_t scale,
                           int64_t skip_frames);

// The tail of one FSD step at low resolution. corners (B, s*s*C, h+1, w+1): the 2x2 "corner"
// convolution (padding 1) of the low-resolution map, phase blocks ordered (qy, qx, c); base
// (B, C, h*s, w*s); weight (K, C), bias (K,) the 1x1 output convolution (float32 or the input
// dtype). Output pixel (Y, X) reads phase ((Y+1) % s, (X+1) % s) at corner ((Y+1) / s, (X+1) / s):
// out = bias + weight @ relu(corner block + base), (B, K, h*s, w*s) contiguous, input dtype.
at::Tensor fsd_decode(const at::Tensor& corners, const at::Tensor& base, const at::Tensor& weight,
                      const at::Tensor& bias, int64_t scale);

// fsd_decode of the corners conv2d(hidden, corner_weight, padding 1) without materialising them:
// hidden (B, Cin, h, w) or (B, T, Cin, h, w) (any order of the two leading dims; each map
// channels-last dense is read in place), corner_weight (s*s*C, Cin, 2, 2) (fsd_corner_weight), the
// rest as fsd_decode. The corners are float32 sums, not rounded to the input dtype; output
// (B, [T,] K, h*s, w*s) contiguous, input dtype.
at::Tensor fsd_corner_decode(const at::Tensor& hidden, const at::Tensor& corner_weight,
                             const at::Tensor& base, const at::Tensor& weight,
                             const at::Tensor& bias, int64_t scale);

// The tail of FSD steps from the 9 tap-sum maps of the low-resolution state: sums (B, 9*C, h, w)
// or (B, T, 9*C, h, w) = conv2d(hidden, fsd_tapsum_weight(w3)) (blocks (ty, tx, c), types all /
// before / after; float32 or base's dtype; each map channels-last dense is read in place); base,
// weight, bias as fsd_decode. Output pixel (Y, X) of phase (qy, qx) = (Y % s, X % s) is the
// conv3x3 of the upsampled map as a signed sum of 1, 3 or 9 sums values (the rule in
// priormotion_rt/ops/fsd_tapsum_decode.py), then + base, ReLU, the 1x1: (B, [T,] K, h*s, w*s)
// contiguous, base's dtype.
at::Tensor fsd_tapsum_decode(const at::Tensor& sums, const at::Tensor& base, const at::Tensor& weight,
                             const at::Tensor& bias, int64_t scale);

// MotionNet's first 3x3 convolution (padding 1) read straight from the binary occupancy grid.
// bev (B, T, H, W, Z) bool/uint8, nonzero = occupied, Z <= 16; weight (Cout, Z, 3, 3) float32;
// bias (Cout,) float32 or none; relu fused. Returns (B*T, Cout, H, W) channels-last in dtype
// (float32/bfloat16/float16) = act(conv2d(frames of (bev != 0), weight, bias, padding=1)).
at::Tensor occupancy_conv(const at::Tensor& bev, const at::Tensor& weight,
                          const std::optional<at::Tensor>& bias, bool relu, at::ScalarType dtype);

// MotionNet's heads and post-processing: y = conv1x1(relu(conv3x3(features, w1, b1)), w2, b2) in
// the features' dtype (weights rounded to it), channels [0, C) class logits, [C, C + 2T) the
// increments (T steps x 2), the last 2 state logits, widened to float32; then motion_postprocess.
// Returns (increments (B, T, 2, H, W), class_logits (B, C, H, W), state_logits (B, 2, H, W),
// displacement (B, T, 2, H, W), keep_mask (B, H, W)), contiguous. CUDA fp16/bf16 with F = 32,
// M = 96, C + 2T + 2 <= 48: one fused kernel.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> motion_heads(
    const at::Tensor& features, const at::Tensor& w1, const std::optional<at::Tensor>& b1,
    const at::Tensor& w2, const std::optional<at::Tensor>& b2, int64_t num_classes,
    double threshold);

// MotionNet's first two 3x3 convolutions (padding 1, ReLU after each): relu(conv2d(x1, w2, b2))
// with x1 = occupancy_conv(bev, w1, b1, relu=true, dtype) (rounded to dtype), w2 (C2, C1, 3, 3)
// and b2 (C2,) float32 rounded to dtype for the second convolution (its sums in fp32). Returns
// (B*T, C2, H, W) channels-last in dtype. CUDA fp16/bf16 with C1 = C2 = 32: one fused kernel.
at::Tensor occupancy_stem(const at::Tensor& bev, const at::Tensor& w1,
                          const std::optional<at::Tensor>& b1, const at::Tensor& w2,
                          const std::optional<at::Tensor>& b2, at::ScalarType dtype);

// The full-resolution output of "conv3x3 after nearest x s" from its 2x2 corner convolution:
// corners (B, s*s*C, h+1, w+1), phase blocks ordered (qy, qx, c) -> (B, C, h*s, w*s) channels-last,
// pixel (Y, X) = block ((Y+1) % s, (X+1) % s) of corner ((Y+1) / s, (X+1) / s). A pure copy.
at::Tensor phase_shuffle(const at::Tensor& corners, int64_t scale);

// LayerNorm over the last dimension: x (..., C) float32/bfloat16/float16, weight and bias (C,)
// float32 or x's dtype -> (x - mean) / sqrt(var + eps) * weight + bias (biased variance),
// computed in float32 and rounded once to x's dtype; contiguous, x's shape.
at::Tensor layer_norm_rows(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
                           double eps);

// act(conv2d(x, weight, padding 1) + bias + add): x (B, C_in, H, W) float32/bfloat16/float16,
// weight (C_out, C_in, 3, 3) in x's dtype, bias (C_out,) any float dtype or none, add (B, C_out, H,
// W) in x's dtype or none; float32 sums, the epilogue in float32 (ReLU keeps NaN), one rounding to
// x's dtype -> (B, C_out, H, W) channels-last.
at::Tensor conv3x3_fused(const at::Tensor& x, const at::Tensor& weight,
                         const std::optional<at::Tensor>& bias, const std::optional<at::Tensor>& add,
                         bool relu);

// conv3x3_fused's function computed on the CPU by Winograd F(4x4, 3x3) in float32 (half types
// widened exactly, the result rounded once), the direct composite where the CPU's vector kernels
// do not take the channel counts or an inf/NaN reached a transform, and on CUDA; weight_t =
// conv3x3_winograd_weight(weight) skips the per-call weight transform.
at::Tensor conv3x3_winograd(const at::Tensor& x, const at::Tensor& weight,
                            const std::optional<at::Tensor>& bias,
                            const std::optional<at::Tensor>& add, bool relu,
                            const std::optional<at::Tensor>& weight_t);
// weight (C_out, C_in, 3, 3) float -> (36, C_in, C_out) float32: G w G^T of each filter in float64,
// rounded once (the F(4x4, 3x3) matrices of common/winograd_f32.h); refuses inf/NaN weights.
at::Tensor conv3x3_winograd_weight(const at::Tensor& weight);

// The k largest values of each row of x (B, N) float32 in descending order, ties by the lower
// index first (the first k of a stable sort of -x; NaN last, -0.0 == +0.0) -> (values (B, k)
// float32, indices (B, k) int64).
std::tuple<at::Tensor, at::Tensor> stable_topk(const at::Tensor& x, int64_t k);

// The tail of a pre-norm transformer block: y = x + linear(attn, proj), out = y +
// linear(GELU(linear(LayerNorm(y), fc1)), fc2), each step rounded to x's dtype (the LayerNorm in
// float32, rounded once; exact GELU). x, attn (N, C); proj_weight (C, C), fc1_weight (H, C),
// fc2_weight (C, H), biases and the LayerNorm's weight and bias 1-D; all in x's dtype -> (N, C).
at::Tensor attention_mlp(const at::Tensor& x, const at::Tensor& attn, const at::Tensor& proj_weight,
                         const at::Tensor& proj_bias, const at::Tensor& norm_weight,
                         const at::Tensor& norm_bias, const at::Tensor& fc1_weight,
                         const at::Tensor& fc1_bias, const at::Tensor& fc2_weight,
                         const at::Tensor& fc2_bias, double eps);

// One nn.LSTM layer (gates i, f, g, o; zero initial state) over T steps, float32: x (N, T, I),
// w_ih (4H, I), w_hh (4H, H), b_ih and b_hh (4H,) -> the last (h, c), each (N, H).
std::tuple<at::Tensor, at::Tensor> lstm_final_state(const at::Tensor& x, const at::Tensor& w_ih,
                                                    const at::Tensor& w_hh, const at::Tensor& b_ih,
                                                    const at::Tensor& b_hh);

}  // namespace priormotion::ops
