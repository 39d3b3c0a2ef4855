#!/usr/bin/env bash
# Set up a machine for t2s: a virtualenv, torch (the CPU build unless asked otherwise), t2s.
#
# Usage: bash scripts/setup.sh [--test] [VENV_DIR]      (default .venv; idempotent)
#   (no flag)  what `make demo` needs: no root, no apt; t2s and its runtime dependencies
#   --test     what `make test` and the benchmarks need besides: the `dev` extra (pytest, the
#              reference libraries: open3d, libigl, …) and two system packages installed with apt
#              (sudo when not root): libusb-1.0-0 (open3d's wheel needs it at import time) and
#              chromium (the headless browser that tests the HTML 3D views)
#
# Torch, when the venv has none: T2S_TORCH=cpu (default) installs the CPU build torch==2.13.0+cpu (from the
# machine's package index / wheel folders, else from PyTorch's CPU index); T2S_TORCH=cuda installs torch==2.13.0
# from the default index (PyPI's Linux wheel is the CUDA 12 build); T2S_TORCH=keep installs none (bring your
# own, e.g. `pip install torch --index-url https://download.pytorch.org/whl/cu126` into the venv first).
# An installed torch is always kept.
set -euo pipefail
TEST=0
if [ "${1:-}" = "--test" ]; then TEST=1; shift; fi
VENV="${1:-.venv}"
PY="${PYTHON:-python3}"
TORCH_VERSION=2.13.0

if [ "$TEST" = 1 ]; then
  need=()
  ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
  command -v chromium >/dev/null 2>&1 || [ -x /usr/bin/chromium ] || need+=(chromium)
  if [ "${#need[@]}" -gt 0 ]; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    echo "installing system packages for the tests: ${need[*]}"
    $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
  fi
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip)
"${PIP[@]}" install -q --upgrade pip >/dev/null
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  case "${T2S_TORCH:-cpu}" in
    cpu)  # a bare `torch` or an open range would pull a multi-GB CUDA build
      "${PIP[@]}" install -q "torch==${TORCH_VERSION}+cpu" 2>/dev/null ||
        "${PIP[@]}" install -q "torch==${TORCH_VERSION}" --index-url https://download.pytorch.org/whl/cpu ;;
    cuda) "${PIP[@]}" install -q "torch==${TORCH_VERSION}" ;;
    keep) echo "T2S_TORCH=keep: no torch in $VENV; install one before using t2s-train" ;;
    *) echo "T2S_TORCH must be cpu, cuda or keep, got '${T2S_TORCH}'" >&2; exit 2 ;;
  esac
fi
if [ "$TEST" = 1 ]; then "${PIP[@]}" install -q -e ".[dev]"; else "${PIP[@]}" install -q -e .; fi
# compile the numba kernels once (cached under the user cache dir, not in the package): a closed
# tetrahedron and an open one (its sign kernels), so that the sdf stage's workers do not each compile them
"$VENV/bin/python" -c "import t2s_data.tsdf as t, numpy as n; v = n.array([[0,0,0],[1,0,0],[0,1,0],[0,0,1]],float)-0.3; f = n.array([[0,2,1],[0,1,3],[0,3,2],[1,2,3]]); t.compute_tsdf(v, f, 16); t.compute_tsdf(v, f[:-1], 16)"
"$VENV/bin/python" -c "import t2s_data.sensor as s, numpy as n; s.DepthRenderer(n.eye(3), n.array([[0,1,2]])).render(n.zeros((1,3)), n.eye(3)[None])"
echo "environment ready: $VENV$([ "$TEST" = 1 ] && echo ' (with the test extras)')"
