#!/usr/bin/env bash
# Makes the venv with LeRobot's dataset writer for tests/lerobot_written.rs and the LeRobot
# benchmark (benches/lerobot_dataset.py), without PyPI's multi-GB torch: a venv over Debian's
# CPU torch 1.13 (python3-torch, python3-torchvision: python/ci.sh installs them), lerobot
# 0.4.4 with --no-deps (its pins want torch >= 2.2; its dataset writer runs on 1.13), the
# packages its dataset code imports, and beside it, in <venv>/lerobot-0.3.3 (put it first on
# PYTHONPATH), lerobot 0.3.3 and datasets 3.6, the last release that writes codebase v2.1.
#
#   bash python/lerobot_venv.sh [VENV]     (default $ATTNSCOPE_LEROBOT_VENV, else $REPO/.venv-lerobot)
#
# Idempotent: stamped with a hash of this file; prints the venv's python.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/.." && pwd)"
VL="${1:-${ATTNSCOPE_LEROBOT_VENV:-$REPO/.venv-lerobot}}"
PIP_Q=(--quiet --disable-pip-version-check)
STAMP_ID="$(sha1sum "$HERE/lerobot_venv.sh" | cut -c1-12)"
stamp="$VL/.attnscope-lerobot-$STAMP_ID"
if [ ! -x "$VL/bin/python" ] || [ ! -f "$stamp" ]; then
  start=$(date +%s)
  echo "lerobot_venv.sh: making $VL (lerobot 0.4.4 and 0.3.3's dataset writers over Debian's torch) ..." >&2
  /usr/bin/python3 -m venv --system-site-packages "$VL"
  # accelerate 0.25: 1.x imports torch.amp.GradScaler, which torch 1.13 lacks.
  "$VL/bin/python" -m pip install "${PIP_Q[@]}" --no-deps "lerobot==0.4.4" "accelerate==0.25.0"
  # What lerobot's datasets import. numpy < 2 and pandas < 3 for Debian's torch (built on
  # NumPy 1); pyarrow < 22 (22+ needs NumPy 2); datasets 4 for lerobot 0.4.
  "$VL/bin/python" -m pip install "${PIP_Q[@]}" "numpy<2" "pandas<3" "pyarrow<22" \
    "datasets>=4,<5" "av>=15,<16" jsonlines "draccus==0.10.0" "huggingface-hub<0.36" einops \
    termcolor "deepdiff<9" "imageio[ffmpeg]" "gymnasium>=1.1" psutil pyyaml safetensors pillow pytest
  # lerobot 0.3.3 (codebase v2.1) and the datasets it takes, apart.
  rm -rf "$VL/lerobot-0.3.3"
  "$VL/bin/python" -m pip install "${PIP_Q[@]}" --no-deps --target "$VL/lerobot-0.3.3" \
    "lerobot==0.3.3" "datasets==3.6.0"
  touch "$stamp"
  echo "lerobot_venv.sh: made $VL in $(( $(date +%s) - start )) s" >&2
fi
echo "$VL/bin/python"
