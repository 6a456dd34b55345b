#!/usr/bin/env bash
# Set-up used by the README's two commands and by CI.
#   bash scripts/setup.sh demo   install mitsuface and run the main job (writes ./out/demo)
#   bash scripts/setup.sh test   install the test extras and run the whole test suite
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ls /usr/lib/*-linux-gnu/libLLVM-1[7-9].so* /usr/lib/*-linux-gnu/libLLVM-2*.so* >/dev/null 2>&1; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19
  else
    echo "mitsuface needs libLLVM 17 or newer (Debian/Ubuntu: apt-get install libllvm19)" >&2
  fi
fi
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
case "${1:-demo}" in
  demo)
    .venv/bin/python -m pip install -q -e .
    .venv/bin/mitsuface demo --out out/demo
    ;;
  test)
    .venv/bin/python -m pip install -q -e ".[test]"
    .venv/bin/python -m pytest -q tests
    ;;
  *) echo "usage: scripts/setup.sh demo|test" >&2; exit 2 ;;
esac
