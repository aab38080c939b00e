# Generated from facecli/plan.py by `make plan` (python -m facecli.plan): do not edit.
# The Makefile includes it; tests/test_plan.py checks that it is current.

SCAN_SUFFIXES := .ply .obj .wrl .glb .gltf .stl
LANDMARK_SUFFIXES := .pp .csv .mrk.json .json .fcsv
PLAN_OPTION_VARS := CLEAN_OPTS ANNOTATE_OPTS SEGMENT_OPTS AUTO_OPTS REGISTER_OPTS PRUNE_OPTS TEXWARP_OPTS ALIGN_OPTS PCA_OPTS EVALUATE_OPTS
PLAN_FLAG_VARS := LEAVE_OUT

# every output of the plan (naming every per-scan file keeps make from treating them
# as intermediate, and deleting them); those of a conditional step only when it runs
define PLAN_TARGETS_
$(NAMES:%=$(OUT)/clean/%.ply)
$(MARKED:%=$(OUT)/landmarks/%.json)
$(MARKED:%=$(OUT)/segments/%.ply)
$(if $(AUTO_NAMES),$(AUTO_NAMES:%=$(OUT)/segments/%.ply))
$(if $(AUTO_NAMES),$(OUT)/template/landmark_prior.json)
$(AUTO_NAMES:%=$(OUT)/landmarks/%.json)
$(CONSENSUS_NAMES:%=$(OUT)/first/%.ply)
$(if $(CONSENSUS_NAMES),$(OUT)/template/consensus_landmarks.json)
$(NAMES:%=$(OUT)/full/%.ply)
$(OUT)/template/template.ply $(OUT)/template/template.json
$(NAMES:%=$(OUT)/registered/%.ply)
$(if $(filter textured,$(COLOUR)),$(NAMES:%=$(OUT)/textures/%.exr))
$(OUT)/aligned.npz
$(OUT)/model.npz
$(OUT)/synth/face_mode1_-3sd.ply $(OUT)/synth/face_mode1_+3sd.ply
$(OUT)/synth/mean.ply
$(OUT)/figures/modes_combined.png $(OUT)/figures/modes_shape.png $(OUT)/figures/modes_texture.png $(OUT)/figures/variance_combined.png $(OUT)/figures/variance_shape.png $(OUT)/figures/variance_texture.png
$(NAMES:%=$(OUT)/figures/registration_%.png)
$(OUT)/evaluation.json
endef

define PLAN_RULES_
# clean
$(OUT)/clean/%.ply: $(DATA)/scans/%.ply $(OPTS)/CLEAN_OPTS | check-data
	$(FACECLI) clean $(DATA)/scans/$*.ply -o $(OUT)/clean/$*.ply $(CLEAN_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/clean/$*.ply,CLEAN_OPTS)
$(OUT)/clean/%.ply: $(DATA)/scans/%.obj $(OPTS)/CLEAN_OPTS | check-data
	$(FACECLI) clean $(DATA)/scans/$*.obj -o $(OUT)/clean/$*.ply $(CLEAN_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/clean/$*.ply,CLEAN_OPTS)
$(OUT)/clean/%.ply: $(DATA)/scans/%.wrl $(OPTS)/CLEAN_OPTS | check-data
	$(FACECLI) clean $(DATA)/scans/$*.wrl -o $(OUT)/clean/$*.ply $(CLEAN_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/clean/$*.ply,CLEAN_OPTS)
$(OUT)/clean/%.ply: $(DATA)/scans/%.glb $(OPTS)/CLEAN_OPTS | check-data
	$(FACECLI) clean $(DATA)/scans/$*.glb -o $(OUT)/clean/$*.ply $(CLEAN_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/clean/$*.ply,CLEAN_OPTS)
$(OUT)/clean/%.ply: $(DATA)/scans/%.gltf $(OPTS)/CLEAN_OPTS | check-data
	$(FACECLI) clean $(DATA)/scans/$*.gltf -o $(OUT)/clean/$*.ply $(CLEAN_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/clean/$*.ply,CLEAN_OPTS)
$(OUT)/clean/%.ply: $(DATA)/scans/%.stl $(OPTS)/CLEAN_OPTS | check-data
	$(FACECLI) clean $(DATA)/scans/$*.stl -o $(OUT)/clean/$*.ply $(CLEAN_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/clean/$*.ply,CLEAN_OPTS)

# annotate-import
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.pp $(OUT)/clean/%.ply $(OPTS)/ANNOTATE_OPTS | check-data
	$(FACECLI) annotate-import $(DATA)/landmarks/$*.pp --mesh $(OUT)/clean/$*.ply -o $(OUT)/landmarks/$*.json $(ANNOTATE_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/landmarks/$*.json,ANNOTATE_OPTS)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.csv $(OUT)/clean/%.ply $(OPTS)/ANNOTATE_OPTS | check-data
	$(FACECLI) annotate-import $(DATA)/landmarks/$*.csv --mesh $(OUT)/clean/$*.ply -o $(OUT)/landmarks/$*.json $(ANNOTATE_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/landmarks/$*.json,ANNOTATE_OPTS)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.mrk.json $(OUT)/clean/%.ply $(OPTS)/ANNOTATE_OPTS | check-data
	$(FACECLI) annotate-import $(DATA)/landmarks/$*.mrk.json --mesh $(OUT)/clean/$*.ply -o $(OUT)/landmarks/$*.json $(ANNOTATE_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/landmarks/$*.json,ANNOTATE_OPTS)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.json $(OUT)/clean/%.ply $(OPTS)/ANNOTATE_OPTS | check-data
	$(FACECLI) annotate-import $(DATA)/landmarks/$*.json --mesh $(OUT)/clean/$*.ply -o $(OUT)/landmarks/$*.json $(ANNOTATE_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/landmarks/$*.json,ANNOTATE_OPTS)
$(OUT)/landmarks/%.json: $(DATA)/landmarks/%.fcsv $(OUT)/clean/%.ply $(OPTS)/ANNOTATE_OPTS | check-data
	$(FACECLI) annotate-import $(DATA)/landmarks/$*.fcsv --mesh $(OUT)/clean/$*.ply -o $(OUT)/landmarks/$*.json $(ANNOTATE_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/landmarks/$*.json,ANNOTATE_OPTS)

# segment
$(OUT)/segments/%.ply: $(OUT)/clean/%.ply $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json $(OUT)/landmarks/%.json $(OPTS)/SEGMENT_OPTS $(OPTS)/TEMPLATE | check-data
	$(FACECLI) segment $(OUT)/clean/$*.ply --template $(OUT)/clean/$(TEMPLATE).ply --template-landmarks $(OUT)/landmarks/$(TEMPLATE).json --landmarks $(OUT)/landmarks/$*.json -o $(OUT)/segments/$*.ply $(SEGMENT_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/segments/$*.ply,SEGMENT_OPTS)

# segment-auto
$(AUTO_NAMES:%=$(OUT)/segments/%.ply): $(OUT)/segments/%.ply: $(OUT)/clean/%.ply $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json $(OPTS)/SEGMENT_OPTS $(OPTS)/TEMPLATE $(OPTS)/LEAVE_OUT | check-data
	$(FACECLI) segment $(OUT)/clean/$*.ply --template $(OUT)/clean/$(TEMPLATE).ply --template-landmarks $(OUT)/landmarks/$(TEMPLATE).json -o $(OUT)/segments/$*.ply $(if $(LEAVE_OUT),--leave-out) $(SEGMENT_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/segments/$*.ply,SEGMENT_OPTS)

# landmark-prior
$(OUT)/template/.landmark_prior: $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json $(foreach n,$(ANNOTATED),$(OUT)/clean/$n.ply $(OUT)/landmarks/$n.json) $(OPTS)/TEMPLATE $(if $(filter 1,$(words $(wildcard $(OUT)/template/landmark_prior.json))),,FORCE) | check-data
	$(FACECLI) landmark-prior $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json $(foreach n,$(ANNOTATED),$(OUT)/clean/$n.ply $(OUT)/landmarks/$n.json) -o $(OUT)/template/landmark_prior.json
	@touch $@ && for f in $^; do if [ "$$f" -nt $@ ]; then touch -r "$$f" $@; fi; done
	@$(call opts_held,$(filter $(OPTS)/%,$^),$@,)
$(OUT)/template/landmark_prior.json &: $(OUT)/template/.landmark_prior ;$(if ,$(MAKE))

# landmark-auto
$(AUTO_NAMES:%=$(OUT)/landmarks/%.json): $(OUT)/landmarks/%.json: $(OUT)/clean/%.ply $(OUT)/clean/$(TEMPLATE).ply $(OUT)/template/landmark_prior.json $(OUT)/segments/%.ply $(OPTS)/AUTO_OPTS $(OPTS)/TEMPLATE $(OPTS)/LEAVE_OUT | check-data
	$(FACECLI) landmark-auto $(OUT)/clean/$*.ply --template $(OUT)/clean/$(TEMPLATE).ply --prior $(OUT)/template/landmark_prior.json --segment $(OUT)/segments/$*.ply -o $(OUT)/landmarks/$*.json $(if $(LEAVE_OUT),--leave-out) $(AUTO_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/landmarks/$*.json,AUTO_OPTS)

# first
$(CONSENSUS_NAMES:%=$(OUT)/first/%.ply): $(OUT)/first/%.ply: $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json $(OUT)/clean/%.ply $(OUT)/landmarks/%.json $(OPTS)/REGISTER_OPTS $(OPTS)/TEMPLATE | check-data
	$(FACECLI) register $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json $(OUT)/clean/$*.ply $(OUT)/landmarks/$*.json -o $(OUT)/first/$*.ply $(if $(filter --refine --refine=%,$(REGISTER_OPTS)),,--refine 20) $(REGISTER_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/first/$*.ply,REGISTER_OPTS)

# landmark-consensus
$(OUT)/template/.consensus: $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json $(foreach n,$(CONSENSUS_NAMES),$(OUT)/first/$n.ply $(OUT)/landmarks/$n.json) $(OPTS)/CONSENSUS_SCANS $(if $(filter 1,$(words $(wildcard $(OUT)/template/consensus_landmarks.json))),,FORCE) | check-data
	$(FACECLI) landmark-consensus $(OUT)/clean/$(TEMPLATE).ply $(OUT)/landmarks/$(TEMPLATE).json $(foreach n,$(CONSENSUS_NAMES),$(OUT)/first/$n.ply $(OUT)/landmarks/$n.json) -o $(OUT)/template/consensus_landmarks.json
	@touch $@ && for f in $^; do if [ "$$f" -nt $@ ]; then touch -r "$$f" $@; fi; done
	@$(call opts_held,$(filter $(OPTS)/%,$^),$@,)
$(OUT)/template/consensus_landmarks.json &: $(OUT)/template/.consensus ;$(if ,$(MAKE))

# register
$(OUT)/full/%.ply: $(OUT)/clean/$(TEMPLATE).ply $(if $(CONSENSUS_NAMES),$(OUT)/template/consensus_landmarks.json,$(OUT)/landmarks/$(TEMPLATE).json) $(OUT)/clean/%.ply $(OUT)/landmarks/%.json $(OUT)/segments/%.ply $(OPTS)/REGISTER_OPTS $(OPTS)/TEMPLATE $(OPTS)/CONSENSUS_SCANS $(OPTS)/LEAVE_OUT | check-data
	$(FACECLI) register $(OUT)/clean/$(TEMPLATE).ply $(if $(CONSENSUS_NAMES),$(OUT)/template/consensus_landmarks.json,$(OUT)/landmarks/$(TEMPLATE).json) $(OUT)/clean/$*.ply $(if $(filter $*,$(TEMPLATE)),$(if $(CONSENSUS_NAMES),$(OUT)/template/consensus_landmarks.json,$(OUT)/landmarks/$(TEMPLATE).json),$(OUT)/landmarks/$*.json) --segment $(OUT)/segments/$*.ply -o $(OUT)/full/$*.ply $(if $(filter --refine --refine=%,$(REGISTER_OPTS)),,--refine 20) $(if $(LEAVE_OUT),--leave-out) $(REGISTER_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/full/$*.ply,REGISTER_OPTS)

# prune
$(OUT)/template/.pruned: $(foreach n,$(NAMES),$(OUT)/full/$n.ply) $(OPTS)/PRUNE_OPTS $(OPTS)/TEMPLATE $(if $(filter 2,$(words $(wildcard $(OUT)/template/template.ply $(OUT)/template/template.json))),,FORCE) | check-data
	$(FACECLI) prune $(foreach n,$(NAMES),$(OUT)/full/$n.ply) --template $(OUT)/clean/$(TEMPLATE).ply --template-landmarks $(if $(CONSENSUS_NAMES),$(OUT)/template/consensus_landmarks.json,$(OUT)/landmarks/$(TEMPLATE).json) -o $(OUT)/template/template.ply $(PRUNE_OPTS)
	@touch $@ && for f in $^; do if [ "$$f" -nt $@ ]; then touch -r "$$f" $@; fi; done
	@$(call opts_held,$(filter $(OPTS)/%,$^),$@,)
$(OUT)/template/template.ply $(OUT)/template/template.json &: $(OUT)/template/.pruned ;$(if ,$(MAKE))

# crop
$(OUT)/registered/%.ply: $(OUT)/full/%.ply $(OUT)/template/template.ply | check-data
	$(FACECLI) crop $(OUT)/full/$*.ply --template $(OUT)/template/template.ply -o $(OUT)/registered/$*.ply

# texwarp
$(OUT)/textures/%.exr: $(OUT)/clean/%.ply $(OUT)/landmarks/%.json $(OUT)/registered/%.ply $(OUT)/template/template.ply $(OPTS)/TEXWARP_OPTS | check-data
	$(FACECLI) texwarp $(OUT)/clean/$*.ply $(OUT)/landmarks/$*.json --template $(OUT)/template/template.ply --registered $(OUT)/registered/$*.ply -o $(OUT)/textures/$*.exr $(TEXWARP_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/textures/$*.exr,TEXWARP_OPTS)

# align
$(OUT)/aligned.npz : $(foreach n,$(NAMES),$(OUT)/registered/$n.ply) $(if $(filter textured,$(COLOUR)),$(foreach n,$(NAMES),$(OUT)/textures/$n.exr)) $(OUT)/template/template.ply $(OPTS)/ALIGN_OPTS | check-data
	$(if $(filter textured,$(COLOUR)),,@echo "$(SHAPE_ONLY)")
	$(FACECLI) align $(foreach n,$(NAMES),$(OUT)/registered/$n.ply) $(if $(filter textured,$(COLOUR)),--textures $(OUT)/textures) --template $(OUT)/template/template.ply -o $(OUT)/aligned.npz $(ALIGN_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/aligned.npz,ALIGN_OPTS)

# pca
$(OUT)/model.npz : $(OUT)/aligned.npz $(OUT)/template/template.json $(OPTS)/PCA_OPTS | check-data
	$(FACECLI) pca $(OUT)/aligned.npz --template-landmarks $(OUT)/template/template.json -o $(OUT)/model.npz $(PCA_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/model.npz,PCA_OPTS)

# synth-modes
$(OUT)/synth/face_mode1_-3sd.ply $(OUT)/synth/face_mode1_+3sd.ply &: $(OUT)/model.npz | check-data
	$(FACECLI) synth $(OUT)/model.npz --modes 3 --sd 3 -o $(OUT)/synth/face.ply

# synth-mean
$(OUT)/synth/mean.ply : $(OUT)/model.npz | check-data
	$(FACECLI) synth $(OUT)/model.npz -o $(OUT)/synth/mean.ply

# figures
$(OUT)/figures/modes_combined.png $(OUT)/figures/modes_shape.png $(OUT)/figures/modes_texture.png $(OUT)/figures/variance_combined.png $(OUT)/figures/variance_shape.png $(OUT)/figures/variance_texture.png &: $(OUT)/model.npz $(OUT)/template/template.json | check-data
	$(FACECLI) render figures $(OUT)/model.npz --landmarks $(OUT)/template/template.json -o $(OUT)/figures

# figure
$(OUT)/figures/registration_%.png: $(OUT)/registered/%.ply $(OUT)/clean/%.ply $(OUT)/landmarks/%.json $(OUT)/template/template.json | check-data
	$(FACECLI) render registration $(OUT)/registered/$*.ply $(OUT)/clean/$*.ply --landmarks $(OUT)/landmarks/$*.json --template-landmarks $(OUT)/template/template.json -o $(OUT)/figures/registration_$*.png

# evaluate
$(OUT)/evaluation.json : $(OUT)/model.npz $(OUT)/aligned.npz $(OUT)/template/template.ply $(foreach n,$(NAMES),$(OUT)/registered/$n.ply) $(foreach n,$(NAMES),$(OUT)/full/$n.ply) $(wildcard $(foreach n,$(NAMES),$(DATA)/gt/$n_gt.npz)) $(OPTS)/EVALUATE_OPTS | check-data
	$(FACECLI) evaluate $(OUT) --data $(DATA) -o $(OUT)/evaluation.json $(EVALUATE_OPTS)
	@$(call opts_held,$(filter $(OPTS)/%,$^),$(OUT)/evaluation.json,EVALUATE_OPTS)

endef
