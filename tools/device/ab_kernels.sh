#!/usr/bin/env bash
# One GPU call that decides a kernel change: the smoke run, the kernel GPU tests (the slow skinny,
# W4A16 and sanitizer tests left out), then the kernel table timed with the library of each
# directory .lease_in/ab-<name>/ (a libfq_kernels.so built from another commit, its hash in
# COMMIT beside it) and with this checkout's build, back to back on the same GPU, and an Nsight
# Compute pass (kernels/tools/device_session.sh profile) with the time left. From the repository
# root, with .whl, the build and .lease_in carried:
#   FQ_COMMIT=<hash> OUT=... tools/device/ab_kernels.sh [SECONDS]     (default 480)
# AB_MS_<name> (e.g. AB_MS_mid=16,32,64) limits a library's table to those token counts; AB_TESTS
# replaces the tests' -k selection (a short call: the tests of the kernels that changed).
# Everything is written under $WORK (default /tmp/fq_ab) and packed into $OUT/lease.tgz every 15 s;
# tools/device/collect_lease.py files ab-<name>/kernels-*.json as kernels-<device>-<date>-ab-<name>.json;
# tools/device/compare_tables.py BASE NEW prints the ratios (the 2026-12-21 kind-10 rule, for one:
# results/bench/kernels-h200-2026-12-21.json against -21b.json, W4A4 GEMM 0.916 / 0.897 at 256 / 1024 tokens).
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
budget="${1:-480}"
OUT="${OUT:-/tmp/fq_out}"
W="${WORK:-/tmp/fq_ab}"
source tools/device/call.sh
call_begin "$W" 15
cap() { local l=$(( $(left) - ${2:-10} )); (( l > $1 )) && l=$1; echo "$l"; }  # a part's timeout
nvidia-smi --query-gpu=name,compute_cap,driver_version,clocks.sm,clocks.mem --format=csv | tee "$W/gpu.txt"
python3 -c "from fq import kernels; kernels.load(); print('build:', kernels.build_info())" 2>&1 | tail -1
timeout 60 python3 tests/gpu/sanitize_kernels.py --kinds 1,2,3,5,9,10 > "$W/smoke.log" 2>&1; tail -1 "$W/smoke.log"
timeout "$(cap 110)" python3 -m pytest -q -p no:cacheprovider -rfEs --timeout 100 tests/gpu/test_kernels.py \
  -k "${AB_TESTS:-not skinny and not w4a16 and not sanitizer}" 2>&1 | tail -30 | tee "$W/tests.log"
echo "tests done at $(( $(date +%s) - t0 ))s"
bench() {  # $1: output folder, then the benchmark's own arguments
  local d="$1"; shift
  mkdir -p "$d"
  timeout "$(cap 90)" python3 -m fq.bench kernels --out "$d" --no-w4a16 "$@" > "$d/bench.log" 2>&1
  echo "$(basename "$d") bench rc=$? at $(( $(date +%s) - t0 ))s"
}
libs=(); for d in .lease_in/ab-*/; do [[ -f "$d/libfq_kernels.so" ]] && libs+=("$(basename "$d")"); done
for name in "${libs[@]}" this; do
  (( $(left) >= 60 )) || { echo "no time for $name"; continue; }
  if [[ "$name" == this ]]; then bench "$W"
  else
    ms_var="AB_MS_${name#ab-}"; ms="${!ms_var:-}"
    FQ_KERNELS_LIB="$PWD/.lease_in/$name/libfq_kernels.so" FQ_COMMIT="$(cat ".lease_in/$name/COMMIT" 2>/dev/null)" \
      bench "$W/$name" ${ms:+--ms "$ms"}
  fi
done
grep -v '^{' "$W/bench.log" 2>/dev/null | tail -12
p=$(cap 200); (( p > 40 )) && OUT="$W" timeout "$p" kernels/tools/device_session.sh profile
echo "ab_kernels done at $(( $(date +%s) - t0 ))s"
