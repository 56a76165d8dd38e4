// SPDX-License-Identifier: Apache-2.0
// Checkpoint loading for the C++ engine, with no Python: a torch.save'd zip file (the official
// MotionNet training dict, or a bare state dict, either with or without DataParallel's "module."
// prefix) read with libtorch's unpickler into name -> tensor. A Python OrderedDict (a state_dict()
// saved as is), which libtorch's unpickler cannot rebuild, is read through our fix-up of the pickle
// (engine/pickle_fixup.h).
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/core/ivalue.h>

#include <map>
#include <string>

namespace priormotion::engine {

using StateDict = std::map<std::string, at::Tensor>;

// The unpickled top-level object of a torch.save zip file (OrderedDicts as plain dicts). Errors
// (c10::Error) name the file: missing or unreadable, not a zip archive, truncated or corrupt.
c10::IValue read_torch_save(const std::string& path);

// Reads `path`. Errors (c10::Error) name the file and what was wrong: missing or unreadable, not a
// torch.save zip archive, not a dict, no tensors.
StateDict load_state_dict(const std::string& path);

// The tensor `key`, checked to have `sizes`; errors name the key and what was found.
const at::Tensor& tensor_at(const StateDict& sd, const std::string& key,
                            at::IntArrayRef sizes);

}  // namespace priormotion::engine
