# SPDX-License-Identifier: Apache-2.0
# The op library for C++ hosts, built against libtorch:
#   cmake -S . -B build -DCMAKE_PREFIX_PATH="$(python -c 'import torch; print(torch.utils.cmake_prefix_path)')"
#   cmake --build build -j2 && ctest --test-dir build
# A host links PriorMotionRT::ops and includes <ops/ops.h>; the op registrations run when the shared
# library loads (it is linked with --no-as-needed so the linker cannot drop it).
cmake_minimum_required(VERSION 3.18)
project(PriorMotionRT VERSION 0.1.0 LANGUAGES CXX)

option(PRIORMOTION_CUDA "Build the CUDA kernels (needs a CUDA build of libtorch)" OFF)
option(PRIORMOTION_BUILD_TESTS "Build the C++ smoke test" ON)
set(CMAKE_CXX_STANDARD 20)  # what torch >= 2.10 headers need; older torch builds with it too
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()
if(PRIORMOTION_CUDA)
  enable_language(CUDA)
endif()

find_package(Torch REQUIRED)
find_package(OpenMP REQUIRED COMPONENTS CXX)

file(GLOB OP_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/csrc/ops/*/*.cpp
     ${CMAKE_CURRENT_SOURCE_DIR}/csrc/ops/*/cpu/*.cpp ${CMAKE_CURRENT_SOURCE_DIR}/csrc/engine/*.cpp)
if(PRIORMOTION_CUDA)
  file(GLOB OP_CUDA_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/csrc/ops/*/cuda/*.cu
       ${CMAKE_CURRENT_SOURCE_DIR}/csrc/engine/*.cu)
  list(APPEND OP_SOURCES ${OP_CUDA_SOURCES})
endif()

add_library(priormotion_ops SHARED ${OP_SOURCES})
add_library(PriorMotionRT::ops ALIAS priormotion_ops)
# Installed hosts see the same name as in-tree ones: PriorMotionRT::ops.
set_target_properties(priormotion_ops PROPERTIES EXPORT_NAME ops)
target_include_directories(priormotion_ops PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/csrc> $<INSTALL_INTERFACE:include/priormotion_rt>)
target_compile_definitions(priormotion_ops PRIVATE PRIORMOTION_WITH_CUDA=$<BOOL:${PRIORMOTION_CUDA}>)
# Hopper's wgmma kernels (engine/conv3x3_wgmma.h) only where the build targets sm_90a, which torch's
# CMake takes from TORCH_CUDA_ARCH_LIST (e.g. "8.0;9.0a"); without it their route stays off.
if(PRIORMOTION_CUDA AND ("${TORCH_CUDA_ARCH_LIST}" MATCHES "9\\.0a" OR "$ENV{TORCH_CUDA_ARCH_LIST}" MATCHES "9\\.0a"))
  target_compile_definitions(priormotion_ops PRIVATE PRIORMOTION_SM90A=1)
endif()
# NB: OpenMP at compile time only: at::parallel_for's pragma must be compiled in, and its symbols
# resolve against the libgomp libtorch already links (two OpenMP runtimes would fight over threads).
target_compile_options(priormotion_ops PRIVATE $<$<COMPILE_LANGUAGE:CXX>:${OpenMP_CXX_FLAGS} -O3 -Wall>)
target_link_libraries(priormotion_ops PUBLIC ${TORCH_LIBRARIES})
target_link_options(priormotion_ops INTERFACE "LINKER:--no-as-needed")

if(PRIORMOTION_BUILD_TESTS)
  enable_testing()
  add_executable(priormotion_ops_smoke tests/cpp/ops_smoke.cpp)
  target_link_libraries(priormotion_ops_smoke PRIVATE PriorMotionRT::ops)
  add_test(NAME priormotion_ops_smoke COMMAND priormotion_ops_smoke)
  # The engine from a checkpoint file, no Python in the process; .ci/run writes a random-weight
  # MotionNet checkpoint there first (exit 77 = skipped when it is absent).
  add_executable(priormotion_engine_smoke tests/cpp/engine_smoke.cpp)
  target_link_libraries(priormotion_engine_smoke PRIVATE PriorMotionRT::ops)
  add_test(NAME priormotion_engine_smoke
           COMMAND priormotion_engine_smoke ${CMAKE_CURRENT_BINARY_DIR}/motionnet_random.pth)
  set_tests_properties(priormotion_engine_smoke PROPERTIES SKIP_RETURN_CODE 77)
  # PriorMotion from a priormotion-rt checkpoint file (ckpt.save_priormotion), skipped when absent.
  add_executable(priormotion_pm_engine_smoke tests/cpp/priormotion_engine_smoke.cpp)
  target_link_libraries(priormotion_pm_engine_smoke PRIVATE PriorMotionRT::ops)
  add_test(NAME priormotion_pm_engine_smoke
           COMMAND priormotion_pm_engine_smoke ${CMAKE_CURRENT_BINARY_DIR}/priormotion_random.pth)
  set_tests_properties(priormotion_pm_engine_smoke PROPERTIES SKIP_RETURN_CODE 77)
endif()

include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
install(TARGETS priormotion_ops EXPORT PriorMotionRTTargets LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR})
install(FILES csrc/ops/ops.h DESTINATION include/priormotion_rt/ops)
install(FILES csrc/engine/motionnet_engine.h csrc/engine/packed_conv.h csrc/engine/state_dict.h
              csrc/engine/cuda_graph.h csrc/engine/point_staging.h csrc/engine/priormotion_engine.h
              csrc/engine/host_malloc.h
        DESTINATION include/priormotion_rt/engine)
install(EXPORT PriorMotionRTTargets NAMESPACE PriorMotionRT:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/PriorMotionRT)
configure_package_config_file(cmake/PriorMotionRTConfig.cmake.in
  ${CMAKE_CURRENT_BINARY_DIR}/PriorMotionRTConfig.cmake INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/PriorMotionRT)
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/PriorMotionRTConfigVersion.cmake
  COMPATIBILITY SameMinorVersion)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/PriorMotionRTConfig.cmake
  ${CMAKE_CURRENT_BINARY_DIR}/PriorMotionRTConfigVersion.cmake DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/PriorMotionRT)
