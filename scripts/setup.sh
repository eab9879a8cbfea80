#!/usr/bin/env bash
# Create .venv/ in the repository root with lerobot-dsvla and its test tools installed.
# Needs Python >= 3.12 (LeRobot 0.6); set PYTHON=/path/to/python3.12 to choose one yourself.
set -euo pipefail
cd "$(dirname "$0")/.."

python_ok() { "$@" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; }

find_python() {
  if [ -n "${PYTHON:-}" ]; then
    python_ok "$PYTHON" && { echo "$PYTHON"; return; }
    echo "PYTHON=$PYTHON is not Python >= 3.12" >&2; exit 1
  fi
  # Python 3.12 first (the version LeRobot 0.6 and hf-libero are built and tested for), then newer.
  local pyenv_pythons=()
  if command -v pyenv >/dev/null 2>&1; then
    for version in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.1[2-9](\.[0-9]+)?$' | sort -V); do
      pyenv_pythons+=("$(pyenv root)/versions/$version/bin/python")
    done
  fi
  for candidate in python3.12 "${pyenv_pythons[@]}" python3.13 python3 python; do
    if command -v "$candidate" >/dev/null 2>&1 && python_ok "$candidate"; then
      command -v "$candidate"; return
    fi
  done
  echo "No Python >= 3.12 found (LeRobot 0.6 needs it). Install one, or set PYTHON=/path/to/python3.12." >&2
  exit 1
}

if [ ! -x .venv/bin/python ] || ! python_ok .venv/bin/python; then
  interpreter="$(find_python)"
  echo "Creating .venv with $interpreter"
  "$interpreter" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[test]'
.venv/bin/python - <<'PY'
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig

register_third_party_plugins()
assert "dsvla" in PreTrainedConfig.get_known_choices(), "policy type dsvla not registered"
assert "libero_perturbed" in EnvConfig.get_known_choices(), "env type libero_perturbed not registered"
print("lerobot-dsvla installed in .venv: policy 'dsvla' and env 'libero_perturbed' registered.")
PY
