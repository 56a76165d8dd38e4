// SPDX-License-Identifier: Apache-2.0
// The host allocator for repeated CPU frames.
//
// A CPU frame allocates and frees 50-120 MB of intermediates (batch 1). glibc serves blocks above
// its mmap threshold (128 KiB, raised up to 32 MiB as such blocks are freed) with fresh mmaps and
// trims freed memory off the heap top, so each frame page-faults its buffers back in: 12-30k minor
// faults a frame, 25% of a MotionNet bf16 frame on 2 cores. Keeping freed blocks in the process
// (as a caching allocator would) removes the faults.
//
// This is a process-wide setting of glibc's malloc, so the engine never applies it by itself: the
// Python runtime applies it for CPU devices unless told not to, and a C++ host calls it once at
// startup if it wants it (examples/cpp_host does).
#pragma once

#include <string>

namespace priormotion::engine {

// Heap allocations for every size (no per-block mmap) and 1 GiB of freed memory kept at the heap
// top before it is given back. Idempotent and thread-safe. Returns false where the C library is not
// glibc (nothing is changed there).
bool retain_host_memory();

// "retain" once retain_host_memory() has applied the settings in this process, "system" before (or
// where it cannot), plus what was set.
std::string host_malloc_state();

}  // namespace priormotion::engine
