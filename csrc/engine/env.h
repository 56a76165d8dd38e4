// SPDX-License-Identifier: Apache-2.0
// The engines' route switches: environment variables read at construction, for measurements and
// the A/B tests ("1" turns an opt-in path on, "0" a default one off).
#pragma once

#include <cstdlib>
#include <cstring>

namespace priormotion::engine {

// Whether environment variable `name` is set to exactly `value`.
inline bool env_is(const char* name, const char* value) {
  const char* v = std::getenv(name);
  return v != nullptr && std::strcmp(v, value) == 0;
}

}  // namespace priormotion::engine
