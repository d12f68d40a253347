#!/usr/bin/env bash
# Developer entry point: bootstraps a virtual environment in .venv on first use, then runs a task.
#   bash scripts/dev.sh demo    synthetic data -> doctor -> convert -> train -> evaluate -> runs/demo/report.md
#   bash scripts/dev.sh test    Rust unit tests (no Python needed) + the pytest suite
#   bash scripts/dev.sh lint    cargo fmt --check, cargo clippy -D warnings
#   bash scripts/dev.sh bench   the benchmarks in benchmarks/
#   bash scripts/dev.sh develop rebuild the Rust extension in place (maturin develop --release)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${DEEPFUSE_VENV:-.venv}

ensure_env() {
  if [ ! -x "$VENV/bin/python" ]; then
    echo "==> creating $VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
  fi
  echo "==> installing deepfuse (editable, Rust extension in release mode) and test dependencies"
  "$VENV/bin/python" -m pip install -q -e ".[dev]"
}

task=${1:-help}
shift || true
case "$task" in
  test)
    ensure_env
    echo "==> cargo test (numeric core, no Python)"
    cargo test --quiet -p deepfuse-voxelizer
    echo "==> pytest"
    # pytest exits 5 when it collects no test: that is a failure here too (set -e).
    "$VENV/bin/python" -m pytest -q "$@"
    ;;
  demo)
    ensure_env
    "$VENV/bin/deepfuse" demo "$@"
    ;;
  lint)
    cargo fmt --check
    cargo clippy --all-targets -- -D warnings
    cargo clippy --all-targets --features python -- -D warnings
    ;;
  bench)
    ensure_env
    for b in voxelize synth convert inference; do
      if [ -f "benchmarks/$b.py" ]; then
        echo "==> benchmarks/$b.py"
        "$VENV/bin/python" "benchmarks/$b.py" "$@"
      fi
    done
    ;;
  develop)
    ensure_env
    "$VENV/bin/maturin" develop --release
    ;;
  *)
    sed -n '2,8p' "$0"
    exit 2
    ;;
esac
