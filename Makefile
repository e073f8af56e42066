# make run    - install into .venv, then the main job: the DMC table on two tasks (sweeps/mujoco_quick.yaml, ~50 min)
# make mujoco - the seven-task DMC table (sweeps/mujoco.yaml) -> reports/mujoco.* (hours: the humanoid experts)
# make test   - install into .venv, then the test suite (the long tests are marked slow and skipped)
# make smoke  - the whole pipeline on cartpole-balance with tiny budgets (~2 minutes)
# make driving - the NoCrash-style driving table (sweeps/cilrs_main.yaml) -> reports/cilrs_main.*
# make libero  - the LIBERO table (+experiment=libero_awq: four suites, days of CPU, resumable); make libero-experts: the scripted expert's record
# make deploy-bench - ONNX Runtime latency / size / memory of the exported policies -> reports/deploy.*
PY := .venv/bin/python
STAMP := .venv/.installed-$(shell cat pyproject.toml | sha1sum | cut -c1-12)

.PHONY: install run mujoco test test-all smoke report bench driving libero libero-experts deploy-bench clean-cache

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0     # the CPU build, before anything that depends on torch
	$(PY) -m pip install -q -e '.[test]'
	rm -f .venv/.installed-* && touch $@

install: $(STAMP)

run: install
	$(PY) -m sqil_exp.sweep sweeps/mujoco_quick.yaml

mujoco: install
	$(PY) -m sqil_exp.sweep sweeps/mujoco.yaml

test: install
	$(PY) -m pytest -q

test-all: install
	$(PY) -m pytest -q -m "slow or not slow"

smoke: install
	$(PY) -m sqil_exp +experiment=smoke

report: install
	$(PY) -m sqil_exp.report sweeps/mujoco_quick.yaml

bench: install
	$(PY) benchmarks/objective_cost.py

driving: install
	$(PY) -m sqil_exp.sweep sweeps/cilrs_main.yaml

libero: install
	$(PY) -m sqil_exp +experiment=libero_awq

libero-experts: install
	$(PY) scripts/libero_experts.py --suites libero_object libero_spatial libero_goal libero_10 --episodes 10

deploy-bench: install
	$(PY) -m pip install -q -e '.[bench]'
	$(PY) benchmarks/deploy.py

clean-cache:
	rm -rf .cache
