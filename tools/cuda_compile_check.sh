#!/usr/bin/env bash
# Compile-checks CUDA sources (as C++17, as the GPU machine builds them) on a machine with nvcc but a CPU build of torch (no cuBLAS/cuSPARSE
# headers, no generated c10 CUDA macros): shims those headers, compiles each .cu to an object for
# sm_90, and syntax-checks each .cpp given (e.g. csrc/engine/cuda_graph.cpp) with
# PRIORMOTION_WITH_CUDA=1 against the CUDA toolkit's headers; links nothing. The real build and
# the tests run on the GPU machine.
set -euo pipefail
cd "$(dirname "$0")/.."
shim=$(mktemp -d)
trap 'rm -rf "$shim"' EXIT
mkdir -p "$shim/c10/cuda/impl"
for h in c10/cuda/impl/cuda_cmake_macros.h cusolver_common.h; do
  echo "#pragma once" > "$shim/$h"
done
# The handle and status types ATen's CUDA context headers name (enough for a syntax check).
printf '#pragma once\ntypedef struct cusparseContext* cusparseHandle_t;\n' > "$shim/cusparse.h"
printf '#pragma once\ntypedef struct cublasContext* cublasHandle_t;\ntypedef int cublasStatus_t;\n' > "$shim/cublas_v2.h"
printf '#pragma once\ntypedef struct cublasLtContext* cublasLtHandle_t;\n' > "$shim/cublasLt.h"
printf '#pragma once\ntypedef struct cusolverDnContext* cusolverDnHandle_t;\ntypedef int cusolverStatus_t;\n' > "$shim/cusolverDn.h"
CUDA_INC="$(dirname "$(dirname "$(readlink -f "$(command -v nvcc)")")")/include"
[ -f "$CUDA_INC/cuda.h" ] || CUDA_INC=/usr/local/cuda/include
T=$(python -c "import torch, os; print(os.path.dirname(torch.__file__))")
PY=$(python -c "import sysconfig; print(sysconfig.get_paths()['include'])")
# The flags torch's BuildExtension gives every .cu (no implicit half conversions, relaxed constexpr).
read -ra TORCH_NVCC <<< "$(python -c "from torch.utils import cpp_extension as c; print(' '.join(c.COMMON_NVCC_FLAGS))")"
files=("$@")
[ ${#files[@]} -gt 0 ] || mapfile -t files < <(ls csrc/ops/*/cuda/*.cu)
for f in "${files[@]}"; do
  echo "== $f"
  if [[ "$f" == *.cpp ]]; then
    g++ -std=c++17 -fsyntax-only -Wall -Wno-interference-size -DPRIORMOTION_WITH_CUDA=1 -Icsrc \
      -I"$shim" -I"$CUDA_INC" -I"$T/include" -I"$T/include/torch/csrc/api/include" -I"$PY" "$f" 2>&1 \
      | grep -E "error|warning" || true
    continue
  fi
  # (CHECK_ARCH=90a also defines PRIORMOTION_SM90A, as setup.py does for that target.)
  nvcc -c -std=c++17 -O3 -gencode=arch=compute_${CHECK_ARCH:-90},code=sm_${CHECK_ARCH:-90} "${TORCH_NVCC[@]}" \
    $([ "${CHECK_ARCH:-90}" = 90a ] && echo -DPRIORMOTION_SM90A=1) --resource-usage -Icsrc -I"$shim" \
    -I"$T/include" -I"$T/include/torch/csrc/api/include" -I"$PY" -o /dev/null "$f" 2>&1 \
    | grep -v "^$" | grep -E "error|ptxas info|Used|spill|warning" || true
done
