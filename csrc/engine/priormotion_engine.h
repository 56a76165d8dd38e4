// SPDX-License-Identifier: Apache-2.0
// The C++ engine's PriorMotion (priormotion_rt/models/priormotion.py, deterministic inference:
// samples = 0, use_prior = true, so Z0 is the prior mean and nothing is drawn at random), built
// from a PriorMotion checkpoint with no Python, on the CPU (oneDNN) or a CUDA device (cuDNN,
// cuBLAS and our kernels; the whole frame can be captured in one CUDA graph).
//
//   bev (B, 5, H, W, 13) -> stage 1: MotionNetEngine::run_with_features (Bf, increments, C0, S0)
//     -> RVpE (local 3-D/2-D conv branches, TSA + 2 Swin blocks, instance peaks + LSTM, PCA,
//        integration) -> B_prior (B, 128, H/4, W/4)
//     -> DSpG (dynamic/static branches -> mu = Z0, h0 conv, SGRU rollout, FSD per step,
//        refined heads) -> increments (B, 20, 2, H, W), class logits (B, 5, H, W), state logits
//   run(bev)       -> (increments, class logits, state logits) in the engine's dtype.
//   run_frame(bev) -> Frame (float32, motion_postprocess'ed like MotionNetEngine::run_frame); on
//                  CUDA with options.cuda_graph one captured graph per input shape/dtype, replayed
//                  on the caller's stream (`stream`, else the current one); cuDNN algorithms are
//                  benchmarked during the graph's warm-up (before the capture), as the Python
//                  runtime's captured frames do.
//   run_points(samples) raw points (B samples of 5 sweeps) -> Frame, as MotionNetEngine's.
// No host synchronisation anywhere in a CUDA frame: no .item(), no data-dependent shapes (instance
// selection is a fixed-size sort + gather), no per-frame CPU tensors (every constant is on the
// device from the constructor). H and W must be multiples of lcm(16, 4 * ssa_window) (32).
// Precision: EngineOptions (fp32, tf32 on CUDA, fp16, bf16) for convolutions, linears and
// attention; the small instance path (softmaxes, peak score, selection, LSTM) runs in float32.
// On CUDA float32, cuBLAS TF32 is set to options.tf32 for the duration of each call (a process-
// wide flag of ATen's, restored afterwards): the precision is the engine's, not the caller's.
// Thread-safety as MotionNetEngine: every entry holds the engine's mutex.
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/core/Dict.h>
#include <ATen/core/ivalue.h>
#include <c10/core/Stream.h>

#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <tuple>
#include <vector>

#include "engine/cuda_graph.h"
#include "engine/motionnet_engine.h"
#include "engine/state_dict.h"

namespace priormotion::engine {

// priormotion_rt.models.priormotion.PriorMotionConfig: every size of the model. Defaults are the
// Python ones; from_dict takes the dict to_dict() wrote (what save_priormotion stores).
struct PriorMotionConfig {
  int64_t out_seq_len = 20, num_classes = 5, num_states = 2, height_feat_size = 13,
          feature_channels = 32;
  double cell_size = 0.25, position_scale = 32.0;
  // RVpE
  int64_t pattern_channels = 64;
  std::vector<int64_t> local_motion_channels{8, 16};
  int64_t local_class_state_channels = 32, tsa_heads = 4, tsa_mlp_hidden = 128, ssa_heads = 4,
          ssa_window = 8, ssa_mlp_hidden = 256, num_instances = 64, instance_block = 2,
          instance_hidden = 64;
  double instance_threshold = 0.05;
  int64_t pca_heads = 4, prior_channels = 128;
  // DSpG
  int64_t dynamic_channels = 192, dynamic_blocks = 3, static_channels = 96, static_blocks = 2,
          latent_channels = 32;
  double log_sigma_clamp = 5.0;
  std::vector<int64_t> free_head_channels{128, 128};
  int64_t hidden_channels = 64;
  std::string sgru_candidate = "tanh";
  int64_t fsd_channels = 32;
  bool train_sample_latent = true;

  // Unknown keys and mistyped values are errors naming the key (and `source`); missing keys take
  // the defaults (as PriorMotionConfig.from_dict). Validates like PriorMotionConfig.validate, plus
  // what this engine needs: stage-1 sizes fixed by MotionNetEngine (20 steps, 5 classes, 2 states,
  // 13 height bins, 32 channels).
  static PriorMotionConfig from_dict(const c10::impl::GenericDict& d,
                                     const std::string& source = "config");
  void validate(const std::string& source = "config") const;
  int64_t grid_multiple() const;  // lcm(16, 4 * ssa_window)
};

namespace pm_detail {
class RVpE;
class DSpG;
}  // namespace pm_detail

// "priormotion" for a file ckpt.save_priormotion wrote (format "priormotion-rt", kind priormotion),
// "motionnet" for any other dict (an official MotionNet training dict or a state dict: the
// MotionNet engine checks it); errors name the file when it is not a readable torch.save dict.
std::string checkpoint_kind(const std::string& path);

class PriorMotionEngine {
 public:
  // The whole PriorMotion state dict (stage-1 keys stpn.*, cell_classify.*, motion_pred.*,
  // state_classify.* as in a MotionNet checkpoint, plus rvpe.* and dspg.*), strictly checked:
  // missing keys, wrong shapes, keys this model does not have and non-finite values are errors.
  PriorMotionEngine(const PriorMotionConfig& config, const StateDict& sd, EngineOptions options);
  ~PriorMotionEngine();
  // The file ckpt.save_priormotion writes: a torch.save'd dict {"format": "priormotion-rt",
  // "version": 1, "kind": "priormotion", "config": {...}, "model_state_dict": {...}, extras}.
  // Other files (MotionNet checkpoints, other versions or kinds) are refused naming the file.
  static std::unique_ptr<PriorMotionEngine> from_file(const std::string& path,
                                                      EngineOptions options);

  std::tuple<at::Tensor, at::Tensor, at::Tensor> run(const at::Tensor& bev);
  // copy_outputs=false returns the graph's own buffers on CUDA: valid until the next run_frame.
  Frame run_frame(const at::Tensor& bev, std::optional<c10::Stream> stream = {},
                  bool copy_outputs = true);
  // Raw points, as MotionNetEngine::voxelize / run_points (engine/point_staging.h).
  at::Tensor voxelize(const std::vector<Sweeps>& samples,
                      const std::optional<at::Tensor>& transforms = std::nullopt,
                      std::optional<c10::Stream> stream = {});
  Frame run_points(const std::vector<Sweeps>& samples,
                   const std::optional<at::Tensor>& transforms = std::nullopt,
                   std::optional<c10::Stream> stream = {}, bool copy_outputs = true);
  std::vector<std::string> report();

  const PriorMotionConfig& config() const { return cfg_; }
  at::ScalarType dtype() const { return opt_.dtype; }
  c10::Device device() const { return opt_.device; }
  const EngineOptions& options() const { return opt_; }

 private:
  std::tuple<at::Tensor, at::Tensor, at::Tensor> run_locked(const at::Tensor& bev);
  Frame frame_locked(const at::Tensor& bev);
  // run_frame / run_points after the lock: checks, guards, FrameRunner::run.
  Frame run_frame_locked(const at::Tensor& bev, std::optional<c10::Stream> stream, bool copy_outputs);
  void check_bev(const at::Tensor& bev) const;

  PriorMotionConfig cfg_;
  EngineOptions opt_;
  std::unique_ptr<MotionNetEngine> stage1_;
  std::unique_ptr<pm_detail::RVpE> rvpe_;
  std::unique_ptr<pm_detail::DSpG> dspg_;
  FrameRunner frames_;
  std::mutex mutex_;
};

}  // namespace priormotion::engine
