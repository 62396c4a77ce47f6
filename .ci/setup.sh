#!/usr/bin/env bash
# Idempotent set-up: system libraries, a Python 3.12 venv in .venv, and this package installed into it.
# Sourced by examples/quickstart.sh and .ci/test.sh, so each of them works on a fresh machine.
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"

# Headless MuJoCo rendering (EGL, Mesa software), FFmpeg for LeRobot's video decoding (torchcodec) and
# tcmalloc, which the harness preloads into the processes it starts (bench/allocator.py).
need_apt=()
for pkg in ffmpeg libegl1 libgl1-mesa-dri libglib2.0-0 libtcmalloc-minimal4; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >/dev/null
  else
    echo "warning: missing system packages ${need_apt[*]} (install them with apt-get as root)" >&2
  fi
fi

PY312="${PY312:-}"
if [ -z "$PY312" ]; then
  if command -v pyenv >/dev/null 2>&1 && pyenv prefix 3.12.1 >/dev/null 2>&1; then
    PY312="$(pyenv prefix 3.12.1)/bin/python"
  elif command -v python3.12 >/dev/null 2>&1; then
    PY312="$(command -v python3.12)"
  else
    echo "error: Python 3.12 is required (lerobot 0.6.1); install it or set PY312=/path/to/python3.12" >&2
    exit 1
  fi
fi

stamp=".venv/.flowpolicies-installed"
want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ ! -x .venv/bin/python ]; then
  echo "creating .venv with $PY312"
  "$PY312" -m venv .venv
fi
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "installing lerobot_policy_flowpolicies and its dependencies into .venv (a few minutes the first time)"
  # --no-cache-dir: the CUDA build of torch is ~3 GB of wheels that a cache would keep a second copy of
  .venv/bin/python -m pip install -q --no-cache-dir --upgrade pip
  .venv/bin/python -m pip install -q --no-cache-dir -e ".[test]"
  echo "$want" > "$stamp"
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export HF_HUB_OFFLINE="${HF_HUB_OFFLINE:-1}"
