#!/usr/bin/env bash
# What one lease of the GPU machine runs (docs/kernels.md, "Measuring"). Usage:
#   kernels/tools/device_session.sh test     # build for the GPU present, smoke run, GPU tests
#   kernels/tools/device_session.sh smoke    # the same without the GPU tests (which kinds run cleanly)
#   kernels/tools/device_session.sh bench    # the benchmark (+ config sweep, PDL on/off)
#   kernels/tools/device_session.sh profile  # Nsight Compute on a few representative launches
#   kernels/tools/device_session.sh all      # test, then bench, then profile
# Logs and the benchmark JSON go to $OUT (default /tmp/fq_out).
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
OUT="${OUT:-/tmp/fq_out}"
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 PYTHON="${PYTHON:-python3}"
mode="${1:-all}"
shift || true
if [[ "$mode" == test || "$mode" == all || "$mode" == smoke ]]; then
  nvidia-smi --query-gpu=name,compute_cap,driver_version,clocks.sm,clocks.mem --format=csv 2>&1 | tee "$OUT/gpu.txt"
  # A build carried from another machine with the same torch is used if it loads; else build.
  if "$PYTHON" -c "from fq import kernels; kernels.load(); print('carried build:', kernels.build_info())" 2>&1 \
      | tee "$OUT/build.log" | grep -q "carried build"; then
    cat "$OUT/build.log"
  else
    kernels/build.sh --jobs "$(nproc)" 2>&1 | tee "$OUT/build.log"
  fi
  [[ -f kernels/build/libfq_kernels.so ]] || exit 1
  # Smoke run first, the validated kinds together and each newer kind in its own process: a kind
  # that faults is left out of the tests and the sweep (FQ_GPU_SKIP_KINDS, $OUT/skip_kinds).
  timeout 90 "$PYTHON" tests/gpu/sanitize_kernels.py --kinds 1,2,3,5 2>&1 | tee "$OUT/smoke.log"
  grep -q "sanitize_kernels: ok" "$OUT/smoke.log" || { echo "SMOKE FAILED: stopping"; exit 1; }
  skip=""
  for k in 8 4 7 9 10 10w3 11; do  # 10w3: kind 10's three-consumer tiles, apart from its others
    timeout 60 "$PYTHON" tests/gpu/sanitize_kernels.py --kinds "$k" > "$OUT/smoke-kind$k.log" 2>&1
    if grep -q "sanitize_kernels: ok" "$OUT/smoke-kind$k.log"; then echo "smoke kind $k: ok"
    else
      echo "smoke kind $k: FAILED: $(grep -i error "$OUT/smoke-kind$k.log" | tail -1)"; skip="$skip${skip:+,}$k"
      command -v compute-sanitizer >/dev/null && timeout 90 compute-sanitizer --tool memcheck --print-limit 4 \
        "$PYTHON" tests/gpu/sanitize_kernels.py --kinds "$k" 2>&1 | grep -v "Host Frame" | head -30
    fi
  done
  echo "$skip" > "$OUT/skip_kinds"
  [[ "$mode" == smoke ]] || FQ_GPU_SKIP_KINDS="$skip" timeout "${TEST_TIMEOUT:-420}" "$PYTHON" -m pytest -q -p no:cacheprovider -rfEs --timeout 240 tests/gpu/test_kernels.py "$@" \
    2>&1 | tail -40 | tee "$OUT/tests.log"
fi
if [[ "$mode" == bench || "$mode" == all ]]; then
  skip="$(cat "$OUT/skip_kinds" 2>/dev/null)"
  timeout "${BENCH_TIMEOUT:-400}" "$PYTHON" -m fq.bench kernels --out "$OUT" --skip-kinds "$skip" \
    ${BENCH_ARGS:---sweep --pdl-ab} > "$OUT/bench.log" 2>&1
  grep -v '^{' "$OUT/bench.log" | grep -v "^sweep" | tail -75
fi
if [[ "$mode" == profile || "$mode" == all ]]; then
  # clocks as they are (METHOD.md); the cuBLAS kernels of the same shapes beside the fq ones
  timeout 240 ncu --clock-control none --section SpeedOfLight --section ComputeWorkloadAnalysis \
    --section MemoryWorkloadAnalysis --section Occupancy --section LaunchStats --section WarpStateStats \
    --section SchedulerStats -k "regex:skinny|wgmma|prologue|gemm|xmma|cutlass|sm90" \
    "$PYTHON" kernels/tools/profile_kernels.py > "$OUT/ncu.txt" 2>&1
  grep -E "^case|^cublas|  [a-z_0-9]*(kernel|gemm|xmma|cutlass)|Duration|DRAM Throughput|L2 Cache Throughput|Compute \(SM\) Throughput|Achieved Occupancy|Registers Per|Issue Slots Busy|No Eligible" \
    "$OUT/ncu.txt" | cut -c1-160 | head -200
fi
