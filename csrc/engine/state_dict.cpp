// SPDX-License-Identifier: Apache-2.0
#include "engine/state_dict.h"

#include "engine/pickle_fixup.h"

#include <c10/util/Exception.h>
#include <torch/csrc/jit/serialization/pickle.h>

#include <fstream>
#include <iterator>
#include <vector>

namespace priormotion::engine {
namespace {

// The dict holding the weights: "model_state_dict" of the official training dict, "state_dict" of
// other trainers, else the top level itself.
c10::impl::GenericDict weights_dict(const c10::IValue& top, const std::string& path) {
  TORCH_CHECK(top.isGenericDict(), path, ": expected a dict (a state dict or a training dict), got ",
              top.tagKind());
  auto d = top.toGenericDict();
  for (const char* k : {"model_state_dict", "state_dict"}) {
    auto it = d.find(c10::IValue(std::string(k)));
    if (it != d.end() && it->value().isGenericDict()) return it->value().toGenericDict();
  }
  return d;
}

}  // namespace

c10::IValue read_torch_save(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  TORCH_CHECK(f.good(), path, ": cannot open the checkpoint file");
  std::vector<char> data((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  TORCH_CHECK(data.size() >= 4 && data[0] == 'P' && data[1] == 'K', path,
              ": not a torch.save zip archive (", data.size(), " bytes; legacy or truncated?)");
  try {
    return torch::jit::pickle_load(data);
  } catch (const c10::Error& e) {
    const std::string what = e.what_without_backtrace();
    // libtorch's unpickler cannot build a Python OrderedDict (what nn.Module.state_dict() returns,
    // pytorch/pytorch#100741): read those through our fix-up of the pickle (engine/pickle_fixup.h).
    const bool ordered = what.find("Expected GenericDict but got None") != std::string::npos;
    TORCH_CHECK(ordered, path, ": could not unpickle the checkpoint (truncated or corrupt?): ", what);
    std::string fixup_error;
    try {
      return load_pickle_with_fixups(path);
    } catch (const c10::Error& e2) {
      fixup_error = e2.what_without_backtrace();
    }
    TORCH_CHECK(false, path,
                ": the checkpoint holds a Python OrderedDict (a state_dict() saved as is), which "
                "libtorch's unpickler cannot read, and the fix-up failed (", fixup_error,
                "); re-save it as a plain dict (torch.save({'model_state_dict': dict(sd)}, path)) "
                "or load it with the Python runtime, which reads both");
  }
}

StateDict load_state_dict(const std::string& path) {
  const c10::IValue top = read_torch_save(path);
  StateDict sd;
  for (const auto& kv : weights_dict(top, path)) {
    if (!kv.key().isString() || !kv.value().isTensor()) continue;
    std::string name = kv.key().toStringRef();
    if (name.rfind("module.", 0) == 0) name = name.substr(7);  // DataParallel prefix
    sd[name] = kv.value().toTensor();
  }
  TORCH_CHECK(!sd.empty(), path, ": no tensors found in the checkpoint");
  return sd;
}

const at::Tensor& tensor_at(const StateDict& sd, const std::string& key, at::IntArrayRef sizes) {
  auto it = sd.find(key);
  TORCH_CHECK(it != sd.end(), "checkpoint: missing key '", key, "'");
  TORCH_CHECK(it->second.sizes() == sizes, "checkpoint: '", key, "' must have shape ", sizes,
              ", got ", it->second.sizes());
  return it->second;
}

}  // namespace priormotion::engine
