#!/usr/bin/env bash
# Idempotent set-up: a libLLVM >= 17 for Dr.Jit, a virtual environment in .venv,
# and mi_nerf installed into it (editable) with its test extra.
# Safe to run any number of times; each step is skipped when already done.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

have_llvm() {
    if [ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -f "$DRJIT_LIBLLVM_PATH" ]; then return 0; fi
    ls /usr/lib/*-linux-gnu/libLLVM*.so.1[7-9]* /usr/lib/*-linux-gnu/libLLVM*.so.[2-9][0-9]* \
       /usr/lib/*-linux-gnu/libLLVM-1[7-9]*.so* /usr/lib/*-linux-gnu/libLLVM-[2-9][0-9]*.so* \
       >/dev/null 2>&1
}

if ! have_llvm; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
        echo "setup: installing libllvm19 (Dr.Jit 1.5 needs libLLVM >= 17)"
        export DEBIAN_FRONTEND=noninteractive
        apt-get install -y -qq libllvm19 >/dev/null 2>&1 || {
            apt-get update -qq >/dev/null && apt-get install -y -qq libllvm19 >/dev/null; }
    else
        echo "setup: Dr.Jit 1.5 needs libLLVM >= 17 and none was found." >&2
        echo "setup: run: sudo apt-get update && sudo apt-get install -y libllvm19" >&2
        echo "setup: (or set DRJIT_LIBLLVM_PATH to a libLLVM.so of version 17 or newer)" >&2
        exit 1
    fi
fi

python="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv"
    "$python" -m venv .venv
fi
stamp=.venv/.mi_nerf-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "setup: installing mi_nerf and its dependencies into .venv"
    .venv/bin/python -m pip install -qq --disable-pip-version-check -e ".[test]"
    touch "$stamp"
fi
