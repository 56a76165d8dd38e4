// SPDX-License-Identifier: Apache-2.0
#include "engine/pickle_fixup.h"

#include <caffe2/serialize/inline_container.h>
#include <c10/util/Exception.h>
#include <torch/csrc/jit/serialization/unpickler.h>

#include <cstdint>
#include <cstring>
#include <set>

namespace priormotion::engine {
namespace {

uint32_t le32(const std::vector<char>& p, size_t i) {
  uint32_t v = 0;
  std::memcpy(&v, p.data() + i, 4);  // pickle integers are little-endian, as is x86/ARM here
  return v;
}

}  // namespace

namespace {

struct Op {
  size_t at, len;
  unsigned char code;
  bool ordered_dict_global = false;  // GLOBAL collections.OrderedDict
  std::optional<uint32_t> memo;      // BINPUT/LONG_BINPUT or BINGET/LONG_BINGET slot
};

// The opcodes of a protocol <= 3 pickle, or nullopt at one this walker does not know.
std::optional<std::vector<Op>> tokenize(const std::vector<char>& p) {
  static const std::string kGlobal = "ccollections\nOrderedDict\n";
  std::vector<Op> ops;
  size_t i = 0;
  auto line_end = [&](size_t from) -> size_t {
    const void* nl = from < p.size() ? std::memchr(p.data() + from, '\n', p.size() - from) : nullptr;
    return nl ? static_cast<size_t>(static_cast<const char*>(nl) - p.data()) + 1 : p.size() + 1;
  };
  while (i < p.size()) {
    Op o{i, 1, static_cast<unsigned char>(p[i])};
    switch (o.code) {
      case '(': case ')': case ']': case '}': case 'R': case 'b': case 's': case 'u': case 'a':
      case 'e': case 't': case '0': case '1': case '2': case '.': case 'N': case 0x88: case 0x89:
      case 0x85: case 0x86: case 0x87: case 'Q': case 'l': case 'd': case 'o': case 0x81:
        break;
      case 'K': case 0x80: o.len = 2; break;                   // BININT1, PROTO
      case 'q': case 'h': o.len = 2; break;                    // BINPUT, BINGET
      case 'M': o.len = 3; break;                              // BININT2
      case 'J': case 'r': case 'j': o.len = 5; break;          // BININT, LONG_BINPUT/GET
      case 'G': o.len = 9; break;                              // BINFLOAT
      case 0x8a: case 'U': case 'C':                            // LONG1, SHORT_BINSTRING/BYTES
        if (i + 1 >= p.size()) return std::nullopt;
        o.len = 2 + static_cast<unsigned char>(p[i + 1]);
        break;
      case 0x8b: case 'X': case 'T': case 'B':                 // LONG4, BINUNICODE/STRING/BYTES
        if (i + 5 > p.size()) return std::nullopt;
        o.len = 5 + le32(p, i + 1);
        break;
      case 'c': case 'i': {                                    // GLOBAL, INST: two text lines
        o.len = line_end(line_end(i + 1)) - i;
        if (i + o.len <= p.size())
          o.ordered_dict_global = o.code == 'c' && std::string(p.data() + i, o.len) == kGlobal;
        break;
      }
      case 'I': case 'L': case 'F': case 'S': case 'V': case 'P': case 'g': case 'p':
        o.len = line_end(i + 1) - i;                           // one text line
        break;
      default:
        return std::nullopt;  // protocol 4+ (frames) or something unexpected: do not guess
    }
    if (i + o.len > p.size()) return std::nullopt;
    if (o.code == 'q' || o.code == 'h') o.memo = static_cast<unsigned char>(p[i + 1]);
    if (o.code == 'r' || o.code == 'j') o.memo = le32(p, i + 1);
    ops.push_back(o);
    i += o.len;
  }
  return ops;
}

}  // namespace

std::optional<std::vector<char>> rewrite_memoized_ordered_dicts(const std::vector<char>& p) {
  const auto ops = tokenize(p);
  if (!ops) return std::nullopt;
  const std::vector<Op>& v = *ops;
  std::set<uint32_t> od_memo;  // memo slots holding the OrderedDict global (or, after, its dict)
  std::vector<char> out;
  out.reserve(p.size());
  auto copy = [&](const Op& o) { out.insert(out.end(), p.begin() + o.at, p.begin() + o.at + o.len); };
  auto empty_call = [&](size_t k) {  // ops k, k+1 are EMPTY_TUPLE, REDUCE: a call with no args
    return k + 1 < v.size() && v[k].code == ')' && v[k + 1].code == 'R';
  };
  for (size_t k = 0; k < v.size(); ++k) {
    const Op& o = v[k];
    const bool is_put = o.code == 'q' || o.code == 'r';
    const bool is_get = o.code == 'h' || o.code == 'j';
    if (o.ordered_dict_global) {
      // libtorch turns OrderedDict() into None (it expects one only as a tensor's backward
      // hooks); an empty plain dict is what the rest of the stream needs. The global's memo slot
      // then holds that dict, harmless as every later use of it is a GET + () call, rewritten too.
      size_t next = k + 1;
      std::optional<Op> put;
      if (next < v.size() && (v[next].code == 'q' || v[next].code == 'r')) put = v[next++];
      if (!empty_call(next)) return std::nullopt;  // OrderedDict with items as arguments
      out.push_back('}');
      if (put) {
        od_memo.insert(*put->memo);
        copy(*put);
      }
      k = next + 1;
      continue;
    }
    if (is_get && od_memo.count(*o.memo)) {
      if (!empty_call(k + 1)) return std::nullopt;
      out.push_back('}');
      k += 2;
      continue;
    }
    if (is_put && od_memo.count(*o.memo)) od_memo.erase(*o.memo);  // the slot is reused
    if (o.code == 'b') {
      // BUILD sets an OrderedDict's _metadata, which libtorch cannot apply to a dict (nor POP):
      // TUPLE2 keeps both, as (dict, state); unwrap_built_dicts() takes the dict back out.
      out.push_back(static_cast<char>(0x86));
      continue;
    }
    copy(o);
  }
  return out;
}

c10::IValue unwrap_built_dicts(const c10::IValue& v) {
  if (v.isTuple()) {
    const auto& e = v.toTupleRef().elements();
    if (e.size() == 2 && e[0].isGenericDict() && e[1].isGenericDict()) return unwrap_built_dicts(e[0]);
    return v;
  }
  if (!v.isGenericDict()) return v;
  auto d = v.toGenericDict();
  for (auto& kv : d) {
    if (kv.value().isTuple()) d.insert_or_assign(kv.key(), unwrap_built_dicts(kv.value()));
  }
  return d;
}

c10::IValue load_pickle_with_fixups(const std::string& path) {
  caffe2::serialize::PyTorchStreamReader reader(path);
  auto [ptr, size] = reader.getRecord("data.pkl");
  const char* bytes = static_cast<const char*>(ptr.get());
  const std::vector<char> pickle(bytes, bytes + size);
  std::optional<std::vector<char>> fixed = rewrite_memoized_ordered_dicts(pickle);
  TORCH_CHECK(fixed, path, ": the pickle holds opcodes the OrderedDict fix-up does not know");
  size_t pos = 0;
  auto read = [&](char* dst, size_t n) {
    const size_t k = std::min(n, fixed->size() - pos);
    std::memcpy(dst, fixed->data() + pos, k);
    pos += k;
    return k;
  };
  auto read_record = [&](const std::string& name) {
    return std::get<0>(reader.getRecord("data/" + name));
  };
  torch::jit::Unpickler unpickler(read, nullptr, nullptr, read_record, at::Device(at::kCPU));
  return unwrap_built_dicts(unpickler.parse_ivalue());
}

}  // namespace priormotion::engine
