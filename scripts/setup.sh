#!/usr/bin/env bash
# Idempotent set-up: a libLLVM >= 17 for Dr.Jit, a virtual environment in .venv (made with
# $PYTHON, default python3, which must be >= 3.11), and mi_nerf installed into it (editable)
# with its test extra; Chromium for the browser test.
# Safe to run any number of times; each step is skipped when already done.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

have_llvm() {
    if [ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -f "$DRJIT_LIBLLVM_PATH" ]; then return 0; fi
    local path
    for path in /usr/lib/*-linux-gnu/libLLVM*.so* /usr/lib/libLLVM*.so* /usr/lib64/libLLVM*.so* \
                /usr/local/lib/libLLVM*.so* /usr/lib/llvm-*/lib/libLLVM*.so*; do
        # libLLVM-19.so, libLLVM.so.19.1, libLLVM-17.0.6.so ... : the first number is the major version
        local major
        major="$(basename "$path" | grep -oE '[0-9]+' | head -n 1)"
        if [ -f "$path" ] && [ -n "$major" ] && [ "$major" -ge 17 ]; then return 0; fi
    done
    return 1
}

# apt_install PACKAGE WHY: install a Debian package with apt-get when root (updating the package
# lists only if the first try fails); returns 1 where that is not possible.
apt_install() {
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
        echo "setup: installing $1 ($2)"
        export DEBIAN_FRONTEND=noninteractive
        apt-get install -y -qq "$1" >/dev/null 2>&1 || {
            apt-get update -qq >/dev/null && apt-get install -y -qq "$1" >/dev/null; }
    else
        return 1
    fi
}

if ! have_llvm && ! apt_install libllvm19 "Dr.Jit 1.5 needs libLLVM >= 17"; then
    echo "setup: Dr.Jit 1.5 needs libLLVM >= 17 and none was found." >&2
    echo "setup: run: sudo apt-get update && sudo apt-get install -y libllvm19" >&2
    echo "setup: (or set DRJIT_LIBLLVM_PATH to a libLLVM.so of version 17 or newer)" >&2
    exit 1
fi

# Chromium for the viewer's browser test (tests/test_viewer_browser.py drives it with playwright;
# playwright's own browser download cannot reach the network here).
if ! command -v chromium >/dev/null && ! apt_install chromium "the viewer's browser test"; then
    echo "setup: chromium not found; the viewer's browser test will fail without it." >&2
    echo "setup: run: sudo apt-get update && sudo apt-get install -y chromium" >&2
fi

python="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    if ! "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
        found="$("$python" --version 2>/dev/null || echo "not found")"
        echo "setup: mi_nerf needs Python >= 3.11, but $python is ${found#Python }; set PYTHON=/path/to/python3.11 (or newer)" >&2
        exit 1
    fi
    echo "setup: creating .venv"
    "$python" -m venv .venv
fi
stamp=.venv/.mi_nerf-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "setup: installing mi_nerf and its dependencies into .venv"
    .venv/bin/python -m pip install -qq --disable-pip-version-check -e ".[test]"
    touch "$stamp"
fi
