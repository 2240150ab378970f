# Two commands: `make serve` and `make test`. Everything else is installed from pyproject.toml.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: serve test bench clean

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(VENV)/.installed: $(BIN)/activate pyproject.toml
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

# The HTTP service (issue 5) is not built yet: until it is, `make serve` runs the local
# end-to-end demo of the CLI on a synthetic material, writing into out/demo.
serve: $(VENV)/.installed
	@echo "sparsebtf: the HTTP service is not built yet; running the end-to-end CLI demo in out/demo"
	mkdir -p out/demo
	cd out/demo && ../../$(BIN)/sparsebtf synth leather.npy --material leather --size 20 --sampling ubo2003 --seed 1
	cd out/demo && ../../$(BIN)/sparsebtf compress leather.npy -o leather.sbtf --preset 16 --samples 16 --max-outer 6 --backend numpy
	cd out/demo && ../../$(BIN)/sparsebtf info leather.sbtf
	cd out/demo && ../../$(BIN)/sparsebtf report leather.sbtf --reference leather.npy
	cd out/demo && ../../$(BIN)/sparsebtf decompress leather.sbtf -o preview.png --theta-l 45 --phi-l 30 --theta-v 30 --phi-v 200
	@echo "sparsebtf: wrote out/demo/leather.sbtf and out/demo/preview.png"

test: $(VENV)/.installed
	$(BIN)/python -m pytest -q

bench: $(VENV)/.installed
	$(BIN)/python bench/encode.py

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
