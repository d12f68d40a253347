# Developer recipes; each delegates to scripts/dev.sh, which also works without `just`.

default:
    @just --list

# rebuild the Rust extension into the editable install (optimised, with symbols for profiling)
develop:
    bash scripts/dev.sh develop

# what CI runs: lint, stub check, Rust unit tests, pytest suite
test *ARGS:
    bash scripts/dev.sh test {{ARGS}}

# cargo fmt --check, clippy -D warnings (with and without the python feature), ruff check and format --check, mypy
lint:
    bash scripts/dev.sh lint

# throughput benchmarks (print machine, configuration, both sides of every ratio)
bench *ARGS:
    bash scripts/dev.sh bench {{ARGS}}

# the end-to-end demo on synthetic data
demo *ARGS:
    bash scripts/dev.sh demo {{ARGS}}

# a stripped manylinux_2_28 wheel in dist/
wheel *ARGS:
    bash scripts/dev.sh wheel {{ARGS}}
