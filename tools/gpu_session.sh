#!/usr/bin/env bash
# One device-tool call: build with CUDA, then (MODE, default "test"):
#   test      every cuda-marked test in tests/, then the GPU proof scripts (CUDA == CPU, opcheck,
#             compile, CUDA graph, timings)
#   sanitize  compute-sanitizer memcheck and racecheck over the proof scripts' --sanitize mode
#   santests  compute-sanitizer ($SAN_TOOLS, default memcheck racecheck; more flags in $SAN_ARGS, e.g.
#             "--kernel-name kns=mark_mapped" to check one kernel of a whole frame) over the CUDA cases of $SAN_TESTS (else
#             $TESTS; -k $SAN_K,
#             default "not bad_inputs and not opcheck": those cases raise or trace, no kernels)
#   bench     the kernel benchmark suite and the frame benchmarks
#   e2e       bench/bench_e2e.py with $E2E_ARGS (its own --json under bench/out), JSON copied to $OUT;
#             e2e_full.log grows line by line (autotune tables dropped), e2e.log holds the tails
#   profile   tools/gpu_profile_engines.py (an engine frame's kernels by GPU time), $PROFILE_ARGS
#   breakdown tools/gpu_e2e_breakdown.py (an end-to-end frame's host time), both models, batch 1, 8
#             ($BREAKDOWN_MODELS, $BREAKDOWN_BATCHES; more flags in $BREAKDOWN_ARGS)
#   kbench    bench_kernels.py --quick --graphs over $KBENCH_OPS ($KBENCH_DTYPES, default fp16), once
#             per environment of $KBENCH_ENVS (';'-separated, "default" = as is), kbench.log
#   envab     bench_e2e.py ($ENVAB_ARGS, default PriorMotion fp16 b1, 300 frames) in one process per
#             environment of $ENVAB_ENVS (';'-separated, e.g. "default;PRIORMOTION_FSD_FUSED=0"),
#             $ENVAB_ROUNDS (default 2) rounds; a table of the frame and graph-replay medians, envab.log
#   ncu       Nsight Compute over one launch of $NCU_KERNEL (regex, default the stem) in
#             $NCU_SCRIPT (default tools/gpu_ncu_fused.py): details + hottest SASS, ncu.txt
#   routeab   tools/gpu_route_ab.py over $ROUTEAB_ENVS (';'-separated, e.g. "default;PRIORMOTION_X=1")
#             and $ROUTEAB_ARGS (e.g. --model motionnet --rounds 8): one engine per environment in
#             ONE process, rounds of graph replays in turn (no process-to-process spread),
#             routeab.log and routeab.json
#   ab        bench_e2e.py with $AB_ARGS in alternating processes, $AB_ROUNDS (default 2) rounds of
#             the default environment then $AB_ENV (e.g. "PRIORMOTION_STAGING=points"); the
#             first process also runs $AB_FIRST_IMPLS (e.g. the eager baseline); JSON to $OUT
# Several modes: MODE="test sanitize". Logs land in $OUT (at most 8 files come back, so logs are
# grouped). Needs .fixtures/ (a copy of ../shared's conformance/ and data/) and .whl/ (wheels, used
# only where a package is missing).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/pmrt-out}; mkdir -p "$OUT"
MODE=${MODE:-test}
export PYTHONUNBUFFERED=1 MAX_JOBS=16 PRIORMOTION_SHARED=$PWD/.fixtures
# Inductor's caches (compiled graphs, max-autotune's timings) in an ignored folder of the tree, which
# a warm machine keeps between calls: a cold PriorMotion max-autotune compile (> 480 s) can then be
# finished by a second call instead of starting over.
export TORCHINDUCTOR_CACHE_DIR=${TORCHINDUCTOR_CACHE_DIR:-$PWD/build/inductor_cache}
{ nvidia-smi; python -c "import torch; print(torch.__version__, torch.version.cuda)"; nvcc --version | tail -1; git log --oneline -1; lscpu | head -24; } > "$OUT/env.txt" 2>&1
# The wheels only where pytest is missing: over an installed pytest they break its plugins.
python -c "import pytest" 2>/dev/null || { python -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl && export PYTHONPATH=/tmp/site; }
t0=$(date +%s)
# A warm machine keeps ignored build outputs between calls: rebuild only when the sources changed.
stamp=$(cat setup.py $(find csrc -type f | sort) | sha1sum | cut -c1-16)
if [ "$(cat build/.cuda_stamp 2>/dev/null)" = "$stamp" ] && python -c "import priormotion_rt._C as c; assert c.build_info()['with_cuda']" 2>/dev/null; then
  echo "build: sources unchanged since the last CUDA build on this machine ($stamp), not rebuilt"
else
  TORCH_CUDA_ARCH_LIST=9.0 PRIORMOTION_CUDA_ARCHS=90a PRIORMOTION_CUDA=1 python -m pip install --no-build-isolation --no-deps -e . > "$OUT/build.log" 2>&1 || { tail -60 "$OUT/build.log"; exit 1; }
  mkdir -p build && echo "$stamp" > build/.cuda_stamp
  echo "build: $(( $(date +%s) - t0 )) s"; grep "priormotion-rt build" "$OUT/build.log"
fi
CHECKS=${CHECKS:-"tools/gpu_check_ops.py tools/gpu_check_window_attention.py tools/gpu_check_sgru.py tools/gpu_check_engine.py"}
if [[ " $MODE " == *" test "* ]]; then
  timeout ${TEST_TIMEOUT:-240} python -m pytest -q -m cuda -p no:cacheprovider ${TESTS:-tests} 2>&1 | tee "$OUT/pytest_cuda.log" | tail -25
  [ -n "${NO_CHECKS:-}" ] || for c in $CHECKS; do
    echo "== $c"; timeout ${CHECK_TIMEOUT:-120} python $c 2>&1 | grep -v "^\[PASS\]"
  done 2>&1 | tee "$OUT/gpu_checks.log"
fi
if [[ " $MODE " == *" bench "* ]]; then
  [ -f tools/gpu_bench.sh ] && timeout ${BENCH_TIMEOUT:-300} bash tools/gpu_bench.sh 2>&1 | tail -80
  [ -n "${FRAMES:-}" ] && for prec in fp32 fp16; do
    timeout 120 priormotion-rt bench --device cuda --precision $prec --repeats 50 --json "$OUT/frame_cuda_$prec.json" 2>&1 | tail -6
  done
fi
if [[ " $MODE " == *" e2e "* ]]; then
  mkdir -p bench/out
  IFS=';' read -ra parts <<< "${E2E_ARGS:---no-compile --json bench/out/e2e_eager.json}"
  for a in "${parts[@]}"; do
    echo "== bench_e2e $a"
    # Every line but Inductor's autotuning tables also goes to e2e_full.log as it comes, so a run
    # killed by its limit (a cold max-autotune compile) still says how far it got (session 31).
    timeout ${E2E_TIMEOUT:-540} python bench/bench_e2e.py --device cuda $a 2>&1 \
      | grep --line-buffered -v -E "AUTOTUNE|^ *triton_|^strides:|^dtypes:" \
      | tee -a "$OUT/e2e_full.log" | tail -${E2E_TAIL:-40}
  done 2>&1 | tee -a "$OUT/e2e.log"
  cp bench/out/e2e_*.json "$OUT/" 2>/dev/null
fi
if [[ " $MODE " == *" kbench "* ]]; then
  IFS=';' read -ra kenvs <<< "${KBENCH_ENVS:-default}"
  for e in "${kenvs[@]}"; do
    envs=(); [ "$e" = default ] || read -ra envs <<< "$e"
    echo "== kernels under ${e}"
    env "${envs[@]}" timeout ${KBENCH_TIMEOUT:-90} python bench/bench_kernels.py --device cuda \
      --ops "${KBENCH_OPS:?MODE=kbench needs KBENCH_OPS}" --dtypes "${KBENCH_DTYPES:-fp16}" --quick --graphs 2>&1 |
      grep -E "^==|^  impl|^  [a-z_]+ " | grep -v "torch_compile"
  done 2>&1 | tee "$OUT/kbench.log"
fi
if [[ " $MODE " == *" envab "* ]]; then
  IFS=';' read -ra aenvs <<< "${ENVAB_ENVS:?MODE=envab needs ENVAB_ENVS}"
  rm -rf /tmp/envab; mkdir -p /tmp/envab  # a fresh table: no rows of an earlier call's rounds
  for ((r = 1; r <= ${ENVAB_ROUNDS:-2}; r++)); do
    for i in "${!aenvs[@]}"; do
      e=${aenvs[$i]}; envs=(); [ "$e" = default ] || read -ra envs <<< "$e"
      env "${envs[@]}" timeout ${ENVAB_TIMEOUT:-60} python bench/bench_e2e.py --device cuda \
        ${ENVAB_ARGS:---models priormotion --batches 1 --frames 300} --impls ours_fp16 --no-compile \
        --json "/tmp/envab/$r-$i.json" > /dev/null 2>&1 || echo "round $r, ${e}: failed"
    done
  done
  python - "${ENVAB_ENVS}" <<'PY' 2>&1 | tee "$OUT/envab.log"
import glob, json, os, sys
envs = sys.argv[1].split(";")
print(f"{'environment':48s} {'frame':<18s} round: median ms (graph replay)")
for i, e in enumerate(envs):
    for f in sorted(glob.glob(f"/tmp/envab/*-{i}.json")):
        rows = {(r["name"], r.get("stage")): r["median_ms"] for r in json.load(open(f)) if "median_ms" in r}
        for (name, stage), ms in sorted(rows.items(), key=str):
            if stage is None:
                rep = rows.get((name, "frame"))
                print(f"{e:48s} {name:<18s} {os.path.basename(f)[0]}: {ms:.4f} ({rep:.4f})" if rep else
                      f"{e:48s} {name:<18s} {os.path.basename(f)[0]}: {ms:.4f}")
PY
fi
if [[ " $MODE " == *" routeab "* ]]; then
  timeout ${ROUTEAB_TIMEOUT:-240} python tools/gpu_route_ab.py --envs "${ROUTEAB_ENVS:?MODE=routeab needs ROUTEAB_ENVS}" \
    ${ROUTEAB_ARGS:-} --json "$OUT/routeab.json" 2>&1 | grep -v Warning | tee "$OUT/routeab.log"
fi
if [[ " $MODE " == *" ab "* ]]; then
  for ((r = 1; r <= ${AB_ROUNDS:-2}; r++)); do
    for side in A B; do
      impls=${AB_IMPLS:-ours_fp16}; [ $r$side = 1A ] && [ -n "${AB_FIRST_IMPLS:-}" ] && impls=$impls,$AB_FIRST_IMPLS
      envs=(); [ $side = B ] && read -ra envs <<< "${AB_ENV:?MODE=ab needs AB_ENV}"
      echo "== round $r side $side (${envs[*]:-default}): $impls"
      env "${envs[@]}" timeout ${AB_TIMEOUT:-120} python bench/bench_e2e.py --device cuda ${AB_ARGS:-} \
        --impls $impls --no-compile --json "$OUT/ab-$side-$r.json" 2>&1 | grep -vi warn | tail -${AB_TAIL:-12}
    done
  done 2>&1 | tee "$OUT/ab.log"
  # One file back (the device returns at most 8): {"A-1": records, "B-1": ..., "env_B": AB_ENV}.
  python - "$OUT" "${AB_ENV}" <<'PY'
import glob, json, os, sys
out, merged = sys.argv[1], {"env_B": sys.argv[2]}
for f in sorted(glob.glob(os.path.join(out, "ab-*.json"))):
    merged[os.path.basename(f)[3:-5]] = json.load(open(f))
    os.remove(f)
json.dump(merged, open(os.path.join(out, "ab.json"), "w"), indent=1)
PY
fi
if [[ " $MODE " == *" profile "* ]]; then
  timeout ${PROFILE_TIMEOUT:-120} python tools/gpu_profile_engines.py ${PROFILE_ARGS:-} 2>&1 | tee "$OUT/profile.txt" | grep -E "^==|^report|^ +[0-9.]+ +[0-9.]+ +[0-9]+ " | head -${PROFILE_TAIL:-40}
fi
if [[ " $MODE " == *" breakdown "* ]]; then
  for m in ${BREAKDOWN_MODELS:-motionnet priormotion}; do
    for b in ${BREAKDOWN_BATCHES:-1 8}; do
      timeout ${BREAKDOWN_TIMEOUT:-120} python tools/gpu_e2e_breakdown.py --model $m --batch $b --threads 16,4,1 ${BREAKDOWN_ARGS:-}
    done
  done 2>&1 | tee "$OUT/breakdown.log" | grep -v Warning
fi
if [[ " $MODE " == *" ncu "* ]]; then
  # One launch of $NCU_KERNEL (a regex; default the stem) under Nsight Compute: the scheduler and
  # warp-state sections, then its hottest SASS by stall samples (tools/ncu_sass_top.py); one file.
  timeout ${NCU_TIMEOUT:-150} ncu --kernel-name "regex:${NCU_KERNEL:-occupancy_stem_kernel}" --launch-skip 3 \
    --launch-count 1 --section SpeedOfLight --section Occupancy --section SchedulerStats \
    --section WarpStateStats --section InstructionStats --section SourceCounters -f -o /tmp/ncu_one \
    python ${NCU_SCRIPT:-tools/gpu_ncu_fused.py} > /tmp/ncu_run.log 2>&1 || tail -20 /tmp/ncu_run.log
  { ncu -i /tmp/ncu_one.ncu-rep --page details
    ncu -i /tmp/ncu_one.ncu-rep --page source --print-source sass --csv > /tmp/ncu_sass.csv
    python tools/ncu_sass_top.py /tmp/ncu_sass.csv ${NCU_TOP:-60}; } > "$OUT/ncu.txt" 2>&1
  grep -E "Duration|Issued Ipc|Warp Cycles Per Issued|Achieved Occupancy|Executed Instructions  " "$OUT/ncu.txt" | head -12
fi
# The sanitizer runs last: it is the slowest, and a call that runs out of time keeps the rest.
if [[ " $MODE " == *" sanitize "* ]]; then
  for tool in memcheck racecheck; do
    for c in $CHECKS; do
      timeout ${SAN_TIMEOUT:-150} compute-sanitizer --tool $tool --error-exitcode 3 python $c --sanitize > /tmp/san.log 2>&1
      echo "compute-sanitizer $tool $c: exit $? ($(grep -c FAIL /tmp/san.log) FAIL lines; $(grep -E 'ERROR SUMMARY|RACECHECK SUMMARY' /tmp/san.log | tail -1))"
      grep -E "Invalid|Race|hazard|FAIL" /tmp/san.log | head -20
    done
  done 2>&1 | tee "$OUT/sanitizer.log"
fi
if [[ " $MODE " == *" santests "* ]]; then
  for tool in ${SAN_TOOLS:-memcheck racecheck}; do
    timeout ${SAN_TIMEOUT:-150} compute-sanitizer --tool $tool --error-exitcode 3 ${SAN_ARGS:-} python -m pytest -q -m cuda \
      -p no:cacheprovider ${SAN_TESTS:-${TESTS:-tests}} -k "${SAN_K:-not bad_inputs and not opcheck}" > /tmp/san.log 2>&1
    echo "compute-sanitizer $tool over ${SAN_TESTS:-${TESTS:-tests}}: exit $? ($(grep -E 'ERROR SUMMARY|RACECHECK SUMMARY' /tmp/san.log | tail -1); $(grep -E '[0-9]+ (passed|failed|errors?)' /tmp/san.log | tail -1))"
    grep -E "Invalid|Race|hazard" /tmp/san.log | head -20
  done 2>&1 | tee "$OUT/sanitizer_tests.log"
fi
exit 0
