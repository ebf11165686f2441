#!/usr/bin/env bash
# On the GPU machine, from the repository root (wheels installed, PYTHONPATH set):
#   tools/device/tune_dispatch.sh TABLE.json
# Sweeps the kernel configurations of the policies' quantized GEMMs at the token counts the
# policies run (docs/latency.md: GR00T N1.7's DiT at 41 tokens and its language model at 167,
# pi0.5's expert at 50 and its prefix at 712) and merges the configurations that beat the
# heuristic dispatch into TABLE.json (python -m fq.bench kernels --sweep --tune-out; the
# per-record log lines keep what a cut-short run measured). Logs go to $OUT; SKIP_KINDS (kinds
# the smoke run saw fault), PART_S (seconds per sweep, default 120) and MS (the token counts to
# sweep, default "41 50 167 712"; the word w4a16 adds the W4A16 modulation GEMVs at 1-8 tokens)
# and SWEEP_FLAGS (more flags of the sweeps, e.g. --sweep-prologue) may be set. The table is rewritten after every shape.
set -uo pipefail
table="${1:?usage: tools/device/tune_dispatch.sh TABLE.json}"
OUT="${OUT:-/tmp/fq_out}"
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
sweeps=(
  "41 n17.dit.qkv,n17.dit.ff_up,n17.dit.ff_down,1536x1536"
  "50 pi05.exp.gateup,pi05.exp.down,1024x2560,2048x1024"
  "167 2048x2048,2048x4096,2048x12288,6144x2048,2048x49152"
  "712 2048x2048,2048x2560,pi05.llm.gateup,pi05.llm.down"
)
for s in "${sweeps[@]}"; do
  m="${s%% *}"; shapes="${s#* }"
  [[ " ${MS:-41 50 167 712} " == *" $m "* ]] || continue
  t0=$(date +%s)
  timeout "${PART_S:-120}" python3 -m fq.bench kernels --no-rows --no-w4a16 --sweep --tune-out "$table" ${SWEEP_FLAGS:-} \
    --skip-kinds "${SKIP_KINDS:-}" --shapes "$shapes" --ms "$m" --out "$OUT/sweep-m$m" > "$OUT/sweep-m$m.log" 2>&1
  echo "sweep M=$m rc=$? $(( $(date +%s) - t0 ))s"
  grep '^sweep \|^tuned\|^dispatch table' "$OUT/sweep-m$m.log"
done
if [[ " ${MS:-} " == *" w4a16 "* ]]; then
  t0=$(date +%s)
  timeout "${PART_S:-120}" python3 -m fq.bench kernels --no-rows --no-w4a16 --sweep-w4a16 --tune-out "$table" \
    --out "$OUT/sweep-w4a16" > "$OUT/sweep-w4a16.log" 2>&1
  echo "sweep W4A16 rc=$? $(( $(date +%s) - t0 ))s"
  grep '^sweep \|^tuned\|^dispatch table' "$OUT/sweep-w4a16.log"
fi
