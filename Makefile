# facecli pipeline: raw scans -> cleaned -> landmarks -> registered -> pruned -> aligned -> model.
# Variables (override on the command line): DATA, OUT, TEMPLATE and the per-stage option strings.
# Needs GNU make 4.3 or later (grouped targets `&:`); docs/makefile.md.
DATA ?= sample_data
OUT ?= build
CLEAN_OPTS ?=
ANNOTATE_OPTS ?=
SEGMENT_OPTS ?=
AUTO_OPTS ?=
REGISTER_OPTS ?=
PRUNE_OPTS ?=
TEXWARP_OPTS ?=
ALIGN_OPTS ?=
PCA_OPTS ?=
EVALUATE_OPTS ?=
# how many annotated scans (the first by name, besides the template) give the template's
# consensus landmarks (a first registration pass each; 3 % less error from the exact TPS,
# REGISTER_OPTS="--landmark-rms 0", none from the default smoothing start: docs/accuracy.md); 0, the
# default: the template's manual landmarks, so that editing one scan re-registers only that
# scan (design.md)
CONSENSUS_SCANS ?= 0
# LEAVE_OUT=1: a scan that segment, landmark-auto or register refuses is left out of the model
# with one warning line naming it and why (left-out markers in place of its outputs,
# docs/makefile.md) instead of stopping the build; empty, the default: the build stops
LEAVE_OUT ?=
PYTHON ?= python3
# what creating .venv does about the Debian packages rendering needs: install (as root, when
# missing), check (only say what is missing) or skip
SYSTEM_DEPS ?= install

ifeq ($(filter grouped-target,$(.FEATURES)),)
$(error facecli's Makefile needs GNU make 4.3 or later, this is $(MAKE_VERSION) (macOS: brew install make, then run gmake))
endif

# the pipeline's rules, written from facecli/plan.py (`make plan`): the scan and landmark file
# suffixes, the stage option variables, PLAN_TARGETS_ (every output) and PLAN_RULES_ (the rules,
# read below, once the names they use are known)
include $(dir $(lastword $(MAKEFILE_LIST)))plan.mk

VENV := .venv
PY := $(VENV)/bin/python
FACECLI := $(VENV)/bin/facecli
# facecli's messages name an option as make users set it (CLEAN_OPTS="--no-texture": facecli/hints.py)
export FACECLI_HINTS := make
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

# each checked by its own text, $(value …), before anything expands it: a value such as
# OUT='o$(shell …)' (on the command line or from the environment: make expands such values)
# would otherwise run its command in the very check
$(foreach v,DATA OUT,$(if $(call safe_word,$(value $v)),,$(error $v='$(value $v)': a path make cannot use\
  safely (spaces, quotes, brackets, $$ % * ? : ; = # \ and the like): use letters, digits, . _ - /)))
# outputs inside the dataset could overwrite its files (and the dataset inside OUT be cleaned away)
real_path = $(or $(realpath $1),$(abspath $1))
inside = $(filter $(call real_path,$1) $(call real_path,$1)/%,$(call real_path,$2))
$(if $(or $(call inside,$(DATA),$(OUT)),$(call inside,$(OUT),$(DATA))),\
  $(error OUT=$(OUT) and DATA=$(DATA) overlap: keep the build folder outside the dataset and the dataset outside it))

# NAME of each scan file whose name is safe (a name with a space comes in pieces: none fits)
scan_name = $(foreach n,$(call safe_word,$(basename $(notdir $1))),$(if $(filter \
  $(SCAN_SUFFIXES:%=$(DATA)/scans/$n%),$1),$n))
SCAN_FILES := $(wildcard $(SCAN_SUFFIXES:%=$(DATA)/scans/*%))
NAMES := $(sort $(foreach f,$(SCAN_FILES),$(call scan_name,$f)))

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
ifeq ($(call safe_word,$(value TEMPLATE)),)
$(error TEMPLATE='$(value TEMPLATE)': not a NAME make can use safely (letters, digits, . _ -))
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
# the scans without a landmark file (landmark-auto), those with one, and the annotated ones
# besides the template (facecli.plan.scan_sets: the same sets)
AUTO_NAMES := $(call missing_landmarks)
MARKED := $(filter-out $(AUTO_NAMES),$(NAMES))
ANNOTATED := $(filter-out $(AUTO_NAMES) $(TEMPLATE),$(NAMES))
strip_digits = $(if $1,$(call strip_digits_,$1,0 1 2 3 4 5 6 7 8 9))
strip_digits_ = $(if $2,$(call strip_digits_,$(subst $(firstword $2),,$1),$(wordlist 2,10,$2)),$1)
ifneq ($(words $(value CONSENSUS_SCANS))x$(call strip_digits,$(value CONSENSUS_SCANS)),1x)
$(error CONSENSUS_SCANS='$(value CONSENSUS_SCANS)': want a number of scans (0: no consensus))
endif
CONSENSUS_NAMES := $(wordlist 1,$(CONSENSUS_SCANS),$(ANNOTATED))
$(foreach v,$(PLAN_FLAG_VARS),$(if $(filter-out 1,$(value $v)),$(error $v='$(value $v)': want 1 or nothing)))

# --- colour: a textured model, or a shape-only one -------------------------------------------
# Every scan carries colour (a texture image, or vertex colours) or none does: then the model is
# shape only (no $(OUT)/textures, no texture or combined model); a mix is an error naming the
# scans without colour. CLEAN_OPTS=--no-texture asks for shape only. Which it is, check-data
# --colour writes into COLOUR_FILE (facecli's fixed text, never a dataset's): an included
# makefile, so make writes it first (after creating .venv) and reads it on a restart. It is read
# as text first, as the option stamps are, and included only when it is absent (make writes it)
# or holds one of check-data's two lines exactly: a build folder from someone else may hold
# anything there, and make code in it would run (`$(shell …)`) as it is read.
NO_TEXTURE := $(filter --no-texture,$(CLEAN_OPTS))
COLOUR_FILE := $(OUT)/.colour.mk
BUILD_GOALS := $(filter-out clean test test-fast lint bench sample-data venv check-data plan,\
  $(or $(MAKECMDGOALS),all))
same_text = $(and $(findstring x$1x,x$2x),$(findstring x$2x,x$1x))
colour_of = $(firstword $(foreach c,textured shape,$(if $(call same_text,$1,COLOUR := $c),$c)))
COLOUR := shape
ifneq ($(and $(NAMES),$(BUILD_GOALS)),)
ifeq ($(NO_TEXTURE),)
ifneq ($(wildcard $(COLOUR_FILE)),)
COLOUR_READ := $(if $(wildcard $(COLOUR_FILE)/.),,$(call colour_of,$(file <$(COLOUR_FILE))))
ifeq ($(COLOUR_READ),)
$(error $(COLOUR_FILE): not the file make writes there (COLOUR := textured, or shape): remove it)
endif
endif
include $(COLOUR_FILE)
COLOUR := $(or $(COLOUR_READ),shape)
endif
endif
$(COLOUR_FILE): $(foreach n,$(NAMES),$(wildcard $(SCAN_SUFFIXES:%=$(DATA)/scans/$n%))) | $(STAMP)
	@$(FACECLI) check-data $(DATA) $(TEMPLATE_OPTION) --colour $@ $(filter --allow-outside,$(CLEAN_OPTS)) -q

# --- options are inputs ---------------------------------------------------------------------
# Each stage's option string, and TEMPLATE, lives in OUT/.opts/VAR, a prerequisite of that
# stage's targets: the file is rewritten (and what follows rebuilt) only when its text differs
# from the variable's. The text is the variable's own, unexpanded ($(value)), newlines encoded
# as ^n; printf writes it as one single-quoted word, so nothing in it runs or names a file.
OPTS := $(OUT)/.opts
OPT_VARS := $(PLAN_OPTION_VARS) $(PLAN_FLAG_VARS) TEMPLATE CONSENSUS_SCANS
opt_text = $(subst $(NEWLINE),^n,$(subst ^,^c,$(if $(filter TEMPLATE,$1),$(TEMPLATE),$(value $1))))
opt_same = $(and $(findstring x$1x,x$2x),$(findstring x$2x,x$1x))
ifneq ($(and $(NAMES),$(BUILD_GOALS)),)
OPTS_CHANGED := $(foreach v,$(OPT_VARS),$(if $(wildcard $(OPTS)/$v),$(if $(call opt_same,$(call \
  opt_text,$v),$(file <$(OPTS)/$v)),,$v)))
endif
# (a flag variable's stamp that was missing, written unset, is dated 1970: a build made before
# the flag existed was made as without it, and is not rebuilt for it; a changed one is not)
new_flag = $(and $(filter $(PLAN_FLAG_VARS),$(@F)),$(if $(value $(@F)),,1))
$(OPT_VARS:%=$(OPTS)/%): | check-data
	@mkdir -p $(OPTS) && $(if $(new_flag),o=$$(test -e $@ || echo new) && )printf '%s\n' \
  '$(subst ','\'',$(call opt_text,$(@F)))' > $@$(if $(new_flag), && { test -z "$$o" || touch -t 197001010000 $@; })
$(OPTS_CHANGED:%=$(OPTS)/%): FORCE
FORCE:
# $(call opts_held,STAMPS,FILES,VARS): the last line of the recipe of a stage whose targets
# depend on the option stamps STAMPS (scripts/opts-held.sh): with two makes at once on one OUT
# and different options, an output is kept only when every stamp still holds this make's text
# after it was written, else FILES are removed and make stops; with VARS, a target the command
# did not write (--help in an option string) stops make at that stage
opts_held = sh scripts/opts-held.sh $@ '$2' '$3'$(foreach s,$1, '$(subst ','\'',$(call opt_text,$(notdir $s)))' $s)

.DELETE_ON_ERROR:
.PHONY: all test test-fast lint bench bench-scale sample-data clean venv check-data plan FORCE

# every output of the plan; its rules, and the steps of a build run only after check-data passed
all: $(strip $(PLAN_TARGETS_))
$(eval $(value PLAN_RULES_))

# any other file in OUT: check-data first (a dataset it refuses gets its one line, whichever
# target was asked for), then a line of make's own instead of "No rule to make target"; rules
# with a longer stem (the plan's) come first
$(OUT)/%: | check-data
	@echo "make: $@: not a file the build of DATA=$(DATA) makes (docs/makefile.md)" >&2; exit 2

# with colour: each scan's texture in the template's texture space; without: a shape-only model
SHAPE_ONLY := make: no scan carries colour$(if $(NO_TEXTURE), (CLEAN_OPTS has --no-texture)): a \
  shape-only model (no textures$(COMMA) no texture or combined model)

venv: $(STAMP)
# facecli's own bytecode, written once: an editable install leaves it to the first import, and
# where PYTHONDONTWRITEBYTECODE is set every process would compile facecli's modules again
# (about 0.035 s each, 0.2 s per scan's chain); a module edited later is compiled in memory
BYTECODE = $(PY) -m compileall -q facecli

ifneq ($(filter-out install check skip,$(value SYSTEM_DEPS))$(filter-out 1,$(words $(value SYSTEM_DEPS))),)
$(error SYSTEM_DEPS='$(value SYSTEM_DEPS)': want install, check or skip)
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
	@$(FACECLI) check-data $(DATA) $(TEMPLATE_OPTION) $(filter --allow-outside,$(CLEAN_OPTS)) -q
	$(if $(DATA_PROBLEM),@echo "make: $(DATA_PROBLEM)" >&2; exit 2)

# --- development ---------------------------------------------------------------------------
# pytest keeps its assertion-rewritten test modules in tests/__pycache__ even where the
# environment sets PYTHONDONTWRITEBYTECODE (as this machine's does): otherwise each worker
# rewrites all of them on every run, about 4 s of CPU apiece
PYTEST := env -u PYTHONDONTWRITEBYTECODE $(PY) -m pytest

# on both cores: each module's tests on one worker, the long ones first (tests/conftest.py)
test: lint
	$(PYTEST) -q --durations=40 -n 2 --dist loadgroup --no-loadscope-reorder

# the fast core (no make, no pipeline builds): the edit-run loop, under a minute
test-fast: $(STAMP)
	$(PYTEST) -q -m "not build" -n 2

lint: $(STAMP)
	$(PY) -m ruff check facecli tests bench scripts

# plan.mk from facecli/plan.py (after a change to the plan; tests/test_plan.py checks it)
plan: $(STAMP)
	$(PY) -m facecli.plan > plan.mk.tmp && mv plan.mk.tmp plan.mk

# BASELINE=REF (a git commit, branch or tag): also the per-scan chain side by side with the code
# at REF, in turn, three rounds (bench/chain_ab.py: a machine's speed drifts, so only runs side
# by side compare)
BASELINE ?=
ifneq ($(strip $(value BASELINE)),)
ifeq ($(call safe_word,$(value BASELINE)),)
$(error BASELINE='$(value BASELINE)': not a git commit, branch or tag name make can use safely)
endif
endif
bench: $(STAMP)
	$(BYTECODE)
	$(PY) bench/bench.py --data $(DATA) --out $(OUT)
	$(PY) bench/bench_accuracy.py --build $(DATA) $(OUT) --sfm $(OUT)-sfm
	$(PY) bench/bench_raw.py --out $(OUT)-raw
	$(PY) bench/bench_stats.py
	$(PY) bench/bench_complete.py
	$(if $(wildcard $(OUT)/model.npz),$(PY) bench/bench_complete.py --fit $(OUT)/model.npz $(word 2,$(sort $(wildcard $(DATA)/scans/*.ply))) --data $(DATA))
	$(if $(strip $(BASELINE)),$(PY) bench/chain_ab.py --data $(DATA) --out $(OUT) --baseline $(BASELINE))

# peak memory and time of align and pca on simulated studies of N faces (docs/scale.md)
bench-scale: $(OUT)/aligned.npz | $(STAMP)
	$(PY) bench/bench_scale.py --source $(OUT) --sizes 50,400

sample-data: $(STAMP)
	rm -rf sample_data.new
	$(FACECLI) simulate sample_data.new --scans 15 --seed 2003
	$(FACECLI) simulate sample_data.new/raw --raw --scans 4 --seed 11 --vertices 6000 --texture-size 200x100
	rm -rf sample_data && mv sample_data.new sample_data

# removes OUT and nothing else: refused when OUT is or holds the root, the repository or $(HOME)
# (DATA: refused above), or holds files a build does not write
BUILD_ENTRIES := clean landmarks segments first full template registered textures figures synth aligned.npz \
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
