# facecli pipeline: raw scans -> cleaned -> landmarks -> registered -> pruned -> aligned -> model.
# Variables (override on the command line): DATA, OUT, TEMPLATE and the per-stage option strings.
DATA ?= sample_data
OUT ?= build
CLEAN_OPTS ?=
ANNOTATE_OPTS ?=
REGISTER_OPTS ?=
TEXWARP_OPTS ?=
ALIGN_OPTS ?=
PCA_OPTS ?=
EVALUATE_OPTS ?=
PYTHON ?= python3

VENV := .venv
PY := $(VENV)/bin/python
FACECLI := $(VENV)/bin/facecli
STAMP := $(VENV)/.installed-stamp

NAMES := $(sort $(basename $(notdir $(wildcard $(DATA)/scans/*.ply $(DATA)/scans/*.obj))))
TEMPLATE ?= $(or $(strip $(shell cat $(DATA)/template.txt 2>/dev/null)),$(firstword $(NAMES)))

.DELETE_ON_ERROR:
.PHONY: all test test-fast lint bench sample-data clean venv check-data

# naming every per-scan file keeps make from treating them as intermediate (and deleting them)
PER_SCAN := $(foreach d,clean full registered,$(NAMES:%=$(OUT)/$(d)/%.ply)) \
  $(NAMES:%=$(OUT)/landmarks/%.json) $(NAMES:%=$(OUT)/textures/%.exr)

FIGURES := $(addprefix $(OUT)/figures/,$(foreach k,modes variance,$(foreach p,combined shape texture,$(k)_$(p).png)))
REGISTRATION_FIGURES := $(NAMES:%=$(OUT)/figures/registration_%.png)

all: $(PER_SCAN) $(OUT)/model.npz $(OUT)/synth/mean.ply $(FIGURES) $(REGISTRATION_FIGURES) \
  $(OUT)/evaluation.json

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt scripts/system-deps.sh
	sh scripts/system-deps.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[test]'
	touch $@

check-data: | $(STAMP)
	@test -n "$(NAMES)" || { echo "make: no scans (.ply or .obj) in $(DATA)/scans" >&2; exit 2; }
	@$(FACECLI) check-data $(DATA) --template '$(TEMPLATE)' -q

# --- per scan ------------------------------------------------------------------------------
$(OUT)/clean/%.ply: $(DATA)/scans/%.ply | check-data
	$(FACECLI) clean $< -o $@ $(CLEAN_OPTS)
$(OUT)/clean/%.ply: $(DATA)/scans/%.obj | check-data
	$(FACECLI) clean $< -o $@ $(CLEAN_OPTS)

LANDMARK_RULE = $(FACECLI) annotate-import $< --mesh $(word 2,$^) -o $@ $(ANNOTATE_OPTS)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.pp $(OUT)/clean/%.ply
	$(LANDMARK_RULE)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.csv $(OUT)/clean/%.ply
	$(LANDMARK_RULE)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.json $(OUT)/clean/%.ply
	$(LANDMARK_RULE)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.fcsv $(OUT)/clean/%.ply
	$(LANDMARK_RULE)

# every scan against the full (cleaned) template; the pipeline refines the paper's TPS warp
# (docs/method.md), REGISTER_OPTS="--refine 0" gives the paper's registration exactly
REFINE := --refine 20
$(OUT)/full/%.ply: $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json $(OUT)/clean/%.ply $(OUT)/landmarks/%.json
	$(FACECLI) register $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json \
	  $(OUT)/clean/$*.ply $(OUT)/landmarks/$*.json -o $@ $(REFINE) $(REGISTER_OPTS)

# --- all scans: prune the template from every registration, then crop each (cheap) ---------
$(OUT)/template/template.ply $(OUT)/template/template.json &: $(NAMES:%=$(OUT)/full/%.ply)
	$(FACECLI) prune $^ --template $(OUT)/clean/$(TEMPLATE).ply \
	  --template-landmarks $(OUT)/landmarks/$(TEMPLATE).json -o $(OUT)/template/template.ply

$(OUT)/registered/%.ply: $(OUT)/full/%.ply $(OUT)/template/template.ply
	$(FACECLI) crop $< --template $(OUT)/template/template.ply -o $@

$(OUT)/textures/%.exr: $(OUT)/clean/%.ply $(OUT)/landmarks/%.json $(OUT)/registered/%.ply $(OUT)/template/template.ply
	$(FACECLI) texwarp $(OUT)/clean/$*.ply $(OUT)/landmarks/$*.json --template $(OUT)/template/template.ply \
	  --registered $(OUT)/registered/$*.ply -o $@ $(TEXWARP_OPTS)

$(OUT)/aligned.npz: $(NAMES:%=$(OUT)/registered/%.ply) $(NAMES:%=$(OUT)/textures/%.exr)
	$(FACECLI) align $(NAMES:%=$(OUT)/registered/%.ply) --textures $(OUT)/textures -o $@ $(ALIGN_OPTS)

$(OUT)/model.npz: $(OUT)/aligned.npz
	$(FACECLI) pca $< -o $@ $(PCA_OPTS)

# the mean face and the first three modes at -3, 0 and +3 standard deviations
$(OUT)/synth/mean.ply: $(OUT)/model.npz
	$(FACECLI) synth $< --modes 3 --sd 3 -o $(OUT)/synth/face.ply
	$(FACECLI) synth $< -o $@

# --- figures: mode sheets, variance plots, one registration check per scan -------------------
$(FIGURES) &: $(OUT)/model.npz
	$(FACECLI) render figures $< -o $(OUT)/figures

$(OUT)/figures/registration_%.png: $(OUT)/registered/%.ply $(OUT)/clean/%.ply
	$(FACECLI) render registration $^ -o $@

# model and registration measures; plots in $(OUT)/figures/evaluation_*.png
$(OUT)/evaluation.json: $(OUT)/model.npz $(OUT)/aligned.npz $(OUT)/template/template.ply \
    $(NAMES:%=$(OUT)/registered/%.ply) $(NAMES:%=$(OUT)/full/%.ply) $(wildcard $(DATA)/gt/*_gt.npz)
	$(FACECLI) evaluate $(OUT) --data $(DATA) -o $@ $(EVALUATE_OPTS)

# --- development ---------------------------------------------------------------------------
test: lint
	$(PY) -m pytest -q --durations=15

# the fast core (no make, no pipeline builds): the edit-run loop, under a minute
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not build"

lint: $(STAMP)
	$(PY) -m ruff check facecli tests bench scripts

bench: $(STAMP)
	$(PY) bench/bench.py --data $(DATA)

sample-data: $(STAMP)
	rm -rf sample_data.new
	$(FACECLI) simulate sample_data.new --scans 15 --seed 2003
	rm -rf sample_data && mv sample_data.new sample_data

clean:
	rm -rf $(OUT)
