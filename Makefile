# One command sets up and runs each job; setup is idempotent (see setup.sh).
.PHONY: setup example demo test test-all bench bench-refine clean

setup:
	./setup.sh

# The main job: video + reference mesh -> animated mesh (feed-forward + 200 refinement iterations).
example: setup
	.venv/bin/refine examples/wiggle_front.mp4 --mesh examples/wiggle_frame0.ply --out out/wiggle --overwrite

demo: setup
	.venv/bin/render-demo examples/wiggle.glb --out out/demo --overwrite

test: setup
	.venv/bin/python -m pytest -q

test-all: setup
	.venv/bin/python -m pytest -q -m ""

bench: setup
	.venv/bin/python tests/benchmarks/render_bench.py

bench-refine: setup
	.venv/bin/python tests/benchmarks/refine_bench.py

clean:
	rm -rf out .venv .tools
