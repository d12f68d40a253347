#!/usr/bin/env bash
# Developer entry point: bootstraps a virtual environment in .venv on first use, then runs a task.
#   bash scripts/dev.sh demo    synthetic data -> doctor -> convert -> train -> evaluate -> runs/demo/report.md
#   bash scripts/dev.sh test    lint + stub check + Rust unit tests + the pytest suite (what CI runs)
#   bash scripts/dev.sh lint    cargo fmt --check, cargo clippy -D warnings (with and without python), ruff, mypy
#   bash scripts/dev.sh bench   the benchmarks in benchmarks/
#   bash scripts/dev.sh develop rebuild the Rust extension in place (optimised, with symbols for profiling)
#   bash scripts/dev.sh wheel   a stripped manylinux_2_28 wheel in dist/ (maturin build --release --zig)
# Every install uses the exact versions of constraints.txt (pyproject.toml only declares ranges).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
# cargo fetches the crate's dependencies from crates.io (inside pip's build, clippy and cargo test):
# more attempts on a flaky connection than its default of 3
export CARGO_NET_RETRY=${CARGO_NET_RETRY:-10}
VENV=${DEEPFUSE_VENV:-.venv}
# --resume-retries: PyTorch's CUDA libraries are wheels of several hundred MB each, and a dropped
# connection part-way through one should resume the download rather than fail the whole install.
PIP=("$VENV/bin/python" -m pip install -q -c constraints.txt --build-constraint constraints.txt --retries 10 --resume-retries 20)

# retrying CMD...: run CMD, and run it again up to twice more, after a pause, when it failed on
# the network (a download cut short, a connection reset or timed out); any other failure (a
# resolver conflict, a build error) stops at once. Wheels already downloaded stay in pip's cache,
# so a second attempt only fetches what the first one lacked.
retrying() {
  local attempt log rc
  log=$(mktemp)
  for attempt in 1 2 3; do
    rc=0
    "$@" 2>&1 | tee "$log" || rc=$?
    if [ "$rc" -eq 0 ]; then
      rm -f "$log"
      return 0
    fi
    if [ "$attempt" -lt 3 ] && grep -qiE 'incomplete-download|network connectivity|connection (reset|aborted|interrupted|broken)|read ?timed ?out|timeout|temporary failure in name resolution|max retries exceeded|remote end closed' "$log"; then
      echo "==> pip failed on the network (attempt $attempt of 3); trying again in $((attempt * 30)) s"
      sleep $((attempt * 30))
      continue
    fi
    rm -f "$log"
    return "$rc"
  done
}

# pip_retrying ARGS...: `pip install ARGS` (versions from constraints.txt), retrying network failures.
pip_retrying() {
  retrying "${PIP[@]}" "$@"
}

# check_disk DIR: a first install must fit on the disk that holds DIR (the venv). Measured
# 2026-12-17: the installed packages take 6.8 GiB (PyTorch 1.2, its CUDA libraries 3.0, triton 1.0) and the
# optimised Rust build 0.5-1.8 GiB, so below DEEPFUSE_MIN_FREE_GIB (default 8) the install cannot
# succeed: say so before anything is downloaded or created, rather than fail part-way with pip's
# "No space left on device". pip's cache of the downloaded wheels (3.4 GB) comes on top where it
# lives on the same disk.
check_disk() {
  local dir=$1 need_kib free_kib
  need_kib=$(( ${DEEPFUSE_MIN_FREE_GIB:-8} * 1024 * 1024 ))
  while [ ! -d "$dir" ]; do dir=$(dirname "$dir"); done
  free_kib=$(df -Pk "$dir" | awk 'NR == 2 {print $4}')
  if [[ "$free_kib" =~ ^[0-9]+$ ]] && [ "$free_kib" -lt "$need_kib" ]; then
    echo "error: installing deepfuse[all,dev] into $1 needs about ${DEEPFUSE_MIN_FREE_GIB:-8} GiB free on its disk" \
      "(6.8 GiB of packages, PyTorch's CUDA libraries most of it, and the Rust build); only" \
      "$(awk -v k="$free_kib" 'BEGIN {printf "%.1f", k / 1048576}') GiB is free there. Free some space," \
      "or set DEEPFUSE_VENV to a folder on a larger disk." >&2
    return 1
  fi
}

ensure_env() {
  # nothing installed yet (no PyTorch in the venv): check the room first
  if ! compgen -G "$VENV/lib/python3*/site-packages/torch" > /dev/null; then
    check_disk "$VENV"
  fi
  if [ ! -x "$VENV/bin/python" ]; then
    echo "==> creating $VENV"
    "$PY" -m venv "$VENV"
    # the venv's own pip may predate --resume-retries: this first upgrade (a small wheel) uses only
    # its own options
    retrying "$VENV/bin/python" -m pip install -q -c constraints.txt --upgrade pip
  fi
  echo "==> installing deepfuse[all,dev] (editable, Rust extension optimised), versions from constraints.txt"
  pip_retrying -e ".[all,dev]"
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
  # the package ships py.typed: its annotations must hold (configuration: pyproject.toml [tool.mypy])
  echo "==> mypy (python/deepfuse)"
  "$VENV/bin/python" -m mypy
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
    pip_retrying ziglang
    "$VENV/bin/maturin" build --release --zig --out dist "$@"
    ;;
  *)
    sed -n '2,9p' "$0"
    exit 2
    ;;
esac
