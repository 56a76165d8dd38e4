// SPDX-License-Identifier: Apache-2.0
// CUDA kernels of sgru_step and sgru_rollout (semantics: cpu/sgru_step_kernel.cpp and
// priormotion_rt/ops/sgru_step.py). One step, every activation channels-last (NHWC):
//   Gc = conv3x3(h, gate_weight)      cuDNN, into a preallocated (B, 2*hid, H, W) buffer
//   rh = sigmoid(Gc_r + gate_z_r) * h reset pass (ours, sgru_gate_passes.cuh)
//   Cc = conv3x3(rh, cand_weight)     cuDNN, into a preallocated (B, hid, H, W) buffer
//   h' = h + u * (act(Cc + cand_z) - h), u = sigmoid(Gc_u + gate_z_u)     update pass (ours)
// The rollout computes the step-invariant Z0 halves of both convolutions (+ biases) once, reuses
// the three step buffers for every step and has the update pass write each step's state straight
// into its slice of the returned (steps, B, H, W, hid) buffer, which the next step reads as h.
// Everything runs on the current stream with no host synchronisation, so a rollout can be captured
// in a CUDA graph (after one eager call has built cuDNN's plans). fp16/bf16 rollouts of hid 64 (the
// design's) instead run as one persistent kernel after the z terms (sgru_rollout_fused.h).
#include <ATen/Context.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/cudnn_convolution.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <array>
#include <initializer_list>
#include <optional>
#include <utility>

#include "common/cuda_launch.cuh"
#include "ops/sgru_step/cuda/sgru_gate_passes.cuh"
#include "ops/sgru_step/cuda/sgru_rollout_fused.h"
#include "ops/sgru_step/cuda/sgru_rollout_terms.h"
#include "ops/sgru_step/sgru_step.h"

namespace priormotion {
namespace {

using sgru_cuda::Candidate;
using sgru_cuda::PassArgs;
constexpr auto kCL = at::MemoryFormat::ChannelsLast;
const std::array<int64_t, 2> kOne{1, 1};

void check_cuda(std::initializer_list<std::pair<const char*, const at::Tensor*>> tensors) {
  for (const auto& [name, t] : tensors)
    TORCH_CHECK(t->is_cuda(), name, " must be a CUDA tensor here, got ", describe(*t));
}

// out = conv3x3(x, w), stride 1, padding 1, written into out's own memory. x, w and out are
// channels-last: ATen's cuDNN path converts x and w to out's layout, so nothing is copied.
//  - allow_tf32 = false: float32 means float32 here (TF32 would be ~1e-3 off; the op promises
//    float32 accuracy, like the CPU kernel). fp16/bf16 run on tensor cores with fp32 accumulation
//    either way.
//  - benchmark = false: cuDNN's heuristic picks the algorithm, so results do not depend on
//    torch.backends.cudnn.benchmark or on a timing race; deterministic = true keeps to engines that
//    give bit-identical results run to run (forward convolutions rarely lose anything by it).
// ATen allocates cuDNN's workspace from the caching allocator (capturable; no cudaMalloc once
// warm).
void conv3x3_into(at::Tensor& out, const at::Tensor& x, const at::Tensor& w) {
  at::cudnn_convolution_out(out, x, w, kOne, kOne, kOne, /*groups=*/1, /*benchmark=*/false,
                            /*deterministic=*/true, /*allow_tf32=*/false);
}

void check_cudnn() {
  TORCH_CHECK(at::globalContext().hasCuDNN(),
              "sgru_step/sgru_rollout on CUDA need cuDNN, which this torch build lacks");
}

template <typename F>
void dispatch_dtype(at::ScalarType t, F&& f) {
  switch (t) {
    case at::kFloat: return f(float{});
    case at::kBFloat16: return f(c10::BFloat16{});
    case at::kHalf: return f(c10::Half{});
    default: TORCH_CHECK(false, "sgru_step: unsupported dtype ", t);
  }
}

// The per-step intermediates, (B, C, H, W) channels-last dense, allocated once per call.
struct StepBuffers {
  at::Tensor g_conv;  // (B, 2*hid, H, W)
  at::Tensor rh;      // (B, hid, H, W)
  at::Tensor c_conv;  // (B, hid, H, W)

  static StepBuffers make(const at::Tensor& like, int64_t hid) {
    const auto opts = like.options().memory_format(kCL);
    const int64_t B = like.size(0), H = like.size(2), W = like.size(3);
    return {at::empty({B, 2 * hid, H, W}, opts), at::empty({B, hid, H, W}, opts),
            at::empty({B, hid, H, W}, opts)};
  }
};

// One step. h, gz, cz: channels-last dense activations; wg, wc: channels-last weights of the h
// halves; dst: channels-last dense (B, hid, H, W), written (must not overlap h or the buffers).
void run_step(const at::Tensor& h, const at::Tensor& gz, const at::Tensor& cz,
              const at::Tensor& wg, const at::Tensor& wc, StepBuffers& buf, at::Tensor& dst,
              Candidate act, int sms, cudaStream_t stream) {
  const int64_t pixels = h.size(0) * h.size(2) * h.size(3);
  const int hid = static_cast<int>(h.size(1));
  conv3x3_into(buf.g_conv, h, wg);
  dispatch_dtype(h.scalar_type(), [&](auto tag) {
    using T = decltype(tag);
    sgru_cuda::launch_reset_gate<T>(
        PassArgs<T>{pixels, hid, buf.g_conv.const_data_ptr<T>(), gz.const_data_ptr<T>(),
                    h.const_data_ptr<T>(), nullptr, nullptr, buf.rh.mutable_data_ptr<T>()},
        sms, stream);
  });
  conv3x3_into(buf.c_conv, buf.rh, wc);
  dispatch_dtype(h.scalar_type(), [&](auto tag) {
    using T = decltype(tag);
    sgru_cuda::launch_update<T>(
        PassArgs<T>{pixels, hid, buf.g_conv.const_data_ptr<T>(), gz.const_data_ptr<T>(),
                    h.const_data_ptr<T>(), buf.c_conv.const_data_ptr<T>(), cz.const_data_ptr<T>(),
                    dst.mutable_data_ptr<T>()},
        act, sms, stream);
  });
}

int sm_count(const at::Tensor& t) {
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, t.device().index()));
  return sms;
}

// h (B, hid, H, W), gate_z (B, 2*hid, H, W), cand_z (B, hid, H, W), gate_weight (2*hid, hid, 3, 3),
// cand_weight (hid, hid, 3, 3) -> h_next (B, hid, H, W) in h's dtype and memory format.
at::Tensor sgru_step_cuda(const at::Tensor& h, const at::Tensor& gate_z, const at::Tensor& cand_z,
                          const at::Tensor& gate_weight, const at::Tensor& cand_weight,
                          c10::string_view candidate) {
  // Shared checks first: they name a tensor on the wrong device relative to h.
  const Candidate act = sgru_step_detail::check_step_inputs(h, gate_z, cand_z, gate_weight,
                                                            cand_weight, candidate);
  check_cuda({{"h", &h}, {"gate_z", &gate_z}, {"cand_z", &cand_z},
              {"gate_weight", &gate_weight}, {"cand_weight", &cand_weight}});
  const c10::cuda::CUDAGuard guard(h.device());
  at::Tensor out = at::empty_like(h);
  if (out.numel() == 0) return out;
  check_cudnn();
  const at::Tensor hc = h.contiguous(kCL);
  StepBuffers buf = StepBuffers::make(hc, h.size(1));
  at::Tensor dst = out.is_contiguous(kCL) ? out : at::empty_like(hc, kCL);
  run_step(hc, gate_z.contiguous(kCL), cand_z.contiguous(kCL), gate_weight.contiguous(kCL),
           cand_weight.contiguous(kCL), buf, dst, act, sm_count(h),
           c10::cuda::getCurrentCUDAStream());
  if (!dst.is_same(out)) out.copy_(dst);
  return out;
}

// conv3x3(z, w[:, :latent]) + bias: a step-invariant term, (B, w.size(0), H, W) channels-last.
at::Tensor z_term(const at::Tensor& zc, const at::Tensor& w,
                  const std::optional<at::Tensor>& bias) {
  const int64_t latent = zc.size(1), n = w.size(0);
  at::Tensor y =
      at::empty({zc.size(0), n, zc.size(2), zc.size(3)}, zc.options().memory_format(kCL));
  conv3x3_into(y, zc, w.slice(1, 0, latent).contiguous(kCL));
  if (bias.has_value()) y.add_(bias->view({1, n, 1, 1}));  // keeps y's layout
  return y;
}

// The pixel stride (elements) of a (B, C, H, W) activation whose pixels are evenly spaced runs of
// C channels in row-major pixel order: C where it is channels-last dense, more for a channel slice
// of a wider channels-last map (the engine's one conv for both z terms); 0 for any other layout.
int64_t pixel_stride(const at::Tensor& t) {
  if (t.is_contiguous(kCL)) return t.size(1);
  const int64_t p = t.stride(3);
  const bool rows = t.stride(1) == 1 && p >= t.size(1) &&
                    (t.size(2) == 1 || t.stride(2) == p * t.size(3)) &&
                    (t.size(0) == 1 || t.stride(0) == p * t.size(2) * t.size(3));
  return rows ? p : 0;
}

// t itself where the fused kernel can read its pixels in place (16-byte aligned, a pixel stride
// that is a multiple of 8 elements), else a channels-last dense copy.
at::Tensor fused_readable(const at::Tensor& t) {
  const int64_t p = pixel_stride(t);
  return p > 0 && p % 8 == 0 && p <= (int64_t{1} << 20) && cuda_launch::is_aligned16(t) ? t : t.contiguous(kCL);
}

// The whole rollout as one fused kernel (sgru_rollout_fused.h) where it applies: fp16/bf16,
// hid 64, 16-byte aligned data, a device that can launch it cooperatively, and not turned off by
// $PRIORMOTION_SGRU_FUSED=0. Returns false (nothing launched) elsewhere.
bool run_fused(const at::Tensor& h0, const at::Tensor& gz_in, const at::Tensor& cz_in,
               const at::Tensor& wg, const at::Tensor& wc, at::Tensor& out5, int64_t steps,
               Candidate act, cudaStream_t stream, StepProgress* progress) {
  const auto dtype = h0.scalar_type();
  if ((dtype != at::kHalf && dtype != at::kBFloat16) || h0.size(1) != sgru_cuda::kFusedHid ||
      steps > 65536 || !sgru_cuda::fused_rollout_requested())  // 32-bit barrier counts
    return false;
  const at::Tensor hc = h0.contiguous(kCL);
  const at::Tensor gz = fused_readable(gz_in), cz = fused_readable(cz_in);
  for (const at::Tensor* t : {&hc, &wg, &wc, static_cast<const at::Tensor*>(&out5)})
    if (!cuda_launch::is_aligned16(*t)) return false;
  const int64_t B = h0.size(0), H = h0.size(2), W = h0.size(3);
  const bool bf16 = dtype == at::kBFloat16;
  const int grid = sgru_cuda::fused_rollout_grid(bf16, h0.get_device(), B, H, W);
  if (grid == 0) return false;
  const bool neighbours = sgru_cuda::neighbour_sync_requested();
  const int grid1 = !neighbours && sgru_cuda::one_barrier_requested()
                        ? sgru_cuda::one_barrier_grid(bf16, h0.get_device(), B, H, W)
                        : 0;
  const auto opts = h0.options();
  // The two-barrier kernel's scratch (r * h and u of a step); the one-barrier kernel keeps both
  // in shared memory and registers.
  at::Tensor rh = at::empty({grid1 ? 0 : B, H, W, sgru_cuda::kFusedHid}, opts);
  at::Tensor u = at::empty({grid1 ? 0 : B, H, W, sgru_cuda::kFusedHid}, opts.dtype(at::kFloat));
  // The grid barrier's counter, then with neighbour sync 2 flags a tile (cleared by the launch).
  const int64_t tiles = B * ((H + 7) / 8) * ((W + 7) / 8);
  at::Tensor barrier = at::empty({neighbours ? 1 + 2 * tiles : 1}, opts.dtype(at::kInt));
  auto* counter = reinterpret_cast<unsigned*>(barrier.mutable_data_ptr<int>());
  sgru_cuda::FusedRolloutArgs a{hc.const_data_ptr(), gz.const_data_ptr(), cz.const_data_ptr(),
                                wg.const_data_ptr(), wc.const_data_ptr(), out5.mutable_data_ptr(),
                                rh.mutable_data_ptr(), u.mutable_data_ptr<float>(), counter,
                                neighbours ? counter + 1 : nullptr,
                                static_cast<int>(B), static_cast<int>(H), static_cast<int>(W),
                                static_cast<int>(steps), static_cast<int>(pixel_stride(gz)),
                                static_cast<int>(pixel_stride(cz)),
                                sgru_cuda::lean_barrier_requested() ? 1 : 0};
  if (grid1) {
    sgru_cuda::launch_one_barrier_rollout(a, bf16, act, grid1, stream);
  } else {
    sgru_cuda::launch_fused_rollout(a, bf16, act, grid, stream);
    if (progress != nullptr && !neighbours)  // 2 arrivals a CTA and step (sgru_rollout_fused.h)
      *progress = StepProgress{{barrier, rh, u, hc, gz, cz, wg, wc}, counter, 2u * static_cast<unsigned>(grid)};
  }
  return true;
}

// The rollout's output for h0 (B, hid, H, W): a (steps, B, H, W, hid) buffer, steps outermost and
// each step a dense NHWC block (so out[:, t] is channels-last contiguous), and its
// (B, steps, hid, H, W) view.
std::pair<at::Tensor, at::Tensor> rollout_buffer(const at::Tensor& h0, int64_t steps) {
  at::Tensor out5 = at::empty({steps, h0.size(0), h0.size(2), h0.size(3), h0.size(1)}, h0.options());
  return {out5, out5.permute({1, 0, 4, 2, 3})};
}

// Every step from the step-invariant terms (checked by the callers): the fused kernel where it
// applies, else the per-step path. -> (B, steps, hid, H, W), a permuted (steps, B, H, W, hid)
// buffer that the steps write in place (as on CPU).
at::Tensor rollout_from_terms(const at::Tensor& h0, const at::Tensor& gz, const at::Tensor& cz,
                              const at::Tensor& wg_in, const at::Tensor& wc_in, int64_t steps,
                              Candidate act, StepProgress* progress = nullptr) {
  const int64_t hid = h0.size(1);
  auto [out5, out] = rollout_buffer(h0, steps);
  if (out.numel() == 0) return out;
  check_cudnn();
  const at::Tensor wg = wg_in.contiguous(kCL), wc = wc_in.contiguous(kCL);  // no copy if prepared
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  if (run_fused(h0, gz, cz, wg, wc, out5, steps, act, stream, progress)) return out;
  const at::Tensor gzd = gz.contiguous(kCL), czd = cz.contiguous(kCL);  // the gate passes' layout
  const int sms = sm_count(h0);
  StepBuffers buf = StepBuffers::make(out5.select(0, 0).permute({0, 3, 1, 2}), hid);
  at::Tensor h = h0.contiguous(kCL);
  for (int64_t t = 0; t < steps; ++t) {
    at::Tensor dst = out5.select(0, t).permute({0, 3, 1, 2});  // (B, hid, H, W) NHWC-dense view
    run_step(h, gzd, czd, wg, wc, buf, dst, act, sms, stream);
    h = dst;
  }
  return out;
}

// z (B, latent, H, W), h0 (B, hid, H, W), gate_weight (2*hid, latent+hid, 3, 3), gate_bias
// (2*hid,)?, cand_weight (hid, latent+hid, 3, 3), cand_bias (hid,)? -> (B, steps, hid, H, W), a
// permuted (steps, B, H, W, hid) buffer that the steps write in place (as on CPU).
at::Tensor sgru_rollout_cuda(const at::Tensor& z, const at::Tensor& h0,
                             const at::Tensor& gate_weight,
                             const std::optional<at::Tensor>& gate_bias,
                             const at::Tensor& cand_weight,
                             const std::optional<at::Tensor>& cand_bias, int64_t steps,
                             c10::string_view candidate) {
  const Candidate act = sgru_step_detail::check_rollout_inputs(z, h0, gate_weight, gate_bias,
                                                               cand_weight, cand_bias, steps,
                                                               candidate);
  check_cuda({{"z", &z}, {"h0", &h0}, {"gate_weight", &gate_weight},
              {"cand_weight", &cand_weight}});
  if (gate_bias.has_value()) check_cuda({{"gate_bias", &*gate_bias}});
  if (cand_bias.has_value()) check_cuda({{"cand_bias", &*cand_bias}});
  const c10::cuda::CUDAGuard guard(h0.device());
  const int64_t hid = h0.size(1), latent = z.size(1);
  if (steps == 0 || h0.numel() == 0)  // nothing to compute: no cuDNN call on empty maps
    return rollout_buffer(h0, steps).second;
  check_cudnn();
  // Step-invariant: the Z0 halves of both convolutions with their biases, once per call.
  const at::Tensor zc = z.contiguous(kCL);
  const at::Tensor gz = z_term(zc, gate_weight, gate_bias);
  const at::Tensor cz = z_term(zc, cand_weight, cand_bias);
  return rollout_from_terms(h0, gz, cz, gate_weight.slice(1, latent, latent + hid),
                            cand_weight.slice(1, latent, latent + hid), steps, act);
}

}  // namespace

at::Tensor sgru_cuda::sgru_rollout_from_terms_cuda(const at::Tensor& h0, const at::Tensor& gate_z,
                                                   const at::Tensor& cand_z,
                                                   const at::Tensor& gate_weight_h,
                                                   const at::Tensor& cand_weight_h, int64_t steps,
                                                   c10::string_view candidate, StepProgress* progress) {
  // sgru_step's checks: the terms and the h halves are exactly a step's arguments.
  const Candidate act = sgru_step_detail::check_step_inputs(h0, gate_z, cand_z, gate_weight_h,
                                                            cand_weight_h, candidate);
  TORCH_CHECK(steps >= 0, "steps must be >= 0, got ", steps);
  check_cuda({{"h", &h0}, {"gate_z", &gate_z}, {"cand_z", &cand_z},
              {"gate_weight", &gate_weight_h}, {"cand_weight", &cand_weight_h}});
  const c10::cuda::CUDAGuard guard(h0.device());
  if (progress != nullptr) *progress = StepProgress{};
  return rollout_from_terms(h0, gate_z, cand_z, gate_weight_h, cand_weight_h, steps, act, progress);
}

TORCH_LIBRARY_IMPL(priormotion, CUDA, m) {
  m.impl("sgru_step", &sgru_step_cuda);
  m.impl("sgru_rollout", &sgru_rollout_cuda);
}

}  // namespace priormotion
