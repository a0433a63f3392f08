# Scan Changes: two commands do everything on a fresh machine.
#   make demo   set up .venv, then detect changes on the bundled demo pair
#   make test   set up .venv, then run the test suite
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: setup demo test test-fast test-extension calibrate benchmark bench extension clean

setup: $(STAMP)

$(STAMP): requirements.txt requirements-dev.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt -r requirements-dev.txt
	# embreex declares numpy>=2 but works with 1.26; --no-deps keeps numpy pinned.
	$(PY) -m pip install --quiet --no-deps embreex==4.4.0.post1
	$(PY) -c "import bpy, numpy, embreex, pycut_pursuit, onnxruntime, cv2; assert numpy.__version__.startswith('1.26')"
	$(PY) -m ruff --version
	touch $(STAMP)

demo: setup
	$(PY) headless/run.py demo --out out/demo

# Lint and format check first (ruff, configured in pyproject.toml), then the tests.
test: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m pytest -q tests

# The extension as users get it: the real linux-x64 zip with its cp311 and cp313 wheels,
# installed with Blender's own installer into six clean venvs (out/matrix/, made once):
# bpy 4.2 / 4.5 / 5.0 (Python 3.11) and 5.2 / 5.3 (pyenv's Python 3.13), each with the
# NumPy its Blender bundles, and bpy 4.2 with the NumPy 2 pip gives it; then import ->
# detect -> export -> command line -> clear on the demo pair in each (docs/extension.md).
test-extension: setup
	$(PY) headless/extension_matrix.py

test-fast: setup
	$(PY) -m pytest -q tests/core

# The tuning runs and the confidence fit; every choice is made here, on tuning seeds only:
# real-frame seeds 0-5, 9, 14 and 18 (1, 4, 5 and then 9, 14, 18 were report seeds, each
# set looked at once and then made tuning seeds, see docs/benchmark.md) and sensor-tier
# seeds 0 and 2. Writes addon/core/data/confidence.json: each method's logistic model
# (chosen by leave-one-run-out over both tiers' runs) and the default min_confidence
# (headless/calibrate.py).
TUNE_METHODS := sam-depth,seeds
TUNE_RUNS := $(foreach s,0 1 2 3 4 5 9 14 18,out/bench_hololens_seed$(s):out/bench_hololens_seed$(s)_tune) \
	$(foreach s,0 2,out/bench_sensor_seed$(s):out/bench_sensor_seed$(s)_tune)
calibrate: setup
	for s in 0 1 2 3 4 5 9 14 18; do $(PY) headless/run_benchmark.py --realism hololens --seed $$s --root out/bench_hololens_seed$$s --out out/bench_hololens_seed$${s}_tune --methods $(TUNE_METHODS) || exit 1; done
	for s in 0 2; do $(PY) headless/run_benchmark.py --realism sensor --seed $$s --root out/bench_sensor_seed$$s --out out/bench_sensor_seed$${s}_tune --methods $(TUNE_METHODS) || exit 1; done
	$(PY) headless/calibrate.py --method sam-depth --set-default --write --runs $(TUNE_RUNS)
	$(PY) headless/calibrate.py --method seeds --write --runs $(TUNE_RUNS)

# The benchmark. README's headlines pool the report seeds (no choice looked at them), with
# 95 % bootstrap intervals: the sensor tier (every scan reconstructed from simulated depth
# frames; seeds 1, 4, 5) and the real-frame tier (23, 25, 38: each shares about half its
# frames with any tuning seed's), each running the default method, its seeds-only ablation
# (the two with a fitted confidence) and the c2c baseline. Then every method on the sensor
# tuning seeds 0, 2, 3 and on the exact tier (ray-cast surfaces); tables in docs/benchmark.md.
REPORT_METHODS := sam-depth,seeds,c2c
benchmark: setup
	$(PY) headless/run_benchmark.py --realism sensor --root out/bench_sensor --out out/bench_sensor_run --methods $(REPORT_METHODS) --readme docs/benchmark.md --marker benchmark
	$(PY) headless/run_benchmark.py --realism sensor --seed 4 --root out/bench_sensor_seed4 --out out/bench_sensor_seed4_run --methods $(REPORT_METHODS) --readme docs/benchmark.md --marker benchmark-report4
	$(PY) headless/run_benchmark.py --realism sensor --seed 5 --root out/bench_sensor_seed5 --out out/bench_sensor_seed5_run --methods $(REPORT_METHODS) --readme docs/benchmark.md --marker benchmark-report5
	$(PY) headless/pool_seeds.py --methods $(REPORT_METHODS) --readme README.md --marker benchmark-headline --runs out/bench_sensor:out/bench_sensor_run out/bench_sensor_seed4:out/bench_sensor_seed4_run out/bench_sensor_seed5:out/bench_sensor_seed5_run
	$(PY) headless/run_benchmark.py --realism hololens --seed 23 --root out/bench_hololens_seed23 --out out/bench_hololens_seed23_run --methods $(REPORT_METHODS) --readme docs/benchmark.md --marker benchmark-hololens23
	$(PY) headless/run_benchmark.py --realism hololens --seed 25 --root out/bench_hololens_seed25 --out out/bench_hololens_seed25_run --methods $(REPORT_METHODS) --readme docs/benchmark.md --marker benchmark-hololens25
	$(PY) headless/run_benchmark.py --realism hololens --seed 38 --root out/bench_hololens_seed38 --out out/bench_hololens_seed38_run --methods $(REPORT_METHODS) --readme docs/benchmark.md --marker benchmark-hololens38
	$(PY) headless/pool_seeds.py --methods $(REPORT_METHODS) --readme README.md --marker benchmark-headline-hololens --runs out/bench_hololens_seed23:out/bench_hololens_seed23_run out/bench_hololens_seed25:out/bench_hololens_seed25_run out/bench_hololens_seed38:out/bench_hololens_seed38_run
	$(PY) headless/run_benchmark.py --realism sensor --seed 0 --root out/bench_sensor_seed0 --out out/bench_sensor_seed0_run --readme docs/benchmark.md --marker benchmark-tuning
	$(PY) headless/run_benchmark.py --realism sensor --seed 2 --root out/bench_sensor_seed2 --out out/bench_sensor_seed2_run --readme docs/benchmark.md --marker benchmark-tuning2
	$(PY) headless/run_benchmark.py --realism sensor --seed 3 --root out/bench_sensor_seed3 --out out/bench_sensor_seed3_run --readme docs/benchmark.md --marker benchmark-tuning3
	$(PY) headless/run_benchmark.py --realism exact --root out/bench_data --out out/bench --readme docs/benchmark.md --marker benchmark-exact

# Speed and memory of the stages (each rewrites its block in docs/speed.md).
bench: setup
	$(PY) headless/bench.py render --readme docs/speed.md
	$(PY) headless/bench.py detect --readme docs/speed.md

# The Blender extension zips in dist/, one per platform (the linux-x64 cp311 pycut-pursuit
# wheel is compiled from its sdist: a C++ compiler, a few minutes once, kept in wheels/).
extension: setup
	$(PY) headless/build_extension.py --output-dir dist

clean:
	rm -rf $(VENV) out dist
