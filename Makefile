# `make demo` and `make test` each bootstrap .venv on a fresh machine, then do their job.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test docs lint bench clean

# The bootstrap prints one line, then only real errors: pip's -qq shows errors only (no warnings, such as
# setuptools' "Editable installation" note, which every editable install of this layout emits; the package
# configuration itself builds without a warning, which tests/test_install.py checks).
# torch first and pinned: the local CPU wheel (any other request pulls a multi-GB CUDA build).
PIP_QUIET := -qq

$(STAMP): pyproject.toml
	@echo "Setting up $(VENV) (dependencies and an editable install of this checkout)..."
	@$(PYTHON) -m venv $(VENV)
	@$(BIN)/pip install $(PIP_QUIET) --upgrade pip
	@$(BIN)/pip install $(PIP_QUIET) torch==2.13.0
	@$(BIN)/pip install $(PIP_QUIET) -e '.[dev,docs]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/keyservo demo

test: $(STAMP)
	$(BIN)/python -m pytest

# the docs site (MkDocs, Material) into site/; --strict: a broken link, a missing figure or a page left out fails
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/keyservo bench --profile panda-3j5kp --detector aruco --frames 200

clean:
	rm -rf $(VENV) runs site .pytest_cache
