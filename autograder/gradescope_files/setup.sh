#!/usr/bin/env bash
# Gradescope runs this once, as root, when the autograder image is built (the zip is in /autograder/source).
# torch comes from PyTorch's CPU wheel index (PyPI's default Linux wheel is a multi-GB CUDA build); every
# package is pinned by constraints.txt, the versions the thresholds were measured with.
set -euo pipefail
export DEBIAN_FRONTEND=noninteractive
apt-get update
apt-get install -y --no-install-recommends bubblewrap util-linux python3.11 python3.11-venv \
  || apt-get install -y --no-install-recommends bubblewrap util-linux python3 python3-venv
cd /autograder/source
PYTHON=$(command -v python3.11 || command -v python3)
"$PYTHON" -m venv .venv
.venv/bin/pip install -c constraints.txt --no-deps torch==2.13.0 --extra-index-url "${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}"
.venv/bin/pip install -c constraints.txt .
