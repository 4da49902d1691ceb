#!/usr/bin/env bash
# Creates the Python venv with the real peers (mpe2 1.1.1 and ma-gym 0.0.14) used to dump the
# equivalence fixtures. This is exactly what worked (Python 3.11, Debian, Dec 2026): one venv
# holds both peers (numpy 2.4.6 serves gym 0.20 and gymnasium 1.4). ma-gym's old gym 0.20
# needs an old pip/setuptools/wheel to build, without build isolation; mpe2 goes in afterwards.
# Usage: tools/peers/setup.sh [VENV_DIR]   (default /work/venvs/peers; never inside the repo)
set -euo pipefail
VENV="${1:-/work/venvs/peers}"
HERE="$(cd "$(dirname "$0")" && pwd)"
python3 -m venv "$VENV"
"$VENV/bin/pip" install pip==24.0 'setuptools<66' wheel==0.38.4
"$VENV/bin/pip" install --no-build-isolation gym==0.20.0 ma-gym==0.0.14
"$VENV/bin/pip" install mpe2==1.1.1
# Pin the rest to the versions the committed fixtures were made with.
"$VENV/bin/pip" install --no-build-isolation -r "$HERE/requirements.txt"
"$VENV/bin/python" -c "import mpe2, ma_gym, gym, pettingzoo; print('peers ok')"
