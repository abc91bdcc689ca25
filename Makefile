# cfabs — set-up and everyday commands. On a fresh machine `make demo` or
# `make test` installs everything into .venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test demo lint bench clean lock

install: $(STAMP)

# The development toolchain (ruff, mypy, stubs, pytest, hypothesis, and every other package of the venv) is
# pinned by constraints-dev.txt so that a fresh machine lints and tests what main was checked with.
CONSTRAINTS := constraints-dev.txt
EXTRAS := .[dev,plot,storm,cluster]

$(STAMP): pyproject.toml $(CONSTRAINTS)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -c $(CONSTRAINTS) --upgrade pip
	$(BIN)/python -m pip install --quiet -c $(CONSTRAINTS) -e '$(EXTRAS)'
	touch $(STAMP)

# Re-resolve the development environment to the newest releases pyproject.toml admits and rewrite
# constraints-dev.txt (then run `make lint test` and commit it with the versions that changed).
lock:
	rm -rf .venv-lock
	$(PYTHON) -m venv .venv-lock
	.venv-lock/bin/python -m pip install --quiet --upgrade pip
	.venv-lock/bin/python -m pip install --quiet -e '$(EXTRAS)'
	sed -n '/^#/p' $(CONSTRAINTS) > $(CONSTRAINTS).new
	.venv-lock/bin/python -m pip freeze --all --exclude-editable | grep -v -e '^cfabs' -e '^setuptools==' >> $(CONSTRAINTS).new
	mv $(CONSTRAINTS).new $(CONSTRAINTS)
	rm -rf .venv-lock

test: $(STAMP)
	$(BIN)/python -m pytest -q

demo: $(STAMP)
	@echo "== check: the traffic ring's printed certificate holds"
	$(BIN)/cfabs check specs/traffic-ring-50.yaml
	@echo "== check: case study 1's printed certificates fail once the lifting is exact (exit 1 expected)"
	-$(BIN)/cfabs check specs/case1-unstabilizable.yaml
	@echo "== the main job on a bundled spec: certify, abstract, bound, simulate"
	$(BIN)/cfabs certify specs/case1-small-noise.yaml --out out/case1-small-noise-certified.yaml --force
	$(BIN)/cfabs abstract out/case1-small-noise-certified.yaml --out out/mdps-small --force
	$(BIN)/cfabs bound out/case1-small-noise-certified.yaml --mdps out/mdps-small
	$(BIN)/cfabs simulate out/case1-small-noise-certified.yaml --mdps out/mdps-small --runs 20000 --seed 0
	@echo "== cfabs is $(BIN)/cfabs: run '. $(BIN)/activate' once per shell to type the README's commands as printed"

lint: $(STAMP)
	$(BIN)/ruff check cfabs tests bench
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python bench/bench_check.py
	cd bench && ../$(BIN)/python bench_certify.py
	$(BIN)/python bench/bench_simulate.py
	$(BIN)/python bench/bench_abstract.py
	$(BIN)/python bench/bench_lattice_dp.py
	$(BIN)/python bench/bench_closed_loop.py
	$(BIN)/python bench/bench_scale.py
	$(BIN)/python bench/bench_verify.py
	$(BIN)/python bench/bench_prism.py
	$(BIN)/python bench/bench_impact.py
	$(BIN)/python bench/bench_lattice_memory.py
	$(BIN)/python bench/bench_envelope.py
	$(BIN)/python bench/bench_certify_small.py
	$(BIN)/python bench/bench_arch.py
	$(BIN)/python -m pytest -q -m slow

clean:
	rm -rf $(VENV) .venv-lock build *.egg-info .pytest_cache
