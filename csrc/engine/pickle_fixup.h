// SPDX-License-Identifier: Apache-2.0
// Reading the torch.save files libtorch's unpickler trips on. A state_dict() saved as is pickles
// a Python OrderedDict: `GLOBAL collections.OrderedDict` once, memoized, then fetched again with
// BINGET for the `_metadata` OrderedDict; libtorch's unpickler turns that memoized global into None
// (pytorch/pytorch#100741): its unpickler makes every `collections.OrderedDict()` None (it expects
// one only as a tensor's unused backward hooks), and cannot BUILD the `_metadata` onto a dict.
// rewrite_memoized_ordered_dicts() walks the pickle's opcodes and turns each OrderedDict() call
// (the GLOBAL or a GET of its memo slot, then an empty-tuple REDUCE) into EMPTY_DICT, and each
// BUILD into TUPLE2 (dict, state), which unwrap_built_dicts() undoes; nothing else changes
// (protocol <= 3 streams have no frames or offsets). Anything else unexpected: nullopt.
#pragma once

#include <ATen/core/ivalue.h>

#include <optional>
#include <string>
#include <vector>

namespace priormotion::engine {

// The rewritten opcode stream, or nullopt when the stream holds an opcode this walker does not
// know (then the caller reports the original error).
std::optional<std::vector<char>> rewrite_memoized_ordered_dicts(const std::vector<char>& pickle);

// Undoes the rewrite's (dict, _metadata) tuples: the dict, at the top level and one level down.
c10::IValue unwrap_built_dicts(const c10::IValue& v);

// The top-level object of a torch.save zip file, unpickled after that rewrite; tensors are read
// from the archive's data/ records. Throws c10::Error naming the file.
c10::IValue load_pickle_with_fixups(const std::string& path);

}  // namespace priormotion::engine
