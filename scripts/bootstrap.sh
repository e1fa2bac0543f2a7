#!/usr/bin/env bash
# Idempotent set-up of a fresh machine: system packages, a virtual environment with the CPU torch,
# and the project in editable mode. Fast (a few stat calls) when nothing changed.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${GSM_VENV:-.venv}
PY=${PYTHON:-python3}
TORCH_PIN=${GSM_TORCH_PIN:-torch==2.13.0}

need_apt=()
# open3d imports only with libusb present.
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need_apt+=(libusb-1.0-0)
# the openssl command line makes the bus's certificates (gsm security init).
command -v openssl >/dev/null 2>&1 || need_apt+=(openssl)
# libgomp for open3d / numba threading.
ldconfig -p 2>/dev/null | grep -q 'libgomp.so.1' || need_apt+=(libgomp1)
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "[bootstrap] installing system packages: ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}"
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[bootstrap] creating virtual environment $VENV"
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
fi

# The CPU wheel first: any later requirement range it satisfies installs nothing more.
if ! "$VENV/bin/python" -c 'import torch' 2>/dev/null; then
  echo "[bootstrap] installing $TORCH_PIN (CPU)"
  "$VENV/bin/python" -m pip install -q "$TORCH_PIN"
fi

stamp="$VENV/.gsm-deps"
want=$(cat pyproject.toml scripts/bootstrap.sh | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "[bootstrap] installing gauscoremap and its dependencies"
  "$VENV/bin/python" -m pip install -q -e '.[dev]'
  # Fail now, not in the middle of a run, if a trap of the environment notes bit.
  "$VENV/bin/python" - <<'PY'
import torch, open3d, zenoh, numba, cv2, skfmm  # noqa: F401
assert not torch.cuda.is_available() or torch.version.cuda, "torch build mismatch"
print(f"[bootstrap] torch {torch.__version__}, open3d {open3d.__version__}, zenoh ok")
PY
  echo "$want" > "$stamp"
fi
