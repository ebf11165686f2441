#!/usr/bin/env bash
# One lease of the GPU machine, most needed first. From the repository root, with .whl
# (tools/device/fetch_wheels.sh) and a build (kernels/build.sh --arch sm_90) carried:
#   FQ_COMMIT=<hash> tools/device/lease.sh [SECONDS]       (default 560)
# 1. the smoke run and the GPU tests (kernels/tools/device_session.sh test; PARTS with "smoke"
#    instead of "tests": the smoke run alone, so a kind that faults stays out of the sweep; TESTS_K: a
#    pytest -k selection of the GPU tests);
# 2. the dispatch-table sweep of the policies' GEMMs at their token counts, 50 and 41 first, then
#    the W4A16 modulation GEMVs (tools/device/tune_dispatch.sh -> tuning.json);
#    (merged into the table shipped for this GPU, if any: TABLE names another start; "mainsweep"
#    adds every configuration at the main table's 256 and 1024 tokens, for the automatic rules);
# 3. the policies' compiled BF16 and FQ W4A4 arms, run with that table (tools/device/policy_bench.sh;
#    POLICIES, default "groot_n17 pi05"). With "policy" in PARTS the sweeps leave the policies
#    the time their arms took on 2026-12-14 (POLICY_RESERVE_S overrides it), so a short lease
#    measures the policies with the heuristic dispatch rather than a table it has no time to use.
#    (PARTS with "reversed": the same arms again in the reverse order, on the warm caches);
# 4. (PARTS with "bench") the kernel benchmark's main table with that table installed;
# 5. (PARTS with "guards") the policies' compiled BF16 and W4A4 arms with --guards modules (GUARDS);
# 6. (PARTS with "layout") GR00T's backbone layout forward on the GPU (tests/gpu/test_layout_forward.py);
# 7. (PARTS with "stock") GR00T's compiled BF16 arm with lerobot's own backbone forward (--stock-forwards):
#    the layout forward's A/B, beside part 3's GR00T record.
# SWEEP_FLAGS (e.g. "--sweep-prologue": each configuration timed behind its prologue) go to every sweep.
# PARTS (default "tests sweep policy guards layout") picks the parts, SWEEP_MS (default "50 41 167 712") the token
# counts swept, most needed first (a short lease keeps the first ones; on the H100 on 2026-12-22 each took 11-16 s,
# and the largest gains over the automatic choice were at 167 and 712 tokens); TABLE names a dispatch table to
# start from (the sweep merges into a copy of it).
# The policies' compile caches: carry ".lease_in" (collect_lease.py puts them there) and each policy's
# first calls skip Inductor's work; the caches the policy part writes come back as $OUT/compile-*.bin,
# beside lease.tgz and not in it (files of at most 16 MB come back).
# Everything is written under $WORK (default /tmp/fq_lease) and packed into $OUT/lease.tgz every
# 10 s, so a call cut short still brings back what it measured. Back on the workstation,
# tools/device/collect_lease.py lease.tgz --commit <hash> [--ship-table] files it under results/bench.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
budget="${1:-560}"
OUT="${OUT:-/tmp/fq_out}"
WORK="${WORK:-/tmp/fq_lease}"
lease_out="$OUT"  # what comes back beside lease.tgz (the parts below run with their own OUT)
source tools/device/call.sh
call_begin "$WORK" 10
parts=" ${PARTS:-tests sweep policy guards layout} "
# the GPU's name for collect_lease.py, whatever the parts (the test and smoke parts rewrite it)
nvidia-smi --query-gpu=name,compute_cap,driver_version,clocks.sm,clocks.mem --format=csv > "$WORK/gpu.txt" 2>&1
policies="${POLICIES:-groot_n17 pi05}"
if [[ "$parts" == *" tests "* ]]; then
  OUT="$WORK" TEST_TIMEOUT=100 timeout 150 kernels/tools/device_session.sh test ${TESTS_K:+-k "$TESTS_K"}
  echo "tests done at $(( $(date +%s) - t0 ))s"
elif [[ "$parts" == *" smoke "* ]]; then  # the smoke run alone: a faulting kind stays out of the sweep
  OUT="$WORK" timeout 120 kernels/tools/device_session.sh smoke
  echo "smoke done at $(( $(date +%s) - t0 ))s"
fi
source tools/device/tuning.sh
table="$WORK/tuning.json"
if [[ -n "${TABLE:-}" && -s "$TABLE" ]]; then
  cp "$TABLE" "$table"
elif [[ ! -s "$table" && -s "$WORK/gpu.txt" ]]; then
  # the table shipped for this GPU (fq/kernel_tuning/, its "device" field): the sweeps merge into
  # it, so the policies, which then run with this one table, keep its entries
  shipped=$(shipped_table "$WORK/gpu.txt" fq/kernel_tuning)
  [[ -n "$shipped" ]] && cp "$shipped" "$table" && echo "sweeps merge into $shipped"
fi
# What the policy part needs, from the two arms' build, compile and first calls plus the timed ones
# on the H100 on 2026-12-14 (results/bench/policy-*-h100-2026-12-14*.json): pi0.5 about 200 s; GR00T
# N1.7 from cold caches on the H200 on 2026-12-20 more than 520 s (first compiled calls 207 s and
# 200 s: a 530 s budget ran out inside the second), 330 s with the first arm's caches warm.
policy_need() {
  local p s=0
  for p in $policies; do case "$p" in groot_n17) s=$(( s + 520 ));; *) s=$(( s + 200 ));; esac; done
  echo "$s"
}
reserve=0
[[ "$parts" == *" policy "* ]] && reserve="${POLICY_RESERVE_S:-$(policy_need)}"
# the reversed pass on warm caches: about 150 s a policy (both pi0.5 arms took 94 s, GR00T's 86 s on
# the H200 on 2026-12-21)
[[ "$parts" == *" reversed "* && -z "${POLICY_RESERVE_S:-}" ]] && reserve=$(( reserve + 150 * $(wc -w <<<"$policies") ))
sweep_left() { echo $(( $(left) - reserve )); }
# token counts most needed first (pi0.5's expert, then GR00T's DiT); a short lease drops them from
# the end until each of its sweep parts keeps 30 s
read -ra msa <<<"${SWEEP_MS:-50 41 167 712}"
while (( ${#msa[@]} > 1 && $(sweep_left) / (3 * ${#msa[@]}) < 30 )); do unset 'msa[-1]'; done
ms="${msa[*]}"
part=$(( $(sweep_left) / (3 * ${#msa[@]}) )); [[ $part -gt 80 ]] && part=80
if [[ "$parts" == *" sweep "* ]]; then
  if (( part >= 30 )); then
    OUT="$WORK" SKIP_KINDS="$(cat "$WORK/skip_kinds" 2>/dev/null)" PART_S=$part MS="$ms" tools/device/tune_dispatch.sh "$table"
    # the W4A16 modulation GEMVs (a few seconds of configurations) where the policies keep their time
    (( $(sweep_left) >= 40 )) && OUT="$WORK" PART_S=40 MS=w4a16 tools/device/tune_dispatch.sh "$table"
  else
    echo "sweep skipped: $(left)s left, ${reserve}s kept for the policies (POLICY_RESERVE_S)"
  fi
fi
# (PARTS with "mainsweep") every configuration at the main table's 256 and 1024 tokens, for the
# automatic rules above 64 tokens (no table entry: the benchmark's M are not the policies')
if [[ "$parts" == *" mainsweep "* && $(sweep_left) -ge 60 ]]; then
  timeout $(( $(sweep_left) - 10 )) python3 -m fq.bench kernels --no-rows --no-w4a16 --sweep --ms 256,1024 ${SWEEP_FLAGS:-} \
    --skip-kinds "$(cat "$WORK/skip_kinds" 2>/dev/null)" --out "$WORK/sweep-main" > "$WORK/sweep-main.log" 2>&1
  echo "main-shape sweep rc=$? at $(( $(date +%s) - t0 ))s"; grep '^sweep ' "$WORK/sweep-main.log"
fi
echo "sweeps done at $(( $(date +%s) - t0 ))s"
# the swept table where the extension accepts it (a refused one would fail every later part)
[[ -s "$table" ]] && export FQ_KERNEL_TUNING="$table"
accept_tuning "$WORK/tuning-load.log"
if [[ "$parts" == *" bench "* && $(left) -ge 60 ]]; then
  timeout $(( $(left) - 10 )) python3 -m fq.bench kernels --out "$WORK" --skip-kinds "$(cat "$WORK/skip_kinds" 2>/dev/null)" \
    > "$WORK/bench.log" 2>&1
  echo "bench rc=$? at $(( $(date +%s) - t0 ))s"; grep -v '^{' "$WORK/bench.log" | tail -70
fi
if [[ "$parts" == *" policy "* && $(left) -ge 120 ]]; then
  OUT="$WORK/policy" ARMS="${ARMS:-compiled_bf16,fq_w4a4}" BUDGET_S=$(( $(left) - 10 )) SHAPES=0 \
    COMPILE_CACHE_OUT="$lease_out" tools/device/policy_bench.sh $policies
fi
# 3b. (PARTS with "reversed") the policies' arms once more in the reverse order, on the compile caches
#     part 3 left warm, so the lease measures the order effect itself (docs/latency.md, 2026-12-21:
#     the arm timed second moved by up to 3 ms on pi0.5); filed as policy-<policy>-...-reversed.json
if [[ "$parts" == *" reversed "* && $(left) -ge 120 ]]; then
  rev=$(tr ',' '\n' <<<"${ARMS:-compiled_bf16,fq_w4a4}" | tac | paste -sd, -)
  OUT="$WORK/policy-reversed" ARMS="$rev" BUDGET_S=$(( $(left) - 10 )) SHAPES=0 COMPILE_CACHE_IN="$lease_out" \
    COMPILE_CACHE_OUT=/tmp/fq_cache_extra tools/device/policy_bench.sh $policies
fi
# 5. (PARTS with "guards", default) the policies' two arms again with Dynamo's guards filtered
#    (GUARDS, default "modules": none on the modules, the same for every arm; "tensors": tensor guards
#    only, which keeps the fq modules' buffers and drops the float weights' parameters), on
#    GUARDS_POLICIES (default: POLICIES), in the order GUARDS_ARMS (default compiled_bf16,fq_w4a4):
#    how much of each arm's host time per call is Dynamo's guard evaluation (docs/latency.md). It runs only on time the policies left (a second call on a warm
#    machine: PARTS="guards" or PARTS="policy guards")
if [[ "$parts" == *" guards "* && $(left) -ge 150 ]]; then
  OUT="$WORK/policy-guards" ARMS="${GUARDS_ARMS:-compiled_bf16,fq_w4a4}" BUDGET_S=$(( $(left) - 10 )) SHAPES=0 \
    COMPILE_CACHE_OUT=/tmp/fq_cache_extra EXTRA="--guards ${GUARDS:-modules}" tools/device/policy_bench.sh ${GUARDS_POLICIES:-$policies}
fi
# 6. (PARTS with "layout", default) the layout forward of GR00T's backbone against lerobot's on CUDA,
#    and compiled as one CUDA-graphed graph (the CPU twin runs in CI); with the time left only
if [[ "$parts" == *" layout "* && $(left) -ge 60 ]]; then
  timeout $(( $(left) - 10 )) python3 -m pytest -q -p no:cacheprovider -rfEs tests/gpu/test_layout_forward.py \
    > "$WORK/layout-tests.log" 2>&1
  echo "layout tests rc=$? at $(( $(date +%s) - t0 ))s"; tail -5 "$WORK/layout-tests.log"
fi
# 7. (PARTS with "stock") the A/B of the layout forward: compiled BF16 GR00T with lerobot's forward
if [[ "$parts" == *" stock "* && $(left) -ge 150 ]]; then
  OUT="$WORK/policy-stock" ARMS="${STOCK_ARMS:-compiled_bf16}" BUDGET_S=$(( $(left) - 10 )) SHAPES=0 \
    COMPILE_CACHE_OUT=/tmp/fq_cache_extra EXTRA="--stock-forwards" tools/device/policy_bench.sh groot_n17
fi
echo "lease done at $(( $(date +%s) - t0 ))s"
