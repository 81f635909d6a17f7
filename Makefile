# Set-up, tests and the main job. `make test` and `make demo` do all the set-up they need.
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
EGL    := libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libgles2
PYTHON ?= python3.11

.PHONY: setup test demo egl clean

setup: egl $(STAMP)

# Debian's EGL/Mesa libraries for headless software rendering (MUJOCO_GL=egl).
egl:
	@missing=""; for p in $(EGL); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -q && apt-get install -y -q --no-install-recommends $$missing; \
	  else sudo apt-get update -q && sudo apt-get install -y -q --no-install-recommends $$missing; fi; \
	fi

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

demo: setup
	$(BIN)/ovmm run scenarios/disambig_three.yaml

clean:
	rm -rf $(VENV) runs
