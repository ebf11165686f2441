#!/usr/bin/env bash
# Regenerate the paper's tables and figures and the claim-by-claim report.
#
#   ./reproduce.sh                 # smoke tier (default): CPU only, embedded models, minutes
#   ./reproduce.sh gpu             # + build the kernels, kernel and policy latency benchmarks
#   ./reproduce.sh full            # + closed-loop campaigns (LIBERO, SimplerEnv, robosuite)
#   ./reproduce.sh --only 03       # one notebook (number, name or part of it); repeatable
#   options: --run-dir DIR (default build/reproduce), --no-pdf, --timeout SECONDS (per cell),
#            --jobs N (notebooks run at once; default one per CPU, at most 4),
#            --python PY (use this interpreter and its packages instead of creating .venv from
#            environment.lock, e.g. on a GPU machine whose image already has them)
#
# Outputs: executed notebooks in <run dir>/notebooks/, the report <run dir>/report.md (and .html,
# .json), LaTeX fragments in paper/generated/, figures in figures/ (SVG + PDF), and
# paper/results.pdf when a TeX installation is present. Steps that need what the machine lacks
# (GPU, checkpoints, simulator assets) are reported as skipped with the reason; they never
# make the run fail. The exit status is non-zero only if a notebook fails.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
ROOT="$PWD"

tier=smoke
only=()
run_dir="$ROOT/build/reproduce"
pdf=1
timeout=900
jobs=""
python_arg=""
while [[ $# -gt 0 ]]; do
  case "$1" in
    smoke|gpu|full) tier="$1"; shift ;;
    --tier) tier="$2"; shift 2 ;;
    --only) only+=("$2"); shift 2 ;;
    --run-dir) run_dir="$(mkdir -p "$2" && cd "$2" && pwd)"; shift 2 ;;
    --no-pdf) pdf=0; shift ;;
    --timeout) timeout="$2"; shift 2 ;;
    --jobs) jobs="$2"; shift 2 ;;
    --python) python_arg="$2"; shift 2 ;;
    -h|--help) sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "reproduce.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
case "$tier" in smoke|gpu|full) ;; *) echo "reproduce.sh: unknown tier '$tier' (smoke, gpu, full)" >&2; exit 2 ;; esac

t_start=$(date +%s)
say() { printf '[reproduce %s] %s\n' "$(date +%H:%M:%S)" "$*"; }
mkdir -p "$run_dir/logs"
SKIPPED=()
skip() { SKIPPED+=("$1"); say "skipped: $1"; }

say "tier $tier; run dir $run_dir"
if [[ -n "$python_arg" ]]; then
  py="$(command -v "$python_arg" || true)"
  [[ -x "$py" ]] || { echo "reproduce.sh: --python $python_arg: not an executable interpreter" >&2; exit 2; }
else
  py="$(tools/ensure_env.sh)"
fi
say "python: $py"
export FQ_TIER="$tier" FQ_RUN_DIR="$run_dir" HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 PYTHONHASHSEED=0
export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"

# step NAME LOGFILE COMMAND...: run one external step, keep its log, never abort the run.
step() {
  local name="$1" log="$2"; shift 2
  say "$name ..."
  local t0=$(date +%s) rc=0
  "$@" >"$log" 2>&1 || rc=$?
  if [[ $rc -eq 0 ]]; then
    say "$name: done in $(( $(date +%s) - t0 )) s (log $log)"
  else
    skip "$name: exit $rc, see $log ($(tail -n 1 "$log" | cut -c1-160))"
  fi
  return 0
}

has_gpu=0
if "$py" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then has_gpu=1; fi

if [[ "$tier" == gpu || "$tier" == full ]]; then
  if [[ $has_gpu -eq 0 ]]; then
    skip "gpu steps (kernel build, benchmarks): no CUDA device on this machine"
  else
    if [[ -x kernels/build.sh ]]; then
      step "build kernels (kernels/build.sh)" "$run_dir/logs/kernels_build.log" kernels/build.sh --python "$py"
    else
      skip "build kernels: kernels/build.sh is missing"
    fi
    if "$py" -c 'import fq.bench.kernels' 2>/dev/null; then
      step "kernel benchmark (python -m fq.bench kernels)" "$run_dir/logs/bench_kernels.log" \
        "$py" -m fq.bench kernels --out "$ROOT/results/bench"
    else
      skip "kernel benchmark: fq.bench.kernels is not importable"
    fi
    if "$py" -c 'import fq.bench.policy' 2>/dev/null; then
      for pol in groot_n17 pi05; do
        step "policy latency, $pol (python -m fq.bench policy)" "$run_dir/logs/bench_policy_$pol.log" \
          "$py" -m fq.bench policy --policy "$pol" --out "$ROOT/results/bench"
      done
    else
      skip "policy latency: fq.bench.policy is not importable"
    fi
  fi
fi

if [[ "$tier" == full ]]; then
  if "$py" -c 'import fq.campaign.__main__' 2>/dev/null; then
    # robosuite runs wherever MuJoCo does; P3 and SimplerEnv need assets, checkpoints and a GPU
    # (the campaign exits with status 2 and says what is missing when they are absent).
    step "campaign robosuite_lift" "$run_dir/logs/campaign_robosuite_lift.log" \
      "$py" -m fq.campaign run --campaign robosuite_lift --no-progress
    for ck in groot_n1.7_libero pi05_libero; do
      step "campaign P3 on $ck" "$run_dir/logs/campaign_P3_$ck.log" \
        "$py" -m fq.campaign run --campaign P3 --checkpoint "$ck" --no-progress
    done
    step "campaign simplerenv_bridge" "$run_dir/logs/campaign_simplerenv.log" \
      "$py" -m fq.campaign run --campaign simplerenv_bridge --checkpoint groot_n1.6_bridge --no-progress
  else
    skip "campaigns: fq.campaign is not importable"
  fi
fi

# The notebooks, side by side (each after those its header names), a line as each starts and ends.
args=(--tier "$tier" --run-dir "$run_dir" --timeout "$timeout")
if [[ -n "$jobs" ]]; then args+=(--jobs "$jobs"); fi
for o in "${only[@]+"${only[@]}"}"; do args+=(--only "$o"); done
nb_rc=0
"$py" -m fq.notebook_runner "${args[@]}" || nb_rc=$?

say "report ..."
"$py" -m fq.report --run-dir "$run_dir" --tier "$tier" | tee "$run_dir/logs/report.log"

if [[ $pdf -eq 1 ]]; then
  if command -v latexmk >/dev/null 2>&1; then
    step "paper/results.pdf (latexmk)" "$run_dir/logs/latex.log" \
      bash -c 'cd paper && latexmk -pdf -interaction=nonstopmode -halt-on-error results.tex'
  elif command -v pdflatex >/dev/null 2>&1; then
    step "paper/results.pdf (pdflatex)" "$run_dir/logs/latex.log" \
      bash -c 'cd paper && pdflatex -interaction=nonstopmode -halt-on-error results.tex && pdflatex -interaction=nonstopmode -halt-on-error results.tex'
  else
    skip "paper/results.pdf: no TeX installation (latexmk or pdflatex) found; the fragments are in paper/generated/"
  fi
fi

say "done in $(( $(date +%s) - t_start )) s: report $run_dir/report.md"
if [[ ${#SKIPPED[@]} -gt 0 ]]; then
  say "skipped steps:"
  for s in "${SKIPPED[@]}"; do printf '    - %s\n' "$s"; done
fi
exit $nb_rc
