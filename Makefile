# flo: `make demo` and `make test` bootstrap .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: demo test test-slow lint bench fuzz compose-test models venv clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/flo demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

test: $(STAMP) lint
	$(BIN)/pytest

test-slow: $(STAMP)
	$(BIN)/pytest -m slow

# 10,000 fuzzed requests against a live mesh (tests/test_fuzz.py; make test sends 300)
fuzz: $(STAMP)
	FLO_FUZZ_EXAMPLES=10000 $(BIN)/pytest tests/test_fuzz.py -s -p no:cacheprovider --timeout 3600

# docker-compose.yml on a Docker engine of this machine, installed and started if missing (root; skips with a
# message where none can start): build, up, services alive, a goal and a CEM job through it, a crash
# restarted, down. scripts/compose_test.py.
compose-test: $(STAMP)
	$(BIN)/python scripts/compose_test.py

bench: $(STAMP)
	$(BIN)/python -m benchmarks $(BENCH)

# The shipped goal classifiers, remade from scratch with their recorded recipes (hours on 2 cores; not in CI).
# rope: one net that sees each image as the rope's silhouette, centred on its centre of mass and magnified twice
# (--centre 2.0), beside where the camera's view was (--view-mask), trained on data whose tasks also hold their
# goal shape turned, mirrored, bent a little too far and cut by the view's edge as negatives (docs/design-notes.md,
# "The rope's shape alone", "Ropes cut by the view", "Turned, mirrored and near-miss goal shapes")
ROPE_EDGE_DATA := flo datagen rope --workers 1 --count twist_negatives=10 --count near_negatives=10 --count edge_negatives=10 --out data/rope-twist-edge
ROPE_FLO := flo meta-train rope --data data/rope-twist-edge --centre 2.0 --view-mask --iterations 3000 --val-every 500 --checkpoint-every 500 --threads 1 --seed 0 --runs runs/rope-c20em-s0
# nav: 300 training tasks, close-up views of each room's distractors as its own negatives, conv layers first
# pretrained to name the target's kind, 30 % of each query's negatives from kinds of the target's colour or shape
# (docs/design-notes.md, "Shape, not only colour"). The autoencoder trains on the default data/nav.
NAV_DATA := flo datagen nav --out data/nav-big --count train_tasks=300
NAV_NEAR := python scripts/nav_lookalike_negatives.py --data data/nav-big --out data/nav-big-near --per-distractor 8 --per-lookalike 12 --range 25 90 --tag near
# Three nets of that recipe (seeds 4, 5, 6) make one ensemble, whose goals fire only where all three fire
# (docs/design-notes.md, "An ensemble of FLO nets").
NAV_RECIPE := --data data/nav-big-near --feature-pretrain 3000 --iterations 6000 --val-every 1000 --checkpoint-every 500 --threads 1 --own-negatives-fraction 0.5 --similar-negatives-fraction 0.3
NAV_FLO := flo meta-train nav --runs runs/nav-pt-near --seed 4 $(NAV_RECIPE)
NAV_FLO_5 := flo meta-train nav --runs runs/nav-ens-s5 --seed 5 $(NAV_RECIPE)
NAV_FLO_6 := flo meta-train nav --runs runs/nav-ens-s6 --seed 6 $(NAV_RECIPE)
NAV_ENSEMBLE := flo ensemble nav --runs runs/nav-ens3 --members runs/nav-pt-near/nav/flo.safetensors runs/nav-ens-s5/nav/flo.safetensors runs/nav-ens-s6/nav/flo.safetensors
# arrange: conv layers first pretrained to say where the object of each colour and shape stands (docs/design-notes.md,
# "Where objects stand"); --own-negatives-fraction 0 keeps the random stream of the measured run (its own negatives
# are all of its negatives, so the fraction changes nothing else)
ARRANGE_FLO := flo meta-train arrange --data data/arrange-big --runs runs/big64 --filters 64 --learn-inner-lr --feature-pretrain 2000 --feature-pretrain-target position --iterations 3000 --lr-drop-at 2200 --val-every 500 --checkpoint-every 500 --own-negatives-fraction 0 --threads 1
# and its goals scoring each frame with the objects of other colours painted out, look-alikes both with and without
# each other, a one-colour pair's two objects told apart by outline (docs/design-notes.md, "The goal's own pair
# alone: views", "A one-colour pair told apart by outline")
ARRANGE_VIEWS := flo views arrange --from runs/big64/arrange/flo.safetensors --runs runs/big64-views --views strict
models: $(STAMP)
	$(BIN)/flo datagen rope && $(BIN)/flo train-ae rope
	$(BIN)/$(ROPE_EDGE_DATA) && $(BIN)/$(ROPE_FLO) && cp runs/classifier/rope/ae.safetensors runs/rope-c20em-s0/rope/
	$(BIN)/python scripts/ship_classifier.py rope --runs runs/rope-c20em-s0 --data data/rope-twist-edge --datagen "$(ROPE_EDGE_DATA)" \
		--ae-command "flo train-ae rope" --command "$(ROPE_FLO)"
	cp runs/rope-c20em-s0/rope/flo.safetensors runs/classifier/rope/  # what the service here uses
	$(BIN)/$(NAV_DATA) && $(BIN)/$(NAV_NEAR) && $(BIN)/$(NAV_FLO) && $(BIN)/$(NAV_FLO_5) && $(BIN)/$(NAV_FLO_6)
	$(BIN)/$(NAV_ENSEMBLE)
	$(BIN)/flo datagen nav && $(BIN)/flo train-ae nav
	$(BIN)/python scripts/ship_classifier.py nav --runs runs/nav-ens3 --data data/nav-big-near \
		--command "$(NAV_FLO) && $(NAV_FLO_5) && $(NAV_FLO_6) && $(NAV_ENSEMBLE)" --datagen "$(NAV_DATA) && $(NAV_NEAR)"
	mkdir -p runs/classifier/nav && cp runs/nav-ens3/nav/flo.safetensors runs/classifier/nav/  # what the service here uses
	$(BIN)/python scripts/ship_classifier.py nav --ae-only --ae-command "flo train-ae nav"
	$(BIN)/flo datagen arrange --out data/arrange-big --count train_tasks=880 && $(BIN)/$(ARRANGE_FLO)
	$(BIN)/flo train-ae arrange --data data/arrange-big --runs runs/big64
	$(BIN)/$(ARRANGE_VIEWS) && cp runs/big64/arrange/ae.safetensors runs/big64-views/arrange/
	$(BIN)/python scripts/ship_classifier.py arrange --runs runs/big64-views --data data/arrange-big \
		--command "$(ARRANGE_FLO) && $(ARRANGE_VIEWS)" \
		--datagen "flo datagen arrange --out data/arrange-big --count train_tasks=880" \
		--ae-command "flo train-ae arrange --data data/arrange-big --runs runs/big64"

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache
