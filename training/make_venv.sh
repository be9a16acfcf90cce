#!/usr/bin/env bash
# Makes training/.venv (or $TRAINING_VENV) with the training tooling's
# dependencies (training/requirements.txt). Idempotent: an existing
# environment is updated in place. Prints the environment's python.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${TRAINING_VENV:-$here/.venv}"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$here/requirements.txt"
echo "$venv/bin/python"
