#!/usr/bin/env bash
# Creates .venv and installs starnetd with its test tools. Safe to re-run.
# The CPU build of torch goes in first: a bare "torch" requirement with nothing installed pulls
# a multi-GB CUDA build. On our machines `pip install torch==2.13.0` finds the local CPU wheel;
# elsewhere set TORCH_INDEX=https://download.pytorch.org/whl/cpu.
set -euo pipefail
cd "$(dirname "$0")/.."
python=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$python" -m venv .venv
. .venv/bin/activate
if ! python -c "import torch" 2>/dev/null; then
  if [ -n "${TORCH_INDEX:-}" ]; then
    pip install -q torch==2.13.0 --index-url "$TORCH_INDEX"
  else
    pip install -q torch==2.13.0
  fi
fi
pip install -q -e ".[test,lint,ros2,ros2-test]"
# The dashboard's browser test drives a real headless Chromium (Debian packages).
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null
  else
    echo "setup: the dashboard test needs chromium and chromedriver (apt-get install chromium chromium-driver)" >&2
  fi
fi
# The dashboard's /metrics tests run a real Prometheus and its promtool (a Debian package).
if ! command -v prometheus >/dev/null || ! command -v promtool >/dev/null; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq prometheus >/dev/null
  else
    echo "setup: the dashboard's metrics tests need prometheus and promtool (apt-get install prometheus)" >&2
  fi
fi
# The decoder's native kernels (starnetd/model/native) are compiled on the machine that runs
# them: g++ and ninja (torch.utils.cpp_extension).
if ! command -v g++ >/dev/null || ! command -v ninja >/dev/null; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq g++ ninja-build >/dev/null
  else
    echo "setup: the native decoder kernels need g++ and ninja (apt-get install g++ ninja-build)" >&2
  fi
fi
# Build them now, once for this CPU (about a minute), not inside the first test or daemon start.
python -c "from starnetd.model import native; print('native decoder kernels:', native.describe('auto'))"
python -c "import torch, zenoh, starnetd; print('starnetd', starnetd.__version__, '| torch', torch.__version__)"
