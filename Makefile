# dist-recon: the README's two commands are `make demo` and `make test`.
SHELL := /bin/bash
PY_BOOT ?= $(shell for p in python3.12 /root/.pyenv/versions/3.12.*/bin/python3.12 python3; do command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null && { command -v $$p; break; }; done)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test test-all bench demo demo-nomask quality budget tables tables-quick sizes clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@# Open3D's wheel links against libusb-1.0 at import time.
	@if ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then \
		echo "installing libusb-1.0-0 (needed by open3d)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	fi
	@test -x $(PY) || $(PY_BOOT) -m venv $(VENV)
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

test: setup
	$(PY) -m pytest -m "not slow" -n 2 --timeout=600

test-all: setup
	$(PY) -m pytest -n 2 --timeout=1800

bench: setup
	$(VENV)/bin/dist-bench renderer --out bench_out
	$(VENV)/bin/dist-bench silhouette --out bench_out
	$(VENV)/bin/dist-bench backward --out bench_out
	$(VENV)/bin/dist-bench meshing --out bench_out

demo: setup
	@if [ -f models/chair/specs.json ]; then \
		$(VENV)/bin/dist-recon examples/demo; \
	else \
		echo "make demo: the pipeline is here but the shipped chair prior (models/chair) is not yet;"; \
		echo "  with your own prior: $(VENV)/bin/dist-recon examples/demo prior_dir=<folder in DeepSDF layout>"; \
	fi

# The demo scene from its frames alone: masks estimated (observe.masks=estimate), COLMAP poses.
demo-nomask: setup
	$(VENV)/bin/dist-recon examples/demo observe.masks=estimate workdir=outputs/demo-nomask

# The pipeline's quality table (README): pmo_ground scenes of held-out shapes and of the priors'
# real validation meshes, true cameras and COLMAP.
quality: setup
	$(PY) -m pipeline.experiments.quality --categories chair plane car --n 10 5 5 --real --out docs/quality

# What accuracy costs in time in the fit (docs/reconstruction.md): the demo's Chamfer against
# its steps and rays a view, two seeds a cell, every cell from the same align; resumable.
budget: setup
	$(PY) -m pipeline.experiments.budget examples/demo --grid 512x300 1024x150 1024x300 2048x100 2048x150 \
		2048x200 2048x300 4096x150 --seeds 0 1 --out docs/budget

# DIST's evaluation tables (docs/tables.md): resumable; the committed ones are docs/tables/.
tables: setup
	$(VENV)/bin/dist-tables all
tables-quick: setup
	$(VENV)/bin/dist-tables sparse_depth --quick
	$(VENV)/bin/dist-tables camera --quick
	$(VENV)/bin/dist-tables video --quick

# What accuracy costs in time (README): four decoder sizes trained alike on 40 procedural chairs
# (150 epochs), each evaluated on 10 held-out chairs (400 steps of 2000 samples, meshes at 128^3).
SIZES := 8x512:256 8x256:128 6x192:64 4x128:32
sizes: setup
	@for s in $(SIZES); do \
		shape=$${s%%:*}; code=$${s##*:}; n=$${shape%%x*}; w=$${shape##*x}; \
		dims=$$(printf "$$w,%.0s" $$(seq $$n)); dims="[$${dims%,}]"; \
		$(VENV)/bin/dist-train prior=chair out=runs/sizes/chair-$$shape "prior.decoder.dims=$$dims" \
			prior.decoder.code_size=$$code "prior.decoder.latent_in=[$$((n / 2))]" "prior.source.train_seeds=[0,40]" \
			"prior.source.meshes=[]" prior.training.init_from=null prior.training.lr_decoder=5e-4 \
			prior.training.epochs=150 prior.training.lr_halve_every=50 \
			prior.training.threads=1 prior.eval.n_test=10 prior.eval.n_train=5 prior.eval.iters=400 \
			prior.eval.samples_per_iter=2000 || exit 1; \
		$(PY) -m pipeline.priors.evaluate --prior runs/sizes/chair-$$shape --threads 1 || exit 1; \
	done
	$(PY) -m pipeline.priors.evaluate --compare $(foreach s,$(SIZES),runs/sizes/chair-$(firstword $(subst :, ,$(s)))) | tee docs/decoder_sizes.md

clean:
	rm -rf $(VENV) bench_out .pytest_cache
