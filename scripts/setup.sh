#!/usr/bin/env bash
# One-time set-up on a fresh clone (run by `make demo` / `make test`; safe to run again):
#   1. Debian packages: a system libLLVM for Mitsuba's LLVM back-end (optional: without it the
#      Embree back-end is used), when running as root with apt-get available;
#      and Debian's chromium for the test that opens `nbp report`'s HTML page in a headless browser
#      (optional: without it that test is skipped);
#   2. a virtual environment in .venv with nbp, its pinned dependencies and the test tools;
#   3. the Freedoom WADs for the WAD-import tests (scripts/fetch_freedoom.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON_BIN=${PYTHON_BIN:-python3}

have_llvm() { ls /usr/lib/*-linux-gnu/libLLVM*.so* /usr/lib/llvm-*/lib/libLLVM*.so* >/dev/null 2>&1; }
if ! have_llvm; then
    if [[ $(id -u) -eq 0 ]] && command -v apt-get >/dev/null; then
        echo "setup: installing a system libLLVM for Mitsuba (apt-get)"
        apt-get update -qq || true
        for pkg in libllvm15 libllvm19 libllvm16 libllvm17 libllvm18 libllvm14; do
            if DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$pkg" >/dev/null 2>&1; then
                echo "setup: installed $pkg"; break
            fi
        done
    fi
    have_llvm || echo "setup: no libLLVM found; ray casting falls back to Embree (slower)" >&2
fi

have_chromium() { command -v chromium >/dev/null || command -v chromium-browser >/dev/null; }
if ! have_chromium && [[ $(id -u) -eq 0 ]] && command -v apt-get >/dev/null; then
    echo "setup: installing chromium for the HTML report's browser test (apt-get)"
    apt-get update -qq || true
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null 2>&1 || true
fi
have_chromium || echo "setup: no chromium found; the HTML report's browser test will be skipped" >&2

if [[ ! -x .venv/bin/python ]]; then
    echo "setup: creating .venv"
    "$PYTHON_BIN" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
echo "setup: installing nbp and its pinned dependencies into .venv (first time: a few minutes)"
.venv/bin/python -m pip install -q -e ".[test]" 2>&1 | grep -v -E "^(WARNING|\s*$)" || true
.venv/bin/python -c "import nbp, torch, mitsuba, numba, trimesh" \
    || { echo "setup: installation failed" >&2; exit 1; }

bash scripts/fetch_freedoom.sh || echo "setup: Freedoom WADs not available; WAD tests will be skipped" >&2
touch .venv/.nbp-installed
