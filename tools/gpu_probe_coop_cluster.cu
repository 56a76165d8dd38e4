// SPDX-License-Identifier: Apache-2.0
// A probe for the SGRU rollout's next design (one grid barrier a step instead of two: each tile's
// pair of CTAs computes r on the tile's 1-pixel halo redundantly and trades its half of r * h
// through distributed shared memory, so the candidate needs no second grid-wide exchange). That
// design needs a kernel that is both cooperatively launched (all CTAs co-resident: the grid
// barrier) and launched in 2-CTA thread-block clusters (DSMEM, a hardware cluster barrier). This
// probe asks the device whether that launch works and whether the two barriers and a DSMEM
// exchange give the right data, at the rollout's grid (128 CTAs of 256 threads, ~160 KB of shared
// memory each), 20 rounds as 20 steps would.
//
//   nvcc -std=c++17 -O3 -arch=sm_90a -o /tmp/probe tools/gpu_probe_coop_cluster.cu && /tmp/probe
//
// Prints the occupancy query, the launch's error (if any), and whether every CTA read its peer's
// values in every round. Not part of the build.
#include <cooperative_groups.h>
#include <cuda_runtime.h>

#include <cstdio>
#include <vector>

namespace cg = cooperative_groups;

constexpr int kThreads = 256, kRounds = 20, kWords = 2048;  // 8 KB exchanged a round

__global__ void __cluster_dims__(2, 1, 1) probe_kernel(unsigned* barrier, int* errors) {
  extern __shared__ unsigned smem[];  // [kWords] this CTA's exchange buffer, then padding
  cg::cluster_group cluster = cg::this_cluster();
  const unsigned rank = cluster.block_rank(), peer = rank ^ 1u;
  unsigned* peer_buf = cluster.map_shared_rank(smem, peer);
  unsigned arrivals = 0;
  for (int round = 0; round < kRounds; ++round) {
    // Write this round's values into the peer's buffer, then the cluster barrier.
    for (int i = threadIdx.x; i < kWords; i += kThreads)
      peer_buf[i] = (blockIdx.x * 131u + round * 7u + i) ^ 0x5a5a5a5au;
    cluster.sync();
    // Our buffer now holds what the peer wrote: check it.
    const unsigned from = blockIdx.x ^ 1u;
    for (int i = threadIdx.x; i < kWords; i += kThreads)
      if (smem[i] != ((from * 131u + round * 7u + i) ^ 0x5a5a5a5au)) atomicAdd(errors, 1);
    cluster.sync();  // reads done before the next round's writes
    // A grid barrier (the rollout's: one counter, acquire poll).
    __syncthreads();
    if (threadIdx.x == 0) {
      __threadfence();
      atomicAdd(barrier, 1u);
      const unsigned target = ++arrivals * gridDim.x;
      unsigned seen;
      do {
        asm volatile("ld.acquire.gpu.global.u32 %0, [%1];" : "=r"(seen) : "l"(barrier) : "memory");
      } while (seen < target);
      __threadfence();
    }
    __syncthreads();
  }
}

int main() {
  cudaDeviceProp prop;
  cudaGetDeviceProperties(&prop, 0);
  const size_t smem = 160 * 1024;
  cudaFuncSetAttribute(probe_kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(smem));
  cudaLaunchConfig_t cfg = {};
  cfg.blockDim = dim3(kThreads);
  cfg.dynamicSmemBytes = smem;
  int clusters = 0;
  cudaLaunchAttribute occ_attr[1];
  occ_attr[0].id = cudaLaunchAttributeClusterDimension;
  occ_attr[0].val.clusterDim.x = 2;
  occ_attr[0].val.clusterDim.y = 1;
  occ_attr[0].val.clusterDim.z = 1;
  cfg.gridDim = dim3(128);
  cfg.attrs = occ_attr;
  cfg.numAttrs = 1;
  cudaError_t e = cudaOccupancyMaxActiveClusters(&clusters, probe_kernel, &cfg);
  std::printf("%s, %d SMs: at most %d co-resident 2-CTA clusters at %zu KB (%s)\n", prop.name,
              prop.multiProcessorCount, clusters, smem / 1024, cudaGetErrorString(e));
  unsigned* barrier;
  int* errors;
  cudaMalloc(&barrier, sizeof(unsigned));
  cudaMalloc(&errors, sizeof(int));
  // Cooperative at 128 CTAs and at the occupancy query's grid, then (the fallback if the driver
  // refuses a cooperative cluster launch) clusters alone at 128, whose grid barrier relies on the
  // grid fitting the device at once.
  const int grids[3] = {128, 2 * (clusters > 0 ? clusters : 64), 128};
  for (int run = 0; run < 3; ++run) {
    const bool cooperative = run < 2;
    cudaMemset(barrier, 0, sizeof(unsigned));
    cudaMemset(errors, 0, sizeof(int));
    cudaLaunchAttribute attr[1];
    attr[0].id = cudaLaunchAttributeCooperative;  // the cluster shape comes from __cluster_dims__
    attr[0].val.cooperative = 1;
    cfg.gridDim = dim3(grids[run]);
    cfg.attrs = attr;
    cfg.numAttrs = cooperative ? 1 : 0;
    e = cudaLaunchKernelEx(&cfg, probe_kernel, barrier, errors);
    const cudaError_t sync = cudaDeviceSynchronize();
    int host_errors = -1;
    cudaMemcpy(&host_errors, errors, sizeof(int), cudaMemcpyDeviceToHost);
    std::printf("%s2-CTA clusters, grid %d: launch %s, run %s, %d wrong words\n",
                cooperative ? "cooperative + " : "", grids[run], cudaGetErrorString(e),
                cudaGetErrorString(sync), host_errors);
    (void)cudaGetLastError();
  }
  return 0;
}
