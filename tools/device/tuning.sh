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

# shipped_table GPU_TXT DIR: the table in DIR whose "device" is the GPU named in GPU_TXT (the
# nvidia-smi csv device_session.sh writes: a header, then name, ...), or nothing
shipped_table() {
  python3 -c 'import glob, json, os, sys
rows = [l.split(",")[0].strip() for l in open(sys.argv[1]) if l.strip() and not l.startswith("name")]
tables = sorted(glob.glob(os.path.join(sys.argv[2], "*.json")))
print(next((f for f in tables if rows and json.load(open(f)).get("device") == rows[0]), ""))' "$1" "$2" 2>/dev/null
}
