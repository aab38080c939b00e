# facecli pipeline: raw scans -> cleaned -> landmarks -> registered -> pruned -> aligned -> model.
# Variables (override on the command line): DATA, OUT, TEMPLATE and the per-stage option strings.
# Needs GNU make 4.3 or later (grouped targets `&:`); docs/makefile.md.
DATA ?= sample_data
OUT ?= build
CLEAN_OPTS ?=
ANNOTATE_OPTS ?=
AUTO_OPTS ?=
REGISTER_OPTS ?=
PRUNE_OPTS ?=
TEXWARP_OPTS ?=
ALIGN_OPTS ?=
PCA_OPTS ?=
EVALUATE_OPTS ?=
# how many annotated scans (the first by name, besides the template) give the template's
# consensus landmarks (a first registration pass each; it cut the error by 3 % from the exact
# TPS, and no longer helps since register's smoothing start: docs/accuracy.md); 0, the
# default: the template's manual landmarks, so that editing one scan re-registers only that
# scan (design.md)
CONSENSUS_SCANS ?= 0
PYTHON ?= python3
# what creating .venv does about the Debian packages rendering needs: install (as root, when
# missing), check (only say what is missing) or skip
SYSTEM_DEPS ?= install

ifeq ($(filter grouped-target,$(.FEATURES)),)
$(error facecli's Makefile needs GNU make 4.3 or later, this is $(MAKE_VERSION) (macOS: brew install make, then run gmake))
endif

VENV := .venv
PY := $(VENV)/bin/python
FACECLI := $(VENV)/bin/facecli
STAMP := $(VENV)/.installed-stamp

# --- what a dataset may not smuggle into a recipe -------------------------------------------
# Recipes run in the shell and make splits words at spaces, so a name holding a space or one of
# UNSAFE_CHARS could run a command or name other files. Such names never reach a recipe: an
# unsafe DATA, OUT or TEMPLATE stops make at once; unsafe file names in DATA (and a template.txt
# naming no scan) leave NAMES empty, so that nothing but check-data runs, and check-data (which
# reads the folder itself, facecli/formats/dataset.py) refuses them, naming the file.
HASH := \#
COMMA := ,
LPAREN := (
RPAREN := )
CR := $(shell printf '\r')
BOM := $(shell printf '\357\273\277')
SPACE := $(subst ,, )
TAB := $(subst ,,	)
define NEWLINE


endef
UNSAFE_CHARS := ! " $(HASH) $$ % & ' $(LPAREN) $(RPAREN) * + $(COMMA) : ; < = > ? @ [ \ ] ^ ` { | } ~
# $(call safe_word,TEXT): TEXT when it is one word free of UNSAFE_CHARS, not starting with '-'
safe_word = $(if $(and $(filter 1,$(words $1)),$(filter x$(strip $1)x,x$1x),$(filter-out -%,$1),\
  $(if $(strip $(foreach c,$(UNSAFE_CHARS),$(findstring $c,$1))),,ok)),$1)

$(foreach v,DATA OUT,$(if $(call safe_word,$($v)),,$(error $v='$($v)': a path make cannot use\
  safely (spaces, quotes, brackets, $$ % * ? : ; = # \ and the like): use letters, digits, . _ - /)))
# outputs inside the dataset could overwrite its files (and the dataset inside OUT be cleaned away)
real_path = $(or $(realpath $1),$(abspath $1))
inside = $(filter $(call real_path,$1) $(call real_path,$1)/%,$(call real_path,$2))
$(if $(or $(call inside,$(DATA),$(OUT)),$(call inside,$(OUT),$(DATA))),\
  $(error OUT=$(OUT) and DATA=$(DATA) overlap: keep the build folder outside the dataset and the dataset outside it))

# NAME of each scan file whose name is safe (a name with a space comes in pieces: none fits)
scan_name = $(foreach n,$(call safe_word,$(basename $(notdir $1))),$(if $(filter \
  $(DATA)/scans/$n.ply $(DATA)/scans/$n.obj,$1),$n))
SCAN_FILES := $(wildcard $(DATA)/scans/*.ply $(DATA)/scans/*.obj)
NAMES := $(sort $(foreach f,$(SCAN_FILES),$(call scan_name,$f)))
LANDMARK_SUFFIXES := .pp .csv .mrk.json .json .fcsv

# template.txt: its first line that is not empty once a leading byte-order mark, everything
# from a '#' on and surrounding blanks are removed (dataset.template_name, the same rule).
# Each line becomes one word (blanks encoded), then the text before its '#'.
encode_blanks = $(subst $(TAB),^s,$(subst $(SPACE),^s,$(subst ^,^c,$1)))
decode_blanks = $(subst ^c,^,$(subst ^s, ,$1))
line_text = $(patsubst x%,%,$(firstword $(subst $(HASH), ,x$(patsubst $(BOM)%,%,$1))))
TEMPLATE_FILE := $(DATA)/template.txt
TEMPLATE_TEXT := $(if $(wildcard $(TEMPLATE_FILE)/.),,$(if $(wildcard $(TEMPLATE_FILE)),$(file <$(TEMPLATE_FILE))))
TEMPLATE_LINE := $(strip $(call decode_blanks,$(firstword $(foreach l,$(subst $(NEWLINE), ,\
  $(call encode_blanks,$(subst $(CR),,$(TEMPLATE_TEXT)))),$(if $(strip $(call decode_blanks,\
  $(call line_text,$l))),$(call line_text,$l))))))
ifneq ($(filter command line environment override,$(origin TEMPLATE)),)
ifeq ($(call safe_word,$(TEMPLATE)),)
$(error TEMPLATE='$(TEMPLATE)': not a NAME make can use safely (letters, digits, . _ -))
endif
TEMPLATE_OPTION := --template $(TEMPLATE)
else
TEMPLATE := $(or $(TEMPLATE_LINE),$(firstword $(NAMES)))
endif

# every scan file gave a NAME, the template is one of them and has a landmark file (the other
# scans may go without: landmark-auto finds theirs): else check-data says what is wrong, and
# make keeps every name out of the recipes
missing_landmarks = $(strip $(foreach n,$(NAMES),$(if $(wildcard $(LANDMARK_SUFFIXES:%=$(DATA)/landmarks/$n%)),,$n)))
DATA_PROBLEM := $(strip $(if $(or $(filter-out $(words $(SCAN_FILES)),$(words $(NAMES))),\
  $(if $(NAMES),,none),$(filter $(TEMPLATE),$(call missing_landmarks)),$(filter-out 1,$(words $(TEMPLATE))),\
  $(filter-out $(NAMES),$(TEMPLATE))),$(DATA): scan file names make cannot use (letters$(COMMA)\
  digits$(COMMA) . _ - only)$(COMMA) or no scans$(COMMA) a template without landmarks or no template scan))
ifneq ($(DATA_PROBLEM),)
NAMES :=
TEMPLATE :=
endif
# the scans without a landmark file (landmark-auto), and the annotated ones besides the template
AUTO_NAMES := $(call missing_landmarks)
ANNOTATED := $(filter-out $(AUTO_NAMES) $(TEMPLATE),$(NAMES))
strip_digits = $(if $1,$(call strip_digits_,$1,0 1 2 3 4 5 6 7 8 9))
strip_digits_ = $(if $2,$(call strip_digits_,$(subst $(firstword $2),,$1),$(wordlist 2,10,$2)),$1)
ifneq ($(words $(CONSENSUS_SCANS))x$(call strip_digits,$(CONSENSUS_SCANS)),1x)
$(error CONSENSUS_SCANS='$(CONSENSUS_SCANS)': want a number of scans (0: no consensus))
endif
CONSENSUS_NAMES := $(wordlist 1,$(CONSENSUS_SCANS),$(ANNOTATED))
CONSENSUS := $(OUT)/template/consensus_landmarks.json
CONSENSUS_RAN := $(OUT)/template/.consensus
# the template's landmarks every registration warps from: the consensus, or the manual ones
TEMPLATE_LM := $(if $(CONSENSUS_NAMES),$(CONSENSUS),$(OUT)/landmarks/$(TEMPLATE).json)
PRIOR := $(OUT)/template/landmark_prior.json
PRIOR_RAN := $(OUT)/template/.landmark_prior
PRUNED := $(OUT)/template/.pruned

# --- colour: a textured model, or a shape-only one -------------------------------------------
# Every scan carries colour (a texture image, or vertex colours) or none does: then the model is
# shape only (no $(OUT)/textures, no texture or combined model); a mix is an error naming the
# scans without colour. CLEAN_OPTS=--no-texture asks for shape only. Which it is, check-data
# --colour writes into COLOUR_FILE (facecli's fixed text, never a dataset's): an included
# makefile, so make writes it first (after creating .venv) and reads it on a restart.
NO_TEXTURE := $(filter --no-texture,$(CLEAN_OPTS))
COLOUR_FILE := $(OUT)/.colour.mk
BUILD_GOALS := $(filter-out clean test test-fast lint bench sample-data venv check-data,\
  $(or $(MAKECMDGOALS),all))
COLOUR := shape
ifneq ($(and $(NAMES),$(BUILD_GOALS)),)
ifeq ($(NO_TEXTURE),)
include $(COLOUR_FILE)
ifeq ($(filter textured shape,$(COLOUR)),)
$(error $(COLOUR_FILE): COLOUR='$(COLOUR)', want textured or shape: remove the file)
endif
endif
endif
$(COLOUR_FILE): $(foreach n,$(NAMES),$(wildcard $(DATA)/scans/$n.ply $(DATA)/scans/$n.obj)) | $(STAMP)
	@$(FACECLI) check-data $(DATA) $(TEMPLATE_OPTION) --colour $@ $(filter --allow-outside,$(CLEAN_OPTS)) -q
TEXTURES := $(if $(filter textured,$(COLOUR)),$(NAMES:%=$(OUT)/textures/%.exr))

# --- options are inputs ---------------------------------------------------------------------
# Each stage's option string, and TEMPLATE, lives in OUT/.opts/VAR, a prerequisite of that
# stage's targets: the file is rewritten (and what follows rebuilt) only when its text differs
# from the variable's. The text is the variable's own, unexpanded ($(value)), newlines encoded
# as ^n; printf writes it as one single-quoted word, so nothing in it runs or names a file.
OPTS := $(OUT)/.opts
OPT_VARS := CLEAN_OPTS ANNOTATE_OPTS AUTO_OPTS REGISTER_OPTS PRUNE_OPTS TEXWARP_OPTS ALIGN_OPTS \
  PCA_OPTS EVALUATE_OPTS TEMPLATE CONSENSUS_SCANS
opt_text = $(subst $(NEWLINE),^n,$(subst ^,^c,$(if $(filter TEMPLATE,$1),$(TEMPLATE),$(value $1))))
opt_same = $(and $(findstring x$1x,x$2x),$(findstring x$2x,x$1x))
ifneq ($(and $(NAMES),$(BUILD_GOALS)),)
OPTS_CHANGED := $(foreach v,$(OPT_VARS),$(if $(wildcard $(OPTS)/$v),$(if $(call opt_same,$(call \
  opt_text,$v),$(file <$(OPTS)/$v)),,$v)))
endif
$(OPT_VARS:%=$(OPTS)/%): | check-data
	@mkdir -p $(OPTS) && printf '%s\n' '$(subst ','\'',$(call opt_text,$(@F)))' > $@
$(OPTS_CHANGED:%=$(OPTS)/%): FORCE
FORCE:

.DELETE_ON_ERROR:
.PHONY: all test test-fast lint bench bench-scale sample-data clean venv check-data FORCE

# naming every per-scan file keeps make from treating them as intermediate (and deleting them)
PER_SCAN := $(foreach d,clean full registered,$(NAMES:%=$(OUT)/$(d)/%.ply)) \
  $(CONSENSUS_NAMES:%=$(OUT)/first/%.ply) \
  $(NAMES:%=$(OUT)/landmarks/%.json) $(TEXTURES)

FIGURES := $(addprefix $(OUT)/figures/,$(foreach k,modes variance,$(foreach p,combined shape texture,$(k)_$(p).png)))
REGISTRATION_FIGURES := $(NAMES:%=$(OUT)/figures/registration_%.png)

# the mean face and mode 1 at -3 and +3 s.d. (modes 2 and 3 too, when the model has them)
SYNTH := $(addprefix $(OUT)/synth/,mean.ply face_mode1_-3sd.ply face_mode1_+3sd.ply)

all: $(PER_SCAN) $(OUT)/model.npz $(SYNTH) $(FIGURES) $(REGISTRATION_FIGURES) \
  $(OUT)/evaluation.json

# nothing runs before check-data has passed: the per-scan chains start with it (clean), and so
# do the steps over all scans (which, without scans, would run on nothing)
$(OUT)/template/template.ply $(OUT)/template/template.json $(PRUNED) $(CONSENSUS_RAN) $(OUT)/aligned.npz \
  $(OUT)/model.npz $(SYNTH) $(FIGURES) $(OUT)/evaluation.json: | check-data

venv: $(STAMP)
# facecli's own bytecode, written once: an editable install leaves it to the first import, and
# where PYTHONDONTWRITEBYTECODE is set every process would compile facecli's modules again
# (about 0.035 s each, 0.2 s per scan's chain); a module edited later is compiled in memory
BYTECODE = $(PY) -m compileall -q facecli

ifeq ($(filter install check skip,$(SYSTEM_DEPS)),)
$(error SYSTEM_DEPS='$(SYSTEM_DEPS)': want install, check or skip)
endif
$(STAMP): pyproject.toml constraints.txt scripts/system-deps.sh
	$(if $(filter install,$(SYSTEM_DEPS)),sh scripts/system-deps.sh)
	$(if $(filter check,$(SYSTEM_DEPS)),-sh scripts/system-deps.sh --check)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[test]'
	$(BYTECODE)
	touch $@

# check-data reads DATA/template.txt itself (by make's rule); TEMPLATE only when given
check-data: | $(STAMP)
	@$(FACECLI) check-data $(DATA) $(TEMPLATE_OPTION) -q
	$(if $(DATA_PROBLEM),@echo "make: $(DATA_PROBLEM)" >&2; exit 2)

# --- per scan ------------------------------------------------------------------------------
$(OUT)/clean/%.ply: $(DATA)/scans/%.ply $(OPTS)/CLEAN_OPTS | check-data
	$(FACECLI) clean $< -o $@ $(CLEAN_OPTS)
$(OUT)/clean/%.ply: $(DATA)/scans/%.obj $(OPTS)/CLEAN_OPTS | check-data
	$(FACECLI) clean $< -o $@ $(CLEAN_OPTS)

LANDMARK_RULE = $(FACECLI) annotate-import $< --mesh $(word 2,$^) -o $@ $(ANNOTATE_OPTS)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.pp $(OUT)/clean/%.ply $(OPTS)/ANNOTATE_OPTS
	$(LANDMARK_RULE)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.csv $(OUT)/clean/%.ply $(OPTS)/ANNOTATE_OPTS
	$(LANDMARK_RULE)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.mrk.json $(OUT)/clean/%.ply $(OPTS)/ANNOTATE_OPTS
	$(LANDMARK_RULE)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.json $(OUT)/clean/%.ply $(OPTS)/ANNOTATE_OPTS
	$(LANDMARK_RULE)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.fcsv $(OUT)/clean/%.ply $(OPTS)/ANNOTATE_OPTS
	$(LANDMARK_RULE)

# scans without a landmark file: where the template and every annotated scan put the nine
# landmarks on the template (one step over the annotated scans), then each such scan's own
# from a registration without landmarks (docs/method.md, "Landmarks found automatically")
# (landmark-prior leaves the prior as it is when its bytes would not change: PRIOR_RAN, as
# PRUNED below, records that it ran, and the scans without landmarks follow the prior's time)
$(PRIOR_RAN): $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json \
    $(foreach n,$(ANNOTATED),$(OUT)/clean/$n.ply $(OUT)/landmarks/$n.json) $(OPTS)/TEMPLATE \
    $(if $(wildcard $(PRIOR)),,FORCE)
	$(FACECLI) landmark-prior $(filter-out $(OPTS)/% FORCE,$^) -o $(PRIOR)
	@touch $@
$(PRIOR): $(PRIOR_RAN) ;$(if ,$(MAKE))
$(AUTO_NAMES:%=$(OUT)/landmarks/%.json): $(OUT)/landmarks/%.json: $(OUT)/clean/%.ply \
    $(OUT)/clean/$(TEMPLATE).ply $(PRIOR) $(OPTS)/AUTO_OPTS $(OPTS)/TEMPLATE
	$(FACECLI) landmark-auto $< --template $(OUT)/clean/$(TEMPLATE).ply --prior $(PRIOR) \
	  -o $@ $(AUTO_OPTS)

# every scan against the full (cleaned) template; the pipeline refines the paper's TPS warp
# (docs/method.md) unless REGISTER_OPTS sets --refine ("--refine 0": the paper's registration).
# With CONSENSUS_SCANS, a first pass registers the consensus scans with the template's manual
# landmarks; landmark-consensus puts the template's landmarks where those scans' own lie on it
# (left as it is when its bytes would not change: CONSENSUS_RAN records that it ran), and every
# scan is registered from those (docs/method.md, "Consensus template landmarks"); the template
# onto itself from those on both sides (the identity).
REFINE := $(if $(filter --refine --refine=%,$(REGISTER_OPTS)),,--refine 20)
$(CONSENSUS_NAMES:%=$(OUT)/first/%.ply): $(OUT)/first/%.ply: $(OUT)/clean/$(TEMPLATE).ply \
    $(OUT)/landmarks/$(TEMPLATE).json $(OUT)/clean/%.ply $(OUT)/landmarks/%.json \
    $(OPTS)/REGISTER_OPTS $(OPTS)/TEMPLATE
	$(FACECLI) register $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json \
	  $(OUT)/clean/$*.ply $(OUT)/landmarks/$*.json -o $@ $(REFINE) $(REGISTER_OPTS)
$(CONSENSUS_RAN): $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json \
    $(foreach n,$(CONSENSUS_NAMES),$(OUT)/first/$n.ply $(OUT)/landmarks/$n.json) \
    $(OPTS)/CONSENSUS_SCANS $(if $(wildcard $(CONSENSUS)),,FORCE)
	$(FACECLI) landmark-consensus $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json \
	  $(foreach n,$(CONSENSUS_NAMES),$(OUT)/first/$n.ply $(OUT)/landmarks/$n.json) -o $(CONSENSUS)
	@touch $@
$(CONSENSUS): $(CONSENSUS_RAN) ;$(if ,$(MAKE))
$(OUT)/full/%.ply: $(OUT)/clean/$(TEMPLATE).ply $(TEMPLATE_LM) $(OUT)/clean/%.ply \
    $(OUT)/landmarks/%.json $(OPTS)/REGISTER_OPTS $(OPTS)/TEMPLATE $(OPTS)/CONSENSUS_SCANS
	$(FACECLI) register $(OUT)/clean/$(TEMPLATE).ply $(TEMPLATE_LM) $(OUT)/clean/$*.ply \
	  $(if $(filter $*,$(TEMPLATE)),$(TEMPLATE_LM),$(OUT)/landmarks/$*.json) -o $@ $(REFINE) $(REGISTER_OPTS)

# --- all scans: prune the template from every registration, then crop each (cheap) ---------
# prune leaves template.ply and .json as they are when their bytes would not change, so the
# stamp PRUNED records that it ran; make looks at the two files' own times after their empty
# recipe (`$$(if ,$$(MAKE))` expands to nothing, and makes make -n, which cannot know whether
# prune would change them, look at their times too: it shows prune alone), and rebuilds the
# crops, texture warps and figures only when they changed. A missing file re-runs prune.
$(PRUNED): $(NAMES:%=$(OUT)/full/%.ply) $(OPTS)/PRUNE_OPTS $(OPTS)/TEMPLATE \
    $(if $(filter 2,$(words $(wildcard $(OUT)/template/template.ply $(OUT)/template/template.json))),,FORCE)
	$(FACECLI) prune $(NAMES:%=$(OUT)/full/%.ply) --template $(OUT)/clean/$(TEMPLATE).ply \
	  --template-landmarks $(TEMPLATE_LM) -o $(OUT)/template/template.ply $(PRUNE_OPTS)
	@touch $@
$(OUT)/template/template.ply $(OUT)/template/template.json &: $(PRUNED) ;$(if ,$(MAKE))

$(OUT)/registered/%.ply: $(OUT)/full/%.ply $(OUT)/template/template.ply
	$(FACECLI) crop $< --template $(OUT)/template/template.ply -o $@

# texwarp reads the template's texture space that prune writes beside it (template.texels.npz,
# keyed by template.ply's bytes) and computes it when the key does not match: no prerequisite,
# as it changes only with template.ply
$(OUT)/textures/%.exr: $(OUT)/clean/%.ply $(OUT)/landmarks/%.json $(OUT)/registered/%.ply \
    $(OUT)/template/template.ply $(OPTS)/TEXWARP_OPTS
	$(FACECLI) texwarp $(OUT)/clean/$*.ply $(OUT)/landmarks/$*.json --template $(OUT)/template/template.ply \
	  --registered $(OUT)/registered/$*.ply -o $@ $(TEXWARP_OPTS)

# with colour: each scan's texture in the template's texture space; without: a shape-only model
SHAPE_ONLY := make: no scan carries colour$(if $(NO_TEXTURE), (CLEAN_OPTS has --no-texture)): a \
  shape-only model (no textures$(COMMA) no texture or combined model)
$(OUT)/aligned.npz: $(NAMES:%=$(OUT)/registered/%.ply) $(TEXTURES) $(OUT)/template/template.ply \
    $(OPTS)/ALIGN_OPTS
	$(if $(TEXTURES),,@echo "$(SHAPE_ONLY)")
	$(FACECLI) align $(NAMES:%=$(OUT)/registered/%.ply) $(if $(TEXTURES),--textures $(OUT)/textures) \
	  --template $(OUT)/template/template.ply -o $@ $(ALIGN_OPTS)

$(OUT)/model.npz: $(OUT)/aligned.npz $(OPTS)/PCA_OPTS
	$(FACECLI) pca $< -o $@ $(PCA_OPTS)

# the mean face and the first three modes at -3 and +3 standard deviations
$(SYNTH) &: $(OUT)/model.npz
	$(FACECLI) synth $< --modes 3 --sd 3 -o $(OUT)/synth/face.ply
	$(FACECLI) synth $< -o $(OUT)/synth/mean.ply

# --- figures: mode sheets, variance plots, one registration check per scan -------------------
# framed by the template's landmarks (front and profile come from the face, not the mesh's axes)
$(FIGURES) &: $(OUT)/model.npz $(OUT)/template/template.json
	$(FACECLI) render figures $< --landmarks $(OUT)/template/template.json -o $(OUT)/figures

# with each landmark's residual: the scan's own against where the registration puts the template's
$(OUT)/figures/registration_%.png: $(OUT)/registered/%.ply $(OUT)/clean/%.ply $(OUT)/landmarks/%.json \
    $(OUT)/template/template.json
	$(FACECLI) render registration $(OUT)/registered/$*.ply $(OUT)/clean/$*.ply \
	  --landmarks $(OUT)/landmarks/$*.json --template-landmarks $(OUT)/template/template.json -o $@

# model and registration measures; plots in $(OUT)/figures/evaluation_*.png
$(OUT)/evaluation.json: $(OUT)/model.npz $(OUT)/aligned.npz $(OUT)/template/template.ply \
    $(NAMES:%=$(OUT)/registered/%.ply) $(NAMES:%=$(OUT)/full/%.ply) $(wildcard $(NAMES:%=$(DATA)/gt/%_gt.npz)) \
    $(OPTS)/EVALUATE_OPTS
	$(FACECLI) evaluate $(OUT) --data $(DATA) -o $@ $(EVALUATE_OPTS)

# --- development ---------------------------------------------------------------------------
# on both cores: each module's tests on one worker, the long ones first (tests/conftest.py)
test: lint
	$(PY) -m pytest -q --durations=15 -n 2 --dist loadgroup --no-loadscope-reorder

# the fast core (no make, no pipeline builds): the edit-run loop, under a minute
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not build" -n 2

lint: $(STAMP)
	$(PY) -m ruff check facecli tests bench scripts

# BASELINE=REF (a git commit, branch or tag): also the per-scan chain side by side with the code
# at REF, in turn, three rounds (bench/chain_ab.py: a machine's speed drifts, so only runs side
# by side compare)
BASELINE ?=
ifneq ($(strip $(BASELINE)),)
ifeq ($(call safe_word,$(BASELINE)),)
$(error BASELINE='$(BASELINE)': not a git commit, branch or tag name make can use safely)
endif
endif
bench: $(STAMP)
	$(BYTECODE)
	$(PY) bench/bench.py --data $(DATA) --out $(OUT)
	$(PY) bench/bench_complete.py
	$(if $(strip $(BASELINE)),$(PY) bench/chain_ab.py --data $(DATA) --out $(OUT) --baseline $(BASELINE))

# peak memory and time of align and pca on simulated studies of N faces (docs/scale.md)
bench-scale: $(OUT)/aligned.npz | $(STAMP)
	$(PY) bench/bench_scale.py --source $(OUT) --sizes 50,400

sample-data: $(STAMP)
	rm -rf sample_data.new
	$(FACECLI) simulate sample_data.new --scans 15 --seed 2003
	rm -rf sample_data && mv sample_data.new sample_data

# removes OUT and nothing else: refused when OUT is or holds the root, the repository or $(HOME)
# (DATA: refused above), or holds files a build does not write
BUILD_ENTRIES := clean landmarks first full template registered textures figures synth aligned.npz \
  model.npz model.csv evaluation.json .aligned.% .model.% .evaluation.% .colour.mk ..colour.% .opts
ifneq ($(filter clean,$(MAKECMDGOALS)),)
CLEAN_REFUSED := $(strip $(if $(filter /,$(call real_path,$(OUT))),it is the root folder,\
  $(if $(call inside,$(OUT),$(CURDIR)),it holds this repository $(CURDIR),\
  $(if $(and $(HOME),$(call inside,$(OUT),$(HOME))),it holds your home folder $(HOME),\
  $(foreach f,$(filter-out $(BUILD_ENTRIES),$(filter-out . ..,$(notdir $(wildcard $(OUT)/* $(OUT)/.*)))),\
  $(OUT)/$f)))))
ifneq ($(CLEAN_REFUSED),)
$(error make clean: refusing to delete OUT=$(OUT): $(strip $(if $(filter it,$(firstword $(CLEAN_REFUSED))),\
  $(CLEAN_REFUSED),it holds what a build does not write ($(CLEAN_REFUSED)); remove it yourself if you mean it)))
endif
endif
clean:
	rm -rf -- '$(OUT)'
