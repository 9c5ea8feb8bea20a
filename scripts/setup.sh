#!/usr/bin/env bash
# Set up urbanlight on a fresh Debian machine: system packages, a venv at .venv, the project.
#   bash scripts/setup.sh          runtime only (serve the shipped weights)
#   bash scripts/setup.sh --dev    plus data generation (Mitsuba + LLVM 19) and test tools
set -euo pipefail
cd "$(dirname "$0")/.."
DEV=0; [ "${1:-}" = "--dev" ] && DEV=1

if [ "$DEV" = 1 ] && command -v apt-get >/dev/null; then
  # libLLVM 19 for Mitsuba's fast llvm_ad_rgb variant (the image's LLVM 15/16 abort Dr.Jit); chromium (+ a font)
  # for the demo page's browser test (tests/demo, driven by Playwright without downloading a browser).
  pkgs="libllvm19 chromium fonts-dejavu-core"
  missing=""
  for p in $pkgs; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
  if [ -n "$missing" ]; then
    apt-get update -qq || true
    for p in $missing; do  # one by one: a package that cannot be had must not block the others
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$p" \
        || echo "warning: could not install $p (without libllvm19 Mitsuba falls back to scalar_rgb; without chromium the browser test skips)"
    done
  fi
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
# Pin the CPU torch wheel first: an unpinned torch would pull a multi-GB CUDA build.
python -m pip install -q "torch==2.13.0"
if [ "$DEV" = 1 ]; then
  python -m pip install -q -e ".[dev,data]"
else
  python -m pip install -q -e .
fi
python -c "import torch, model; print('urbanlight ready: torch', torch.__version__)"
