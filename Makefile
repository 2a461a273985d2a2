# The two set-up commands of the README are `make run` and `make test`; both install what they
# need on a fresh machine with a Rust toolchain and Python 3.

.PHONY: run test lint bench eval fixtures python-deps

# Build in release mode and run the service (HTTP 127.0.0.1:8080, gRPC 127.0.0.1:50051).
run:
	cargo run --release -- serve

# The whole test suite (unit, integration, reference fixtures, acceptance on ../shared when present).
test:
	cargo test

lint:
	cargo fmt --all -- --check
	cargo clippy --all-targets -- -D warnings

# Python packages of the reference side of the benchmarks and of the fixture script.
python-deps:
	python3 -m pip install --quiet numpy scipy scikit-learn

bench: python-deps
	cargo run --release -- bench clustering

eval:
	cargo run --release -- eval table-2-2

fixtures: python-deps
	python3 scripts/make_fixtures.py
