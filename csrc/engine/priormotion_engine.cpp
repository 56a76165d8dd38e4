// SPDX-License-Identifier: Apache-2.0
// PriorMotionEngine: checkpoint reading, config parsing, the frame (stage 1 -> RVpE -> DSpG ->
// post-processing) and its CUDA-graph capture. The stages are priormotion_rvpe.cpp and
// priormotion_dspg.cpp.
#include "engine/priormotion_engine.h"

#include <ATen/Context.h>
#include <ATen/ops/isfinite.h>
#include <c10/util/Exception.h>
#include <torch/csrc/jit/serialization/pickle.h>

#include <fstream>
#include <functional>
#include <iterator>
#include <numeric>
#include <sstream>

#include "engine/priormotion_parts.h"
#include "ops/ops.h"

namespace priormotion::engine {
namespace {

constexpr const char* kFormat = "priormotion-rt";  // checkpoint.FORMAT_NAME
constexpr int64_t kVersion = 1;                    // checkpoint.FORMAT_VERSION
const std::vector<std::string> kStage1{"stpn.", "cell_classify.", "motion_pred.", "state_classify."};

bool starts_with(const std::string& s, const std::string& p) { return s.rfind(p, 0) == 0; }

std::string join(const std::vector<std::string>& v, const char* sep = ", ") {
  std::string r;
  for (size_t i = 0; i < v.size(); ++i) r += (i ? sep : "") + v[i];
  return r;
}

std::optional<c10::IValue> get(const c10::impl::GenericDict& d, const std::string& key) {
  auto it = d.find(c10::IValue(key));
  if (it == d.end()) return std::nullopt;
  return it->value();
}

// The unpickled top-level object of a torch.save'd zip file; errors name the file.
c10::IValue read_pickle(const std::string& path) { return read_torch_save(path); }

// cuBLAS TF32 is a process-wide flag of ATen's: on CUDA the engine's own precision holds for its
// float32 matmuls (the linears of an fp32/tf32 engine, the float32 LSTM of every engine): TF32
// exactly for precision tf32. The caller's setting comes back afterwards.
class CublasTf32Guard {
 public:
  explicit CublasTf32Guard(const EngineOptions& o) : active_(o.device.is_cuda()) {
    if (!active_) return;
    old_ = at::globalContext().allowTF32CuBLAS();
    at::globalContext().setAllowTF32CuBLAS(o.tf32);
  }
  ~CublasTf32Guard() {
    if (active_) at::globalContext().setAllowTF32CuBLAS(old_);
  }

 private:
  bool active_, old_ = false;
};


}  // namespace

// ---------------------------------------------------------------------------------------------
// Config

PriorMotionConfig PriorMotionConfig::from_dict(const c10::impl::GenericDict& d,
                                               const std::string& src) {
  PriorMotionConfig c;
  std::map<std::string, std::function<void(const c10::IValue&)>> set;
  auto bad = [&src](const std::string& k, const char* want, const c10::IValue& v) {
    TORCH_CHECK(false, src, ": config key '", k, "' must be ", want, ", got ", v.tagKind());
  };
  auto ints = [&](const char* k, int64_t& f) {
    set[k] = [&f, k, bad](const c10::IValue& v) { v.isInt() ? void(f = v.toInt()) : bad(k, "an int", v); };
  };
  auto num = [&](const char* k, double& f) {
    set[k] = [&f, k, bad](const c10::IValue& v) {
      if (v.isDouble()) f = v.toDouble();
      else if (v.isInt()) f = static_cast<double>(v.toInt());
      else bad(k, "a number", v);
    };
  };
  auto list = [&](const char* k, std::vector<int64_t>& f) {
    set[k] = [&f, k, bad](const c10::IValue& v) {
      if (!v.isList()) return bad(k, "a list of ints", v);
      f.clear();
      for (const c10::IValue& e : v.toListRef()) {
        if (!e.isInt()) return bad(k, "a list of ints", e);
        f.push_back(e.toInt());
      }
    };
  };
  ints("out_seq_len", c.out_seq_len);
  ints("num_classes", c.num_classes);
  ints("num_states", c.num_states);
  ints("height_feat_size", c.height_feat_size);
  ints("feature_channels", c.feature_channels);
  num("cell_size", c.cell_size);
  num("position_scale", c.position_scale);
  ints("pattern_channels", c.pattern_channels);
  list("local_motion_channels", c.local_motion_channels);
  ints("local_class_state_channels", c.local_class_state_channels);
  ints("tsa_heads", c.tsa_heads);
  ints("tsa_mlp_hidden", c.tsa_mlp_hidden);
  ints("ssa_heads", c.ssa_heads);
  ints("ssa_window", c.ssa_window);
  ints("ssa_mlp_hidden", c.ssa_mlp_hidden);
  ints("num_instances", c.num_instances);
  ints("instance_block", c.instance_block);
  ints("instance_hidden", c.instance_hidden);
  num("instance_threshold", c.instance_threshold);
  ints("pca_heads", c.pca_heads);
  ints("prior_channels", c.prior_channels);
  ints("dynamic_channels", c.dynamic_channels);
  ints("dynamic_blocks", c.dynamic_blocks);
  ints("static_channels", c.static_channels);
  ints("static_blocks", c.static_blocks);
  ints("latent_channels", c.latent_channels);
  num("log_sigma_clamp", c.log_sigma_clamp);
  list("free_head_channels", c.free_head_channels);
  ints("hidden_channels", c.hidden_channels);
  set["sgru_candidate"] = [&c, bad](const c10::IValue& v) {
    v.isString() ? void(c.sgru_candidate = v.toStringRef()) : bad("sgru_candidate", "a str", v);
  };
  ints("fsd_channels", c.fsd_channels);
  set["train_sample_latent"] = [&c, bad](const c10::IValue& v) {
    v.isBool() ? void(c.train_sample_latent = v.toBool()) : bad("train_sample_latent", "a bool", v);
  };
  std::vector<std::string> unknown, known;
  for (const auto& kv : set) known.push_back(kv.first);
  for (const auto& kv : d) {
    TORCH_CHECK(kv.key().isString(), src, ": config keys must be strings, got ", kv.key().tagKind());
    auto it = set.find(kv.key().toStringRef());
    if (it == set.end()) unknown.push_back(kv.key().toStringRef());
    else it->second(kv.value());
  }
  TORCH_CHECK(unknown.empty(), src, ": unknown PriorMotion config keys: ", join(unknown),
              " (known keys: ", join(known), ")");
  c.validate(src);
  return c;
}

void PriorMotionConfig::validate(const std::string& src) const {
  std::vector<std::string> p;
  auto pos = [&p](const char* k, int64_t v) {
    if (v <= 0) p.push_back(std::string(k) + " must be a positive int, got " + std::to_string(v));
  };
  for (auto [k, v] : std::vector<std::pair<const char*, int64_t>>{
           {"pattern_channels", pattern_channels}, {"local_class_state_channels", local_class_state_channels},
           {"tsa_heads", tsa_heads}, {"tsa_mlp_hidden", tsa_mlp_hidden}, {"ssa_heads", ssa_heads},
           {"ssa_window", ssa_window}, {"ssa_mlp_hidden", ssa_mlp_hidden},
           {"num_instances", num_instances}, {"instance_block", instance_block},
           {"instance_hidden", instance_hidden}, {"pca_heads", pca_heads},
           {"prior_channels", prior_channels}, {"dynamic_channels", dynamic_channels},
           {"dynamic_blocks", dynamic_blocks}, {"static_channels", static_channels},
           {"static_blocks", static_blocks}, {"latent_channels", latent_channels},
           {"hidden_channels", hidden_channels}, {"fsd_channels", fsd_channels}})
    pos(k, v);
  // Stage 1 is MotionNetEngine, whose sizes are MotionNet's.
  for (auto [k, v, want] : std::vector<std::tuple<const char*, int64_t, int64_t>>{
           {"out_seq_len", out_seq_len, 20}, {"num_classes", num_classes, 5},
           {"num_states", num_states, 2}, {"height_feat_size", height_feat_size, 13},
           {"feature_channels", feature_channels, 32}})
    if (v != want)
      p.push_back(std::string(k) + " must be " + std::to_string(want) + " (stage 1 is MotionNet), got " +
                  std::to_string(v));
  if (local_motion_channels.size() != 2 ||
      std::any_of(local_motion_channels.begin(), local_motion_channels.end(), [](int64_t v) { return v <= 0; }))
    p.push_back("local_motion_channels needs 2 positive widths");
  for (auto [k, h] : std::vector<std::pair<const char*, int64_t>>{
           {"tsa_heads", tsa_heads}, {"ssa_heads", ssa_heads}, {"pca_heads", pca_heads}})
    if (h > 0 && pattern_channels % h)
      p.push_back("pattern_channels " + std::to_string(pattern_channels) + " is not divisible by " + k +
                  " " + std::to_string(h));
  if (sgru_candidate != "tanh" && sgru_candidate != "relu")
    p.push_back("sgru_candidate must be 'tanh' or 'relu', got '" + sgru_candidate + "'");
  if (ssa_window % 2) p.push_back("ssa_window must be even (shift = window / 2)");
  if (instance_block < 1 || instance_block > 4) p.push_back("instance_block must be in [1, 4]");
  if (!(cell_size > 0)) p.push_back("cell_size must be > 0");
  if (!(position_scale > 0)) p.push_back("position_scale must be > 0");
  if (!(log_sigma_clamp > 0)) p.push_back("log_sigma_clamp must be > 0");
  TORCH_CHECK(p.empty(), src, ": invalid PriorMotion config: ", join(p, "; "));
}

int64_t PriorMotionConfig::grid_multiple() const { return std::lcm<int64_t>(16, 4 * ssa_window); }

// ---------------------------------------------------------------------------------------------
// Engine

PriorMotionEngine::PriorMotionEngine(const PriorMotionConfig& config, const StateDict& sd,
                                     EngineOptions options)
    : cfg_(config), opt_(std::move(options)) {
  if (opt_.device.is_cuda() && cuda_built()) opt_.device = resolve_device(opt_.device);
  cfg_.validate();
  // Stage 1 checks the options (dtype, device, tf32, threshold) and reads the stage-1 keys.
  stage1_ = std::make_unique<MotionNetEngine>(sd, opt_);
  pm_detail::Weights w(sd);
  const pm_detail::Target t{opt_.dtype, opt_.device, opt_.tf32};
  rvpe_ = std::make_unique<pm_detail::RVpE>(cfg_, w, t);
  dspg_ = std::make_unique<pm_detail::DSpG>(cfg_, w, t);
  // Strict, as ckpt.strict_load: every key is stage 1's, read above, or of a part deterministic
  // inference does not run (the free latent head of the no-prior mode); all values finite.
  std::vector<std::string> unexpected, nonfinite;
  for (const auto& [k, v] : sd) {
    const bool stage1 = std::any_of(kStage1.begin(), kStage1.end(),
                                    [&k](const std::string& p) { return starts_with(k, p); });
    const bool skipped = starts_with(k, "dspg.free_latent_head.") ||
                         (k.size() > 20 && k.compare(k.size() - 20, 20, ".num_batches_tracked") == 0);
    if (!stage1 && !skipped && !w.used(k)) unexpected.push_back(k);
    if (v.is_floating_point() && !at::isfinite(v).all().item<bool>()) nonfinite.push_back(k);
  }
  TORCH_CHECK(unexpected.empty(), "checkpoint: unexpected keys for this PriorMotion config (",
              unexpected.size(), "): ", join(unexpected));
  TORCH_CHECK(nonfinite.empty(), "checkpoint: non-finite values in: ", join(nonfinite));
}

PriorMotionEngine::~PriorMotionEngine() = default;

std::string checkpoint_kind(const std::string& path) {
  const c10::IValue top = read_pickle(path);
  TORCH_CHECK(top.isGenericDict(), path, ": expected a dict (a checkpoint), got ", top.tagKind());
  const auto format = get(top.toGenericDict(), "format");
  const bool ours = format && format->isString() && format->toStringRef() == kFormat;
  return ours ? "priormotion" : "motionnet";
}

std::unique_ptr<PriorMotionEngine> PriorMotionEngine::from_file(const std::string& path,
                                                                EngineOptions options) {
  const c10::IValue top = read_pickle(path);
  TORCH_CHECK(top.isGenericDict(), path, ": expected a dict (a priormotion-rt checkpoint), got ",
              top.tagKind());
  const auto d = top.toGenericDict();
  const auto format = get(d, "format");
  if (!format || !format->isString() || format->toStringRef() != kFormat) {
    const bool motionnet = get(d, "model_state_dict") || get(d, "encoder_state_dict") ||
                           get(d, "stpn.conv_pre_1.weight") || get(d, "module.stpn.conv_pre_1.weight");
    TORCH_CHECK(false, path, ": not a PriorMotion checkpoint (no 'format': '", kFormat, "')",
                motionnet ? "; it is a MotionNet checkpoint: load it with MotionNetEngine, or make a "
                            "PriorMotion checkpoint from it with `priormotion-rt init-priormotion`"
                          : "");
  }
  const auto version = get(d, "version");
  TORCH_CHECK(version && version->isInt() && version->toInt() == kVersion, path, ": format version ",
              version ? c10::str(*version) : std::string("(missing)"),
              " is not supported (this engine reads version ", kVersion, ")");
  const auto kind = get(d, "kind");
  TORCH_CHECK(!kind || (kind->isString() && kind->toStringRef() == "priormotion"), path,
              ": a ", kind ? c10::str(*kind) : "", " checkpoint of the ", kFormat,
              " format; PriorMotionEngine needs kind 'priormotion'");
  for (const char* k : {"config", "model_state_dict"}) {
    const auto v = get(d, k);
    TORCH_CHECK(v, path, ": missing key '", k, "' of a ", kFormat, " checkpoint");
    TORCH_CHECK(v->isGenericDict(), path, ": '", k, "' must be a dict, got ", v->tagKind());
  }
  StateDict sd;
  for (const auto& kv : get(d, "model_state_dict")->toGenericDict()) {
    TORCH_CHECK(kv.key().isString() && kv.value().isTensor(), path,
                ": model_state_dict has a non-tensor entry ",
                kv.key().isString() ? kv.key().toStringRef() : c10::str(kv.key()));
    sd[kv.key().toStringRef()] = kv.value().toTensor();
  }
  const PriorMotionConfig cfg =
      PriorMotionConfig::from_dict(get(d, "config")->toGenericDict(), path + ": config");
  try {
    return std::make_unique<PriorMotionEngine>(cfg, sd, std::move(options));
  } catch (const c10::Error& e) {
    TORCH_CHECK(false, path, ": ", e.what_without_backtrace());
  }
}

void PriorMotionEngine::check_bev(const at::Tensor& bev) const {
  TORCH_CHECK(bev.dim() == 5 && bev.size(1) == 5 && bev.size(4) == cfg_.height_feat_size,
              "bev must be (B, 5, H, W, ", cfg_.height_feat_size, "), got ", bev.sizes());
  const int64_t m = cfg_.grid_multiple();
  TORCH_CHECK(bev.size(2) > 0 && bev.size(3) > 0 && bev.size(2) % m == 0 && bev.size(3) % m == 0,
              "bev grid H x W must be positive multiples of ", m, " for PriorMotion, got ",
              bev.sizes());
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> PriorMotionEngine::run_locked(const at::Tensor& bev) {
  check_bev(bev);
  auto [feats, inc0, cls0, st0] = stage1_->run_with_features(bev);  // checks dtype and device
  const pm_detail::RVpEOutput r = (*rvpe_)(feats, inc0, cls0, st0);
  return (*dspg_)(feats, r);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> PriorMotionEngine::run(const at::Tensor& bev) {
  std::lock_guard<std::mutex> lock(mutex_);
  CublasTf32Guard tf32(opt_);
  return run_locked(bev);
}

Frame PriorMotionEngine::frame_locked(const at::Tensor& bev) {
  auto [inc, cls, state] = run_locked(bev);
  return frame_from_heads(inc, cls, state, opt_.threshold);
}

Frame PriorMotionEngine::run_frame(const at::Tensor& bev, std::optional<c10::Stream> stream,
                                   bool copy_outputs) {
  std::lock_guard<std::mutex> lock(mutex_);
  return run_frame_locked(bev, stream, copy_outputs);
}

Frame PriorMotionEngine::run_frame_locked(const at::Tensor& bev, std::optional<c10::Stream> stream,
                                          bool copy_outputs) {
  check_bev(bev);
  TORCH_CHECK(bev.device().is_cpu() || bev.device() == opt_.device, "bev is on ", bev.device(),
              " but the engine runs on ", opt_.device);
  CublasTf32Guard tf32(opt_);
  return frames_.run(opt_, bev, stream, copy_outputs,
                     [this](const at::Tensor& x) { return frame_locked(x); },
                     "STPN -> RVpE -> DSpG rollout -> post-processing");
}

at::Tensor PriorMotionEngine::voxelize(const std::vector<Sweeps>& samples,
                                       const std::optional<at::Tensor>& transforms,
                                       std::optional<c10::Stream> stream) {
  std::lock_guard<std::mutex> lock(mutex_);
  return frames_.voxelize(opt_, samples, transforms, stream);
}

Frame PriorMotionEngine::run_points(const std::vector<Sweeps>& samples,
                                    const std::optional<at::Tensor>& transforms,
                                    std::optional<c10::Stream> stream, bool copy_outputs) {
  std::lock_guard<std::mutex> lock(mutex_);
  {  // CUDA graphs: the staging inside the frame's graph (FrameRunner::run_points)
    CublasTf32Guard tf32(opt_);
    std::optional<Frame> f = frames_.run_points(
        opt_, samples, transforms, stream, copy_outputs,
        [this](const at::Tensor& x) { return frame_locked(x); },
        "STPN -> RVpE -> DSpG rollout -> post-processing");
    if (f) return std::move(*f);
  }
  // voxel_scatter's uint8 grid holds 0/1 only: as bool it takes occupancy_conv on every device.
  return run_frame_locked(
      frames_.voxelize(opt_, samples, transforms, stream, /*for_run=*/true).view(at::kBool), stream,
      copy_outputs);
}

std::vector<std::string> PriorMotionEngine::report() {
  std::lock_guard<std::mutex> lock(mutex_);
  std::vector<std::string> r;
  std::ostringstream head;
  head << "PriorMotion engine on " << opt_.device << ", " << opt_.dtype << (opt_.tf32 ? " (TF32)" : "")
       << ", deterministic (Z0 = prior mean), BN folded in float64, grid multiple "
       << cfg_.grid_multiple();
  r.push_back(head.str());
  for (const std::string& l : stage1_->report()) r.push_back("stage 1: " + l);
  for (const std::string& l : rvpe_->describe()) r.push_back(l);
  for (const std::string& l : dspg_->describe()) r.push_back(l);
  r.push_back(frame_from_heads_describe(opt_.device));
  r.insert(r.end(), frames_.log().begin(), frames_.log().end());
  return r;
}

}  // namespace priormotion::engine
