#!/usr/bin/env bash
# Installs rus-service into .venv and runs the main job (a whole simulated scan session) into out/demo.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q -e ".[test]"
exec .venv/bin/rus demo --out out/demo "$@"
