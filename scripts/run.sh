#!/usr/bin/env bash
# SPDX-License-Identifier: BSD-3-Clause
# Set up .venv in the checkout (once, and again whenever requirements.txt or setup.py change),
# then run `impact_qp <args>`, or the test suite with `scripts/run.sh test [pytest args]`.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="$root/.venv"

pick_python() {
  if [ -n "${PYTHON:-}" ]; then
    if "$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info[:2] in ((3, 11), (3, 12)) else 1)'
    then
      echo "$PYTHON"; return 0
    fi
    echo "PYTHON=$PYTHON is not a working Python 3.11 or 3.12" >&2
    return 1
  fi
  for cand in python3.11 python3.12 python3; do
    [ -n "$cand" ] || continue
    if command -v "$cand" >/dev/null 2>&1 &&
       "$cand" -c 'import sys; sys.exit(0 if sys.version_info[:2] in ((3, 11), (3, 12)) else 1)'
    then
      echo "$cand"; return 0
    fi
  done
  echo 'impact_qp needs Python 3.11 or 3.12 (set PYTHON=/path/to/python3.x)' >&2
  return 1
}

stamp="$venv/.impact_qp-installed"
want=$(cat "$root/requirements.txt" "$root/setup.py" "$root/setup.cfg" | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  py=$(pick_python)
  echo "impact_qp: setting up $venv with $py (first run takes a few minutes)" >&2
  [ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$root/requirements.txt"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps \
    --no-build-isolation -e "$root"
  # numba compiles the controller step once, into its cache (impact_qp/core/jit.py)
  "$venv/bin/python" -m impact_qp.core.jit >&2
  echo "$want" > "$stamp"
fi
# setup.cfg puts the console scripts in lib/impact_qp (where `ros2 run` looks in a colcon
# install); link them into .venv/bin too, so `.venv/bin/impact_qp` and an activated venv work.
for exe in "$venv"/lib/impact_qp/*; do
  [ -f "$exe" ] && [ -x "$exe" ] || continue
  link="$venv/bin/$(basename "$exe")"
  [ -e "$link" ] || ln -s "../lib/impact_qp/$(basename "$exe")" "$link"
done

if [ "${1:-}" = test ]; then
  shift
  cd "$root"
  # The fast tier (no node processes) runs on up to 4 worker processes, a module per worker
  # (pytest-xdist), unless the arguments name their own -n; the full suite stays in one process
  # (its loop tests time their processes against each other).
  workers=()
  case " $* " in
    *' --fast '*)
      case " $* " in *' -n '*|*' -n='*|*' --numprocesses'*) ;;
        *) workers=(-n auto --maxprocesses 4 --dist loadfile) ;; esac ;;
  esac
  exec "$venv/bin/python" -m pytest -q "${workers[@]}" "$@"
fi
exec "$venv/bin/python" -m impact_qp.cli "$@"
