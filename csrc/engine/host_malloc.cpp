// SPDX-License-Identifier: Apache-2.0
#include "engine/host_malloc.h"

#include <mutex>

#if defined(__GLIBC__)
#include <malloc.h>
#endif

namespace priormotion::engine {
namespace {

constexpr int kTrimThreshold = 1 << 30;  // bytes of freed heap top kept before trimming

std::mutex& lock() {
  static std::mutex m;
  return m;
}
bool applied = false;

}  // namespace

bool retain_host_memory() {
#if defined(__GLIBC__)
  std::lock_guard<std::mutex> g(lock());
  if (applied) return true;
  // M_MMAP_MAX 0: no block gets its own mmap, so a freed block stays in the process (glibc still
  // maps memory for a thread arena's heap and for a request no heap can serve).
  // M_TRIM_THRESHOLD: setting it also stops glibc's dynamic threshold adjustment.
  applied = mallopt(M_MMAP_MAX, 0) == 1 && mallopt(M_TRIM_THRESHOLD, kTrimThreshold) == 1;
  return applied;
#else
  return false;
#endif
}

std::string host_malloc_state() {
#if defined(__GLIBC__)
  std::lock_guard<std::mutex> g(lock());
  if (applied) return "retain (glibc: M_MMAP_MAX 0, M_TRIM_THRESHOLD 1 GiB)";
  return "system (glibc defaults or the host's settings)";
#else
  return "system (not glibc: retain_host_memory() changes nothing)";
#endif
}

}  // namespace priormotion::engine
