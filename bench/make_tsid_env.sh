#!/usr/bin/env bash
# SPDX-License-Identifier: BSD-3-Clause
# Create the environment of the TSID peer of bench/bench_controller.py (bench/tsid_peer.py).
#
# Usage: bench/make_tsid_env.sh [DIR]   (default: .venv-tsid at the repository's root)
# PYTHON picks the interpreter (default: python3.13 if on PATH, else python3). TSID's bindings
# need the Pinocchio they were built with, so the peer lives in its own environment, never in
# the controller's: Python 3.13 gets tsid 1.9.0 + pin 3.9.0, Python 3.8-3.12 tsid 1.7.1 +
# pin 3.4.0 (tsid_env_py313.txt, tsid_env_py311.txt). Wheels only: no compiler is needed.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
dest="${1:-$here/../.venv-tsid}"
if [ -z "${PYTHON:-}" ]; then
    if python3.13 -c pass >/dev/null 2>&1; then PYTHON=python3.13; else PYTHON=python3; fi
fi
minor="$("$PYTHON" -c 'import sys; print(sys.version_info[1])')"
case "$minor" in
    13) reqs="$here/tsid_env_py313.txt" ;;
    8|9|10|11|12) reqs="$here/tsid_env_py311.txt" ;;
    *) echo "make_tsid_env.sh: no TSID wheel set for Python 3.$minor" >&2; exit 2 ;;
esac
"$PYTHON" -m venv "$dest"
"$dest/bin/python" -m pip install --quiet --only-binary=:all: -r "$reqs"
"$dest/bin/python" "$here/tsid_peer.py" --check
echo "TSID peer environment: $dest ($("$dest/bin/python" --version), $(basename "$reqs"))"
