#!/usr/bin/env bash
# Gradescope runs this once, as root, when the autograder image is built (the zip is in /autograder/source).
# Set TORCH_INDEX_URL to PyTorch's CPU wheel index to install the small CPU build instead of PyPI's default.
set -euo pipefail
export DEBIAN_FRONTEND=noninteractive
apt-get update
apt-get install -y --no-install-recommends bubblewrap util-linux python3.11 python3.11-venv \
  || apt-get install -y --no-install-recommends bubblewrap util-linux python3 python3-venv
cd /autograder/source
PYTHON=$(command -v python3.11 || command -v python3)
"$PYTHON" -m venv .venv
.venv/bin/pip install --upgrade pip
.venv/bin/pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch==2.13.0
.venv/bin/pip install .
