#!/usr/bin/env bash
# Run the kit's test suite (CPU). Creates .venv from environment.lock first when it is missing.
# Extra arguments go to pytest, e.g. ./test.sh tests/test_quant.py -k zero
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
py="$(tools/ensure_env.sh)"
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" PYTHONHASHSEED=0
"$py" -m pytest -q -p no:cacheprovider --timeout=900 --durations=25 "$@"
