// SPDX-License-Identifier: Apache-2.0
#include "engine/motionnet_engine.h"

#include <ATen/TensorOperators.h>
#include <ATen/ops/cat.h>
#include <ATen/ops/einsum.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/sqrt.h>
#include <ATen/ops/zeros.h>
#include <c10/core/impl/DeviceGuardImplInterface.h>
#include <c10/util/Exception.h>

#include <array>
#include <cmath>
#include <cstdlib>
#include <sstream>

#include "engine/cuda_graph.h"
#include "engine/env.h"
#include "ops/ops.h"

namespace priormotion::engine {
namespace {

struct Spec {
  const char* name;
  int64_t cin, cout, stride;
};
// MotionNet's STPN (models/motionnet.py): conv<name> 3x3 + bn<name>.
constexpr std::array<Spec, 18> kStpn{{
    {"_pre_1", 13, 32, 1}, {"_pre_2", 32, 32, 1}, {"1_1", 32, 64, 2},    {"1_2", 64, 64, 1},
    {"2_1", 64, 128, 2},   {"2_2", 128, 128, 1},  {"3_1", 128, 256, 2},  {"3_2", 256, 256, 1},
    {"4_1", 256, 512, 2},  {"4_2", 512, 512, 1},  {"5_1", 768, 256, 1},  {"5_2", 256, 256, 1},
    {"6_1", 384, 128, 1},  {"6_2", 128, 128, 1},  {"7_1", 192, 64, 1},   {"7_2", 64, 64, 1},
    {"8_1", 96, 32, 1},    {"8_2", 32, 32, 1},
}};
// Skip channels of each decoder concatenation (x_3, x_2, x_1, x).
const std::map<std::string, int64_t> kSkip{{"5_1", 256}, {"6_1", 128}, {"7_1", 64}, {"8_1", 32}};

// conv `conv` (+ BN `bn`, eps 1e-5 like nn.BatchNorm) folded in float64.
std::pair<at::Tensor, at::Tensor> fold(const StateDict& sd, const std::string& conv,
                                       const std::string& bn, at::IntArrayRef wsize) {
  at::Tensor w = tensor_at(sd, conv + ".weight", wsize).to(at::kDouble);
  at::Tensor b = tensor_at(sd, conv + ".bias", {wsize[0]}).to(at::kDouble);
  if (bn.empty()) return {w, b};
  const int64_t n = wsize[0];
  at::Tensor s = tensor_at(sd, bn + ".weight", {n}).to(at::kDouble) /
                 at::sqrt(tensor_at(sd, bn + ".running_var", {n}).to(at::kDouble) + 1e-5);
  std::vector<int64_t> bshape(w.dim(), 1);
  bshape[0] = n;
  w = w * s.view(bshape);
  b = (b - tensor_at(sd, bn + ".running_mean", {n}).to(at::kDouble)) * s +
      tensor_at(sd, bn + ".bias", {n}).to(at::kDouble);
  return {w, b};
}

// ops/fsd_decode.py: fsd_corner_weight for scale 2, (4*C, Cin, 2, 2), blocks (qy, qx, c).
at::Tensor corner_weight_x2(const at::Tensor& w) {
  at::Tensor a = at::zeros({2, 2, 3}, w.options());
  auto acc = a.accessor<double, 3>();
  acc[0][0][0] = acc[0][0][1] = acc[0][1][2] = 1;  // q = 0: rows (a-1, a) take (w0 + w1, w2)
  acc[1][0][0] = acc[1][1][1] = acc[1][1][2] = 1;  // q = 1: (w0, w1 + w2)
  at::Tensor c = at::einsum("yud,xve,cide->yxciuv", {a, a, w});
  return c.reshape({4 * w.size(0), w.size(1), 2, 2});
}

// The decoder route where EngineOptions leaves it open: $PRIORMOTION_PHASE_DECODER "1" or "0"
// (read at construction, for measurements), else the phase decoder for float32 on the CPU only.
bool default_phase_decoder(const EngineOptions& o) {
  if (env_is("PRIORMOTION_PHASE_DECODER", "1")) return true;
  if (env_is("PRIORMOTION_PHASE_DECODER", "0")) return false;
  return o.dtype == at::kFloat && o.device.is_cpu();
}

}  // namespace

MotionNetEngine::MotionNetEngine(const StateDict& sd, EngineOptions options)
    : opt_(std::move(options)),
      phase_decoder_(opt_.phase_decoder.value_or(default_phase_decoder(opt_))) {
  if (opt_.device.is_cuda() && cuda_built()) opt_.device = resolve_device(opt_.device);
  split_skips_ = !phase_decoder_ && env_is("PRIORMOTION_SPLIT_SKIPS", "1");
  skip_overlap_ = opt_.device.is_cuda() && !phase_decoder_ && !split_skips_ && side_streams_requested();
  const at::ScalarType dtype = opt_.dtype;
  const c10::Device dev = opt_.device;
  TORCH_CHECK(dtype == at::kFloat || dtype == at::kBFloat16 || dtype == at::kHalf,
              "dtype must be float32, bfloat16 or float16, got ", dtype);
  TORCH_CHECK(dev.is_cpu() || dev.is_cuda(), "device must be cpu or cuda, got ", dev);
  TORCH_CHECK(!dev.is_cuda() || cuda_built(),
              "device ", dev, ": this priormotion build has no CUDA kernels (PRIORMOTION_CUDA=1)");
  TORCH_CHECK(!opt_.tf32 || (dev.is_cuda() && dtype == at::kFloat),
              "tf32 is a CUDA float32 mode (device ", dev, ", dtype ", dtype, ")");
  TORCH_CHECK(std::isfinite(opt_.threshold) && opt_.threshold >= 0,
              "threshold must be finite and >= 0, got ", opt_.threshold);
  const bool tf32 = opt_.tf32;
  for (const Spec& s : kStpn) {
    const std::string n = s.name;
    auto [w, b] = fold(sd, "stpn.conv" + n, "stpn.bn" + n, {s.cout, s.cin, 3, 3});
    convs_.emplace(n, PackedConv(w, b, {s.stride, s.stride}, {1, 1}, dtype, dev, tf32));
    if (n == "_pre_1") {
      pre1_weight_ = w.to(dev, at::kFloat);
      pre1_bias_ = b.to(dev, at::kFloat);
    }
    if (n == "_pre_2" && fused_kernels()) {  // w2 in the run's dtype, channels-last: what the
      pre2_weight_ = w.to(dev, dtype).contiguous(at::MemoryFormat::ChannelsLast);  // kernel reads
      pre2_bias_ = b.to(dev, at::kFloat);
    }
    auto skip = kSkip.find(n);
    if (skip != kSkip.end()) {
      const int64_t up = s.cin - skip->second;
      if (split_skips_)
        split_.emplace(n, std::make_pair(
                              PackedConv(w.slice(1, 0, up), b, {1, 1}, {1, 1}, dtype, dev, tf32),
                              PackedConv(w.slice(1, up), std::nullopt, {1, 1}, {1, 1}, dtype, dev,
                                         tf32)));
      if (phase_decoder_)  // only this route reads them (the corner weights are 4 x the low half)
        decoder_.emplace(n, std::make_pair(
                                PackedConv(corner_weight_x2(w.slice(1, 0, up)), std::nullopt,
                                           {1, 1}, {1, 1}, dtype, dev, tf32),
                                PackedConv(w.slice(1, up), b, {1, 1}, {1, 1}, dtype, dev, tf32)));
    }
  }
  const std::array<std::pair<const char*, int64_t>, 2> temporal{{{"stpn.conv3d_1", 64},
                                                                 {"stpn.conv3d_2", 128}}};
  for (size_t i = 0; i < temporal.size(); ++i) {
    const std::string p = temporal[i].first;
    const int64_t c = temporal[i].second;
    auto [w, b] = fold(sd, p + ".conv3d", p + ".bn3d", {c, c, 3, 1, 1});
    (i == 0 ? temporal1_ : temporal2_) =
        PackedConv(w.select(4, 0), b, {1, 1}, {0, 0}, dtype, dev, tf32);  // (C', C, 3, 1) over (T, H*W)
  }
  std::vector<at::Tensor> w1, b1, w2, b2;
  for (auto [head, out] : std::array<std::pair<const char*, int64_t>, 3>{
           {{"cell_classify", 5}, {"motion_pred", 40}, {"state_classify", 2}}}) {
    auto [w, b] = fold(sd, std::string(head) + ".conv1", std::string(head) + ".bn1", {32, 32, 3, 3});
    w1.push_back(w);
    b1.push_back(b);
    auto [v, c] = fold(sd, std::string(head) + ".conv2", "", {out, 32, 1, 1});
    w2.push_back(v);
    b2.push_back(c);
    head_splits_.push_back(out);
  }
  head1_ = PackedConv(at::cat(w1), at::cat(b1), {1, 1}, {1, 1}, dtype, dev, tf32);
  // Block-diagonal 96 -> 47 1x1. On CUDA with one zero output channel more: cuDNN runs 47
  // channels-last channels through a channel-padding pass and an align-1 GEMM (16 + 6 us at
  // 256 x 256 on an H100), 48 through its aligned kernels; heads_locked slices the 47 off.
  const int64_t rows = dev.is_cuda() ? 48 : 47;
  at::Tensor wd = at::zeros({rows, 96, 1, 1}, w2[0].options());
  for (int64_t i = 0, o = 0; i < 3; o += head_splits_[i], ++i)
    wd.slice(0, o, o + head_splits_[i]).slice(1, 32 * i, 32 * (i + 1)).copy_(w2[i]);
  b2.push_back(at::zeros({rows - 47}, b2[0].options()));
  head2_ = PackedConv(wd, at::cat(b2), {1, 1}, {0, 0}, dtype, dev, tf32);
  if (fused_kernels()) {
    // The weights in the run's dtype (w1 channels-last), as the kernel reads them: no per-frame
    // conversion inside the graph.
    heads_w1_ = at::cat(w1).to(dev, dtype).contiguous(at::MemoryFormat::ChannelsLast);
    heads_b1_ = at::cat(b1).to(dev, at::kFloat).contiguous();
    heads_w2_ = wd.slice(0, 0, 47).to(dev, dtype).contiguous();
    heads_b2_ = at::cat(b2).slice(0, 0, 47).to(dev, at::kFloat).contiguous();
  }
}

MotionNetEngine::MotionNetEngine(const StateDict& sd, at::ScalarType dtype,
                                 std::optional<bool> phase_decoder)
    : MotionNetEngine(sd, EngineOptions{dtype, c10::Device(c10::kCPU), false, phase_decoder}) {}

std::unique_ptr<MotionNetEngine> MotionNetEngine::from_file(const std::string& path,
                                                            EngineOptions options) {
  return std::make_unique<MotionNetEngine>(load_state_dict(path), std::move(options));
}

std::unique_ptr<MotionNetEngine> MotionNetEngine::from_file(const std::string& path,
                                                            at::ScalarType dtype) {
  return from_file(path, EngineOptions{dtype});
}

c10::Device resolve_device(c10::Device device) {
  if (!device.is_cuda() || device.has_index()) return device;
  TORCH_CHECK(cuda_built(), "device ", device, ": this priormotion build has no CUDA kernels");
  return c10::impl::getDeviceGuardImpl(c10::DeviceType::CUDA)->getDevice();
}

EngineOptions engine_options(const std::string& precision, const std::string& device) {
  EngineOptions o;
  if (precision == "fp32" || precision == "tf32") o.dtype = at::kFloat;
  else if (precision == "bf16") o.dtype = at::kBFloat16;
  else if (precision == "fp16") o.dtype = at::kHalf;
  else TORCH_CHECK(false, "precision must be 'fp32', 'tf32', 'fp16' or 'bf16', got '", precision, "'");
  o.tf32 = precision == "tf32";
  o.device = c10::Device(device);  // throws with the device string on junk
  if (o.device.is_cuda()) o.device = resolve_device(o.device);
  TORCH_CHECK(o.device.is_cpu() || o.device.is_cuda(), "device must be cpu or cuda, got '", device, "'");
  TORCH_CHECK(!o.tf32 || o.device.is_cuda(), "precision 'tf32' is a CUDA mode; use fp32 or bf16 on the CPU");
  return o;
}

at::Tensor MotionNetEngine::temporal(PackedConv& conv, const at::Tensor& x_in, int64_t batch) {
  const at::Tensor x = x_in.contiguous(at::MemoryFormat::ChannelsLast);
  const int64_t bt = x.size(0), c = x.size(1), h = x.size(2), w = x.size(3), t = bt / batch;
  // (B*T, C, H, W) channels-last is the NHWC image (B, T, H*W, C): the 3x1x1 Conv3d is a (3, 1) conv.
  at::Tensor y = conv(x.as_strided({batch, c, t, h * w}, {t * h * w * c, 1, h * w * c, c}), true)
                     .contiguous(at::MemoryFormat::ChannelsLast);
  const int64_t co = y.size(1), to = y.size(2);
  return y.as_strided({batch * to, co, h, w}, {h * w * co, 1, w * co, co});
}

at::Tensor MotionNetEngine::decode(const std::string& name, const at::Tensor& low,
                                      const at::Tensor& skip_in, int64_t batch) {
  const int64_t frames = skip_in.size(0) / batch;
  if (!phase_decoder_) return convs_.at(name)(ops::upsample_concat(low, skip_in, 2, frames), true);
  auto& [corner, skip_conv] = decoder_.at(name);
  at::Tensor up = ops::phase_shuffle(corner(low, false), 2);
  at::Tensor skip = frames > 1 ? ops::upsample_concat(low.slice(1, 0, 0), skip_in, 2, frames)
                               : skip_in;
  return skip_conv(skip, true, up);
}

// (B*T, C, H, W) -> (B, C, H, W): the NaN-propagating max over each sample's T frames, as
// upsample_concat takes it (with no low half to upsample).
at::Tensor MotionNetEngine::frame_max(const at::Tensor& frames, int64_t batch) {
  const at::Tensor none = at::empty({batch, 0, frames.size(2) / 2, frames.size(3) / 2},
                                    frames.options(), at::MemoryFormat::ChannelsLast);
  return ops::upsample_concat(none, frames, 2, frames.size(0) / batch);
}

void MotionNetEngine::check_bev(const at::Tensor& bev, bool any_device) const {
  TORCH_CHECK(bev.dim() == 5 && bev.size(1) == 5 && bev.size(4) == 13,
              "bev must be (B, 5, H, W, 13), got ", bev.sizes());
  TORCH_CHECK(bev.size(2) % 16 == 0 && bev.size(3) % 16 == 0 && bev.size(2) > 0 && bev.size(3) > 0,
              "bev grid H x W must be positive multiples of 16, got ", bev.sizes());
  TORCH_CHECK(bev.size(0) > 0, "bev must hold at least one sample, got ", bev.sizes());
  const auto t = bev.scalar_type();
  TORCH_CHECK(t == at::kBool || t == at::kByte || at::isFloatingType(t),
              "bev must be bool, uint8 or floating point, got ", t);
  TORCH_CHECK((any_device && bev.device().is_cpu()) || bev.device() == opt_.device,
              "bev is on ", bev.device(), " but the engine runs on ", opt_.device);
}

at::Tensor MotionNetEngine::features_locked(const at::Tensor& bev_in) {
  check_bev(bev_in, false);
  const at::Tensor bev = bev_in.contiguous();
  const int64_t b = bev.size(0), t = bev.size(1), h = bev.size(2), w = bev.size(3), z = bev.size(4);
  // Occupancy grids take the sparse first layer, priormotion::occupancy_conv. A bool grid is one by
  // its dtype (run_points hands over its voxel_scatter grid as bool); telling a 0/1 uint8 grid from
  // counts needs the max, a host sync that the CUDA path (graph-captured) must not make, so CUDA
  // runs uint8 grids dense.
  const bool binary = bev.scalar_type() == at::kBool ||
                      (opt_.device.is_cpu() && bev.scalar_type() == at::kByte &&
                       (bev.numel() == 0 || bev.max().item<int64_t>() <= 1));
  // (B, T, H, W, Z) contiguous is the channels-last image (B*T, Z, H, W): a view, no copy.
  auto& c = convs_;
  at::Tensor x;
  if (binary && fused_kernels()) {  // CUDA fp16/bf16: conv_pre_1 + conv_pre_2 in one kernel
    x = ops::occupancy_stem(bev, pre1_weight_, pre1_bias_, pre2_weight_, pre2_bias_, opt_.dtype);
  } else {
    x = binary ? ops::occupancy_conv(bev, pre1_weight_, pre1_bias_, true, opt_.dtype)
               : c.at("_pre_1")(bev.to(opt_.dtype).view({b * t, h, w, z}).permute({0, 3, 1, 2}),
                                true);
    x = c.at("_pre_2")(x, true);
  }
  at::Tensor x1 = temporal(temporal1_, c.at("1_2")(c.at("1_1")(x, true), true), b);
  at::Tensor x2 = temporal(temporal2_, c.at("2_2")(c.at("2_1")(x1, true), true), b);
  if (split_skips_) return decoders_split(x, x1, x2, b);
  // The last two decoders' skip halves are maxima over frames of x and x1 (exact, so taking them
  // early changes no bit): on a side stream they overlap the small layers below.
  std::optional<SideStream> side;
  at::Tensor skip7 = x1, skip8 = x;
  if (skip_overlap_) {
    side.emplace(opt_.device);
    skip8 = side->run([&] { return frame_max(x, b); });
    skip7 = side->run([&] { return frame_max(x1, b); });
  }
  at::Tensor x3 = c.at("3_2")(c.at("3_1")(x2, true), true);
  at::Tensor x4 = c.at("4_2")(c.at("4_1")(x3, true), true);
  at::Tensor x5 = c.at("5_2")(decode("5_1", x4, x3, b), true);
  at::Tensor x6 = c.at("6_2")(decode("6_1", x5, x2, b), true);
  if (side) side->join();
  at::Tensor x7 = c.at("7_2")(decode("7_1", x6, skip7, b), true);
  return c.at("8_2")(decode("8_1", x7, skip8, b), true);
}

at::Tensor MotionNetEngine::decode_split(const std::string& name, const at::Tensor& low,
                                         const at::Tensor& part) {
  const at::Tensor none = at::empty({low.size(0), 0, 2 * low.size(2), 2 * low.size(3)},
                                    low.options(), at::MemoryFormat::ChannelsLast);
  return split_.at(name).first(ops::upsample_concat(low, none, 2, 1), true, part);
}

at::Tensor MotionNetEngine::decoders_split(const at::Tensor& x, const at::Tensor& x1,
                                           const at::Tensor& x2, int64_t b) {
  auto& c = convs_;
  const auto skip_half = [this](const char* name, const at::Tensor& skip) {
    return split_.at(name).second(skip, false);
  };
  // Side stream A: decoder 6_1's skip half (x2, ready now), then 5_1's (x3, below); B: the frame
  // maxima and skip halves of 8_1 and 7_1, needed last. Both overlap conv3_1 .. conv4_2, whose
  // 16 x 16 to 32 x 32 maps leave most SMs idle. On the CPU (or $PRIORMOTION_SIDE_STREAMS=0)
  // they run in place, in this order.
  SideStream sa(opt_.device, side_streams_requested()), sb(opt_.device, side_streams_requested());
  const at::Tensor p6 = sa.run([&] { return skip_half("6_1", x2); });
  const std::vector<at::Tensor> p87 = sb.run([&] {
    return std::vector<at::Tensor>{skip_half("8_1", frame_max(x, b)),
                                   skip_half("7_1", frame_max(x1, b))};
  });
  at::Tensor x3 = c.at("3_2")(c.at("3_1")(x2, true), true);
  const at::Tensor p5 = sa.run([&] { return skip_half("5_1", x3); });
  at::Tensor x4 = c.at("4_2")(c.at("4_1")(x3, true), true);
  sa.join();
  at::Tensor x5 = c.at("5_2")(decode_split("5_1", x4, p5), true);
  at::Tensor x6 = c.at("6_2")(decode_split("6_1", x5, p6), true);
  sb.join();
  at::Tensor x7 = c.at("7_2")(decode_split("7_1", x6, p87[1]), true);
  return c.at("8_2")(decode_split("8_1", x7, p87[0]), true);
}

at::Tensor MotionNetEngine::features(const at::Tensor& bev) {
  std::lock_guard<std::mutex> lock(mutex_);
  CudnnBenchmarkScope bench(opt_.device.is_cuda() && opt_.cudnn_benchmark);
  return features_locked(bev);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> MotionNetEngine::heads_locked(
    const at::Tensor& feats) {
  at::Tensor y = head2_(head1_(feats, true), false);  // (B, 47 or 48, H, W) channels-last
  const int64_t ncls = head_splits_[0], nmot = head_splits_[1];
  at::Tensor inc = y.slice(1, ncls, ncls + nmot).unflatten(1, {nmot / 2, 2});
  return {inc, y.slice(1, 0, ncls), y.slice(1, ncls + nmot, ncls + nmot + head_splits_[2])};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> MotionNetEngine::run(const at::Tensor& bev) {
  std::lock_guard<std::mutex> lock(mutex_);
  CudnnBenchmarkScope bench(opt_.device.is_cuda() && opt_.cudnn_benchmark);
  return heads_locked(features_locked(bev));
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> MotionNetEngine::run_with_features(
    const at::Tensor& bev) {
  std::lock_guard<std::mutex> lock(mutex_);
  CudnnBenchmarkScope bench(opt_.device.is_cuda() && opt_.cudnn_benchmark);
  at::Tensor feats = features_locked(bev);
  auto [inc, cls, state] = heads_locked(feats);
  return {feats, inc, cls, state};
}

Frame MotionNetEngine::frame_locked(const at::Tensor& bev) {
  if (fused_kernels()) {  // heads, float32 outputs and post-processing in one kernel
    auto [inc, cls, state, disp, keep] =
        ops::motion_heads(features_locked(bev), heads_w1_, heads_b1_, heads_w2_, heads_b2_,
                          head_splits_[0], opt_.threshold);
    return Frame{disp, keep, inc, cls, state};
  }
  auto [inc, cls, state] = heads_locked(features_locked(bev));
  return frame_from_heads(inc, cls, state, opt_.threshold);
}

Frame MotionNetEngine::run_frame(const at::Tensor& bev, std::optional<c10::Stream> stream,
                                 bool copy_outputs) {
  std::lock_guard<std::mutex> lock(mutex_);
  return run_frame_locked(bev, stream, copy_outputs);
}

Frame MotionNetEngine::run_frame_locked(const at::Tensor& bev, std::optional<c10::Stream> stream,
                                        bool copy_outputs) {
  CudnnBenchmarkScope bench(opt_.device.is_cuda() && opt_.cudnn_benchmark);
  check_bev(bev, true);
  return frames_.run(opt_, bev, stream, copy_outputs,
                     [this](const at::Tensor& x) { return frame_locked(x); },
                     "STPN -> heads -> post-processing");
}

at::Tensor MotionNetEngine::voxelize(const std::vector<Sweeps>& samples,
                                     const std::optional<at::Tensor>& transforms,
                                     std::optional<c10::Stream> stream) {
  std::lock_guard<std::mutex> lock(mutex_);
  return frames_.voxelize(opt_, samples, transforms, stream);
}

Frame MotionNetEngine::run_points(const std::vector<Sweeps>& samples,
                                  const std::optional<at::Tensor>& transforms,
                                  std::optional<c10::Stream> stream, bool copy_outputs) {
  std::lock_guard<std::mutex> lock(mutex_);
  {  // CUDA graphs: the staging inside the frame's graph (FrameRunner::run_points)
    CudnnBenchmarkScope bench(opt_.device.is_cuda() && opt_.cudnn_benchmark);
    std::optional<Frame> f = frames_.run_points(
        opt_, samples, transforms, stream, copy_outputs,
        [this](const at::Tensor& x) { return frame_locked(x); }, "STPN -> heads -> post-processing");
    if (f) return std::move(*f);
  }
  // voxel_scatter's uint8 grid holds 0/1 only: as bool it takes occupancy_conv on every device.
  return run_frame_locked(
      frames_.voxelize(opt_, samples, transforms, stream, /*for_run=*/true).view(at::kBool), stream,
      copy_outputs);
}

std::vector<std::string> MotionNetEngine::report() {
  std::lock_guard<std::mutex> lock(mutex_);
  CudnnBenchmarkScope bench(opt_.device.is_cuda() && opt_.cudnn_benchmark);
  std::vector<std::string> r;
  std::ostringstream head;
  head << "MotionNet engine on " << opt_.device << ", " << opt_.dtype << (opt_.tf32 ? " (TF32)" : "")
       << ", BN folded in float64, channels-last";
  r.push_back(head.str());
  std::map<std::string, std::vector<std::string>> by_routine;
  for (auto& [name, conv] : convs_) by_routine[conv.describe()].push_back("conv" + name);
  by_routine[temporal1_.describe()].push_back("temporal 3x1x1 Conv3d x2 as (3,1) 2-D convs");
  by_routine[head1_.describe()].push_back("heads 32->96 3x3 + block-diagonal 96->47 1x1");
  for (auto& [routine, layers] : by_routine) {
    std::string line = routine + ": ";
    for (size_t i = 0; i < layers.size(); ++i) line += (i ? ", " : "") + layers[i];
    r.push_back(line);
  }
  r.push_back(opt_.device.is_cpu()
                  ? "conv_pre_1 on bool / 0-1 uint8 grids (run_points: bool): "
                    "priormotion::occupancy_conv (sparse); dense oneDNN conv otherwise"
                  : std::string(fused_kernels()
                                    ? "conv_pre_1 + conv_pre_2 on bool grids (run_points: bool): "
                                      "priormotion::occupancy_stem (one fused kernel)"
                                    : "conv_pre_1 on bool grids (run_points: bool): "
                                      "priormotion::occupancy_conv (sparse)") +
                        "; dense cuDNN conv on other grids cast to the engine dtype (no host sync "
                        "to tell 0/1 uint8 from counts)");
  if (split_skips_)
    r.push_back("decoder: split ($PRIORMOTION_SPLIT_SKIPS=1): the skip halves (frame maxima by "
                "priormotion::upsample_concat) as their own convs on two side streams beside "
                "conv3_1 .. conv4_2, then per decoder priormotion::upsample_concat of the low map "
                "and its conv with the skip partial, bias and ReLU fused");
  else r.push_back(phase_decoder_
                  ? "decoder: 2x2 corner conv at low resolution + priormotion::phase_shuffle, skip "
                    "half fused with the residual add"
                  : std::string("decoder up/max/cat: priormotion::upsample_concat, then the conv") +
                        (skip_overlap_ ? "; the frame maxima of x and x1 (decoders 8_1, 7_1) on a "
                                         "side stream beside conv3_1 .. conv6_2"
                                       : ""));
  r.push_back(fused_kernels()
                  ? "heads + post-processing (run_frame): priormotion::motion_heads (one kernel: "
                    "the heads, the float32 outputs, motion_postprocess's rules; run and "
                    "run_with_features: the convs above)"
                  : frame_from_heads_describe(opt_.device));
  r.insert(r.end(), frames_.log().begin(), frames_.log().end());
  return r;
}

}  // namespace priormotion::engine
