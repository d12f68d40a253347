# Developer recipes; each delegates to scripts/dev.sh, which also works without `just`.

default:
    @just --list

# rebuild the Rust extension into the editable install
develop:
    bash scripts/dev.sh develop

# Rust unit tests + pytest suite
test *ARGS:
    bash scripts/dev.sh test {{ARGS}}

# rustfmt and clippy (-D warnings), with and without the python feature
lint:
    bash scripts/dev.sh lint

# throughput benchmarks (print machine, configuration, both sides of every ratio)
bench *ARGS:
    bash scripts/dev.sh bench {{ARGS}}

# the end-to-end demo on synthetic data
demo *ARGS:
    bash scripts/dev.sh demo {{ARGS}}
