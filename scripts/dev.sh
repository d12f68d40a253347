#!/usr/bin/env bash
# Developer entry point: bootstraps a virtual environment in .venv on first use, then runs a task.
#   bash scripts/dev.sh demo    synthetic data -> doctor -> convert -> train -> evaluate -> runs/demo/report.md
#   bash scripts/dev.sh test    lint + stub check + Rust unit tests + the pytest suite (what CI runs)
#   bash scripts/dev.sh lint    cargo fmt --check, cargo clippy -D warnings (with and without python), ruff
#   bash scripts/dev.sh bench   the benchmarks in benchmarks/
#   bash scripts/dev.sh develop rebuild the Rust extension in place (optimised, with symbols for profiling)
#   bash scripts/dev.sh wheel   a stripped manylinux_2_28 wheel in dist/ (maturin build --release --zig)
# Every install uses the exact versions of constraints.txt (pyproject.toml only declares ranges).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${DEEPFUSE_VENV:-.venv}
PIP=("$VENV/bin/python" -m pip install -q -c constraints.txt)

ensure_env() {
  if [ ! -x "$VENV/bin/python" ]; then
    echo "==> creating $VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
  fi
  echo "==> installing deepfuse[all,dev] (editable, Rust extension optimised), versions from constraints.txt"
  "${PIP[@]}" -e ".[all,dev]"
  # The bindings' build script and clippy must see the same interpreter maturin used (an absolute
  # path: cargo runs build scripts from their own folders).
  PYO3_PYTHON="$(cd "$(dirname "$VENV/bin/python")" && pwd)/python"
  export PYO3_PYTHON
}

lint() {
  echo "==> cargo fmt --check"
  cargo fmt --check
  echo "==> cargo clippy (numeric core)"
  cargo clippy --quiet --all-targets -- -D warnings
  echo "==> cargo clippy (with the python bindings)"
  cargo clippy --quiet --all-targets --features python -- -D warnings
  echo "==> ruff check, ruff format --check"
  "$VENV/bin/ruff" check
  "$VENV/bin/ruff" format --check
}

stubtest() {
  # python/deepfuse/_ext.pyi must match the compiled bindings (names, arguments, defaults).
  local args=(deepfuse._ext)
  if [ -f tests/stubtest-allowlist.txt ]; then
    args+=(--allowlist tests/stubtest-allowlist.txt)
  fi
  echo "==> stubtest ${args[*]}"
  "$VENV/bin/python" -m mypy.stubtest "${args[@]}"
}

task=${1:-help}
shift || true
case "$task" in
  test)
    ensure_env
    lint
    stubtest
    echo "==> cargo test (numeric core, no Python)"
    cargo test --quiet -p deepfuse-voxelizer
    echo "==> pytest"
    # pytest exits 5 when it collects no test: that is a failure here too (set -e).
    "$VENV/bin/python" -m pytest -q "$@"
    ;;
  lint)
    ensure_env
    lint
    ;;
  demo)
    ensure_env
    "$VENV/bin/deepfuse" demo "$@"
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
    # the `profiling` Cargo profile: release optimisations plus line tables and symbols (Cargo.toml)
    "$VENV/bin/maturin" develop --profile profiling
    ;;
  wheel)
    ensure_env
    # zig links against glibc 2.28, so the wheel runs on RHEL/Rocky 8, Ubuntu 20.04, Debian 11 and
    # newer whatever this machine's glibc is; the `release` Cargo profile strips the library.
    "${PIP[@]}" ziglang
    "$VENV/bin/maturin" build --release --zig --out dist "$@"
    ;;
  *)
    sed -n '2,9p' "$0"
    exit 2
    ;;
esac
