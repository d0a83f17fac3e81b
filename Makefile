# The README's two commands: `make demo` and `make test`. Both create .venv when missing.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
EXTRAS ?= train,dev
DEMO_DIR ?= demo

.PHONY: demo test venv system-deps bench heldout clean

$(STAMP): pyproject.toml constraints.txt
	@$(MAKE) --no-print-directory system-deps
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt -e '.[$(EXTRAS)]'
	@touch $(STAMP)

venv: $(STAMP)

# Headless OpenGL (Mesa EGL / llvmpipe) for pyrender; installed only when missing and root.
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1 '; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing Mesa EGL (libegl1 libegl-mesa0 libgl1-mesa-dri libgles2)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 >/dev/null; \
	  else \
	    echo "warning: libEGL.so.1 not found; RGB rendering needs Mesa EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)"; \
	  fi; \
	fi

# Small CPU settings: a resnet18 at 76 px learns the demo solids in a couple of minutes.
DEMO_FIT ?= --backbone resnet18 --input-size 76 --head-channels 64 --batch-size 16 --lr 3e-3 \
	--warmup-steps 20 --epochs 30 --threads 2 --workers 1

demo: $(STAMP)
	$(VENV)/bin/thickgen demo --out $(DEMO_DIR)
	$(VENV)/bin/train-geometry fit --data $(DEMO_DIR)/shards --out $(DEMO_DIR)/run --overwrite $(DEMO_FIT)
	$(VENV)/bin/train-geometry eval --checkpoint $(DEMO_DIR)/run/best.pt --data $(DEMO_DIR)/shards \
	  --split val --out $(DEMO_DIR)/eval.json
	@echo
	@echo "demo outputs:"
	@echo "  shards       $(DEMO_DIR)/shards (thickgen verify / stats / preview read them)"
	@echo "  preview      $(DEMO_DIR)/preview.png"
	@echo "  checkpoint   $(DEMO_DIR)/run/best.pt (config: $(DEMO_DIR)/run/config.yaml, metrics: $(DEMO_DIR)/run/metrics.csv)"
	@echo "  evaluation   $(DEMO_DIR)/eval.json (worst cases: $(DEMO_DIR)/eval_worst.png, per category $(DEMO_DIR)/eval_worst_<kind>.png)"

# Held-out protocol (docs/train.md): train on solids + YCB, test on real meshes from other
# packages. About an hour on 2 cores; HELDOUT_ARGS=--quick runs the chain in a few minutes.
HELDOUT_DIR ?= heldout
HELDOUT_ARGS ?=

heldout: $(STAMP)
	$(PY) scripts/heldout_protocol.py --out $(HELDOUT_DIR) $(HELDOUT_ARGS)

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) scripts/bench_thickness.py

clean:
	rm -rf $(VENV) $(DEMO_DIR) $(HELDOUT_DIR) .pytest_cache
