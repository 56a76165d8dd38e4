#!/usr/bin/env bash
# Syntax-checks every C++ source under csrc/ as C++17. The GPU machine's torch (2.11) builds the
# extension with -std=c++17 while this machine's (2.13) uses C++20, so a C++20-only construct
# builds here and breaks the device build (session 18: a requires-expression cost a device call).
# CI runs this; run it before a device call. Needs the venv (torch's include paths).
set -euo pipefail
cd "$(dirname "$0")/.."
inc=$(python -c "import torch.utils.cpp_extension as c; print(' '.join('-I' + p for p in c.include_paths()))")
py=$(python -c "import sysconfig; print(sysconfig.get_paths()['include'])")
# The CPU build's switch (PRIORMOTION_WITH_CUDA=0); tools/cuda_compile_check.sh covers the CUDA-only
# host code. Two files at a time.
check() {  # file
  local log; log=$(mktemp)
  if ! g++ -std=c++17 -fsyntax-only -fopenmp -w $inc -I"$py" -Icsrc -DPRIORMOTION_WITH_CUDA=0 "$1" 2> "$log"; then
    echo "C++17 (CPU build): $1"; grep -m5 error "$log"; rm -f "$log"; return 1
  fi
  rm -f "$log"
}
export -f check; export inc py
if find csrc -name '*.cpp' | sort | xargs -P 2 -I{} bash -c 'check {}'; then
  echo "C++17: every csrc/*.cpp parses"
else
  exit 1
fi
