#!/usr/bin/env bash
# Gradescope runs this once, as root, when it builds the autograder's image, with the zip unzipped in
# /autograder/source (AUTOGRADER_ROOT: another folder laid out the same way). Written for Gradescope's base
# image gradescope/autograder-base:ubuntu-22.04, whose apt installs python3.11 (3.11.0); Debian 12's apt
# python3.11 (3.11.2) works the same. Installs only what is missing, then a virtual environment in
# source/.venv: torch from PyTorch's CPU wheel index (PyPI's default Linux wheel is a multi-GB CUDA build),
# every package pinned by constraints.txt, the versions the thresholds were measured with.
# Docker's default seccomp profile stops bubblewrap, so Gradescope grades in the sandbox's fallback, which
# grades only once a probe run as a child's uid finds the kit's files closed: `autograder protect` closes them.
set -euo pipefail
export DEBIAN_FRONTEND=noninteractive
ROOT="${AUTOGRADER_ROOT:-/autograder}"
missing=()
command -v bwrap >/dev/null || missing+=(bubblewrap)
command -v setpriv >/dev/null || missing+=(util-linux)
ldconfig -p | grep 'libseccomp\.so\.2 ' >/dev/null || missing+=(libseccomp2)  # the children's seccomp filter
/usr/bin/python3.11 -c "import ensurepip, venv" 2>/dev/null || missing+=(python3.11 python3.11-venv)
if [ ${#missing[@]} -gt 0 ]; then
  apt-get update
  apt-get install -y --no-install-recommends "${missing[@]}"
fi
cd "$ROOT/source"
/usr/bin/python3.11 -m venv .venv
.venv/bin/pip install -c constraints.txt --no-deps torch==2.13.0 --extra-index-url "${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}"
.venv/bin/pip install -c constraints.txt .
PYTHONPATH="$ROOT/source/assignment" .venv/bin/python -m autograder protect --kit "$ROOT/source"
