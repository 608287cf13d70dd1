#!/usr/bin/env bash
# Installs laa-rl and its test tools, without sudo, into the interpreter scripts/python runs:
#   1. the active virtual env or conda env, if any;
#   2. else the project's .venv/, if it exists;
#   3. else python3 ($PYTHON) itself, unless pip may not install there (an externally
#      managed Python, PEP 668, as on Debian/Ubuntu; or no pip): then setup makes .venv/
#      from it (isolated: no system site packages) and installs there.
# torch 2.13.0 goes first when it is absent, as the CPU build: a configured index's
# torch==2.13.0+cpu, else PyTorch's CPU index, else PyPI's torch==2.13.0 (on Linux a
# multi-GB CUDA build). TORCH_INDEX_URL=<index> picks the index (e.g. a CUDA one).
# POSIX-sh guard: what follows is bash (pipefail, [[ ]]); `sh` is often dash
if [ -z "${BASH_VERSION:-}" ]; then
    echo "$0: run it with bash: bash $0" >&2
    exit 2
fi
set -euo pipefail
cd "$(dirname "$0")/.."
base=${PYTHON:-python3}

in_env() { [[ -n "${VIRTUAL_ENV:-}${CONDA_PREFIX:-}" ]]; }

# pip may install into this interpreter: it has pip and is not externally managed
pip_may_install() {
    "$1" - <<'PY' >/dev/null 2>&1
import os, sys, sysconfig
import pip  # noqa: F401
in_venv = sys.prefix != getattr(sys, "base_prefix", sys.prefix)
marker = os.path.join(sysconfig.get_path("stdlib"), "EXTERNALLY-MANAGED")
sys.exit(0 if in_venv or not os.path.isfile(marker) else 1)
PY
}

make_venv() {
    echo "setup: $1 does not let pip install (PEP 668 or no pip): making .venv/" >&2
    if "$1" -m venv .venv; then return; fi
    rm -rf .venv  # no ensurepip (Debian without python3-venv): a venv without pip, then pip
    "$1" -m venv --without-pip .venv
    if "$1" -m pip --version >/dev/null 2>&1; then
        "$1" -m pip --python .venv/bin/python install --quiet pip
    else
        .venv/bin/python -c "import urllib.request as u; \
u.urlretrieve('https://bootstrap.pypa.io/get-pip.py', '.venv/get-pip.py')"
        .venv/bin/python .venv/get-pip.py --quiet
    fi
}

# this checkout's laa_rl (and torch, pytest) import from outside it
installed() {
    local root=$PWD
    (cd / && "$root/scripts/python" -c "import sys, laa_rl, torch, pytest
sys.exit(not laa_rl.__file__.startswith(sys.argv[1]))" "$root/") >/dev/null 2>&1
}

if ! in_env && [[ ! -x .venv/bin/python ]] && ! pip_may_install "$base"; then
    make_venv "$base" || {
        echo "setup: could not make .venv/ from $base: install python3-venv" \
            "(apt install python3-venv), or activate a venv or conda env, and rerun" >&2
        exit 1
    }
fi
py=scripts/python
prefix=$("$py" -c 'import sys; print(sys.prefix)')
# done already for this interpreter and this pyproject.toml: nothing to do
stamp="$prefix $(cksum < pyproject.toml)"
if [[ -f build/setup.stamp && "$(cat build/setup.stamp)" == "$stamp" ]] && installed; then
    exit 0
fi
echo "setup: installing into $prefix" >&2

if ! "$py" -c "import torch" >/dev/null 2>&1; then
    if [[ -n "${TORCH_INDEX_URL:-}" ]]; then
        "$py" -m pip install --quiet "torch==2.13.0" --index-url "$TORCH_INDEX_URL"
    elif ! "$py" -m pip install --quiet "torch==2.13.0+cpu" 2>/dev/null; then
        "$py" -m pip install --quiet "torch==2.13.0" \
            --index-url https://download.pytorch.org/whl/cpu ||
            "$py" -m pip install --quiet "torch==2.13.0"
    fi
fi
"$py" -m pip install --quiet -e ".[test]"
mkdir -p build && echo "$stamp" > build/setup.stamp
