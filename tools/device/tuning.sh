# Sourced by the device scripts (lease.sh, policy_bench.sh): loading the kernels, and keeping a
# dispatch table only where the extension accepts it.

# kernels.load() with the environment as it is (FQ_KERNEL_TUNING included)
kernels_load() { python3 -c "from fq import kernels; kernels.load()"; }

# accept_tuning LOG: keep FQ_KERNEL_TUNING (a named table, or unset: the shipped ones) where the
# extension installs it; a refused table would fail every kernel call after it, so set it off
# (the heuristic dispatch), saying why with LOG's last line. A build that does not load without
# any table is not the table's fault and is left to the caller. A table accepted once is not
# probed again (FQ_TUNING_ACCEPTED; lease.sh's parts share it).
accept_tuning() {
  local t="${FQ_KERNEL_TUNING-shipped}"
  [[ "$t" == off || "${FQ_TUNING_ACCEPTED:-}" == "$t" ]] && return 0
  FQ_KERNEL_TUNING=off kernels_load >/dev/null 2>&1 || return 0
  if kernels_load >"$1" 2>&1; then
    export FQ_TUNING_ACCEPTED="$t"
  else
    echo "dispatch table ${FQ_KERNEL_TUNING:-fq/kernel_tuning} refused ($(basename "$1"): $(tail -1 "$1"));" \
         "the kernels run with the heuristic dispatch"
    export FQ_KERNEL_TUNING=off
  fi
}

# shipped_table GPU_TXT DIR: the table collect_lease.py --ship-table files for the GPU that
# GPU_TXT names (a lease's gpu.txt), DIR/<device slug>.json, if it exists and holds that device's
# entries; else nothing
shipped_table() {
  python3 -c 'import sys
from pathlib import Path
sys.path.insert(0, "tools/device")
try:
    from collect_lease import device_name, device_slug, read_tuning
    dev = device_name(Path(sys.argv[1]).parent)
    table = Path(sys.argv[2]) / f"{device_slug(dev)}.json"
    print(table if table.is_file() and read_tuning(table)[0] == dev else "")
except Exception:  # no gpu.txt line, no table, or one that does not read: start empty
    print("")' "$1" "$2" 2>/dev/null
}
