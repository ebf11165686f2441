#!/usr/bin/env bash
# Create (or refresh) the kit's virtual environment from environment.lock.
# Idempotent: does nothing when .venv already matches the lock. Prints the interpreter path last.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${FQ_VENV:-$root/.venv}"
lock="$root/environment.lock"
stamp="$venv/.fq-lock-sha256"
want="$(sha256sum "$lock" | cut -d' ' -f1)"

if [ -x "$venv/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  echo "$venv/bin/python"; exit 0
fi

find_python() {
  for c in "${FQ_PYTHON:-}" python3.12 "$(command -v pyenv >/dev/null 2>&1 && echo "$(pyenv root)/versions/3.12.1/bin/python3.12")" \
           "$HOME/.pyenv/versions/3.12.1/bin/python3.12"; do
    [ -n "$c" ] || continue
    if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then
      command -v "$c"; return 0
    fi
  done
  return 1
}
py="$(find_python)" || { echo "ensure_env: Python 3.12 not found (set FQ_PYTHON=/path/to/python3.12)" >&2; exit 1; }

echo "ensure_env: creating $venv from environment.lock with $py (about a minute on first run)" >&2
rm -rf "$venv"
"$py" -m venv "$venv"
# The lock's ~200 wheels (torch's CUDA libraries alone are gigabytes) go in through uv, pinned in
# the lock itself: it downloads and unpacks in parallel, about ten times faster than pip here.
# pip stays in the venv (for users, and for the editable install and the check below). uv reads
# pip's index settings as pip has them (environment or pip.conf); where uv cannot be installed or
# its install fails, pip installs the lock instead, and says so.
uv_pin="$(grep -E '^uv==' "$lock" || true)"
pipcfg() { "$venv/bin/python" -m pip config get "global.$1" 2>/dev/null || true; }
uv_env=()
for pair in "index-url UV_INDEX_URL PIP_INDEX_URL" "extra-index-url UV_EXTRA_INDEX_URL PIP_EXTRA_INDEX_URL" \
            "find-links UV_FIND_LINKS PIP_FIND_LINKS"; do
  read -r key uvvar pipvar <<<"$pair"
  val="${!pipvar:-$(pipcfg "$key")}"
  [ "$uvvar" = UV_FIND_LINKS ] && val="$(echo $val | tr ' ' ',')"  # pip: whitespace-separated; uv: commas
  [ -n "$val" ] && uv_env+=("$uvvar=$val")
done
if [ -n "$uv_pin" ] && "$venv/bin/python" -m pip install -q --no-deps "$uv_pin" >&2 &&
   env ${uv_env[@]+"${uv_env[@]}"} "$venv/bin/python" -m uv pip install -q --no-deps --python "$venv/bin/python" -r "$lock" >&2; then
  :
else
  echo "ensure_env: uv could not install the lock (pin: '${uv_pin:-none}'); installing it with pip (slower)" >&2
  "$venv/bin/python" -m pip install -q --no-deps -r "$lock" >&2
fi
"$venv/bin/python" -m pip install -q --no-deps --no-build-isolation -e "$root" >&2
"$venv/bin/python" -m pip check >&2 || echo "ensure_env: pip check reported the conflicts above (known: see README)" >&2
echo "$want" > "$stamp"
echo "$venv/bin/python"
