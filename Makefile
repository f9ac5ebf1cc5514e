# One command sets up and runs each job; setup is idempotent (see setup.sh).
.PHONY: setup demo test test-all bench clean

setup:
	./setup.sh

demo: setup
	.venv/bin/render-demo examples/wiggle.glb --out out/demo --overwrite

test: setup
	.venv/bin/python -m pytest -q

test-all: setup
	.venv/bin/python -m pytest -q -m ""

bench: setup
	.venv/bin/python tests/benchmarks/render_bench.py

clean:
	rm -rf out .venv .tools
