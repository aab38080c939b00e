"""The build folder's layout (OUT): the one place that spells its sub-folders and file names.

The Makefile writes the same layout (docs/makefile.md); everything in Python that reads or
writes a build folder asks a `Build` for its paths.

    OUT/clean/NAME.ply          cleaned scans           OUT/landmarks/NAME.json  their landmarks
    OUT/segments/NAME.ply       cleaned scans with a per-vertex label (face, hair, skin, other)
    OUT/first/NAME.ply          first-pass registrations of the consensus scans
    OUT/full/NAME.ply           registrations against the full template
    OUT/template/template.ply   the pruned template     OUT/template/template.json its landmarks
    OUT/template/landmark_prior.json   the annotated scans' landmarks on the full template
    OUT/template/consensus_landmarks.json   the full template's consensus landmarks
    OUT/registered/NAME.ply     registrations cropped to the pruned template
    OUT/textures/NAME.exr       warped textures         OUT/aligned.npz, OUT/model.npz
    OUT/figures/                figures                 OUT/evaluation.json
"""

from dataclasses import dataclass
from pathlib import Path

# the sub-folders of a build whose file names are scan NAMEs (provenance names inputs by them)
SCAN_FOLDERS = ("clean", "segments", "landmarks", "first", "full", "registered", "textures")


@dataclass(frozen=True)
class Build:
    """Paths of the build folder `out`; it reads nothing but folder listings."""

    out: Path

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))

    def clean(self, name):
        return self.out / "clean" / f"{name}.ply"

    def landmarks(self, name):
        return self.out / "landmarks" / f"{name}.json"

    def segment(self, name):
        """The cleaned scan with its per-vertex `label` (facecli segment)."""
        return self.out / "segments" / f"{name}.ply"

    def first(self, name):
        """The first-pass registration of a consensus scan (manual template landmarks)."""
        return self.out / "first" / f"{name}.ply"

    def full(self, name):
        return self.out / "full" / f"{name}.ply"

    def registered(self, name):
        return self.out / "registered" / f"{name}.ply"

    def texture(self, name):
        return self.textures_dir / f"{name}.exr"

    @property
    def textures_dir(self):
        return self.out / "textures"

    def figure(self, file_name):
        return self.figures / file_name

    def registration_figure(self, name):
        """The registration check of scan NAME (render registration)."""
        return self.figures / f"registration_{name}.png"

    def synth(self, file_name):
        """A synthesized face of the build's model (OUT/synth/FILE)."""
        return self.out / "synth" / file_name

    @property
    def template(self):
        return self.out / "template" / "template.ply"

    @property
    def texels(self):
        """The pruned template's texture space (prune writes it beside the template)."""
        return self.template.with_suffix(".texels.npz")

    @property
    def template_landmarks(self):
        return self.out / "template" / "template.json"

    @property
    def landmark_prior(self):
        """Where the annotated scans put the landmarks on the full template (landmark-prior)."""
        return self.out / "template" / "landmark_prior.json"

    @property
    def consensus_landmarks(self):
        """The full template's landmarks from the annotated scans (landmark-consensus)."""
        return self.out / "template" / "consensus_landmarks.json"

    # the stamps of the steps that leave their outputs untouched when their bytes would not
    # change: they record that the step ran (the Makefile's keep-identical rules)
    @property
    def landmark_prior_ran(self):
        return self.out / "template" / ".landmark_prior"

    @property
    def consensus_ran(self):
        return self.out / "template" / ".consensus"

    @property
    def pruned_ran(self):
        return self.out / "template" / ".pruned"

    @property
    def aligned(self):
        return self.out / "aligned.npz"

    @property
    def model(self):
        return self.out / "model.npz"

    @property
    def model_table(self):
        """Every face's parameters, as a CSV (pca writes it beside the model)."""
        return self.out / "model.csv"

    @property
    def figures(self):
        return self.out / "figures"

    @property
    def evaluation(self):
        return self.out / "evaluation.json"

    def names(self, folder="registered"):
        """Sorted scan NAMEs with a file in OUT/`folder`; hidden files (the temporary files of
        an interrupted write, `.NAME.XXXX.tmp.ply`) are not outputs and never listed."""
        suffix = ".exr" if folder == "textures" else ".json" if folder == "landmarks" else ".ply"
        d = self.out / folder
        if not d.is_dir():
            return []
        return sorted(p.stem for p in d.iterdir()
                      if p.suffix == suffix and not p.name.startswith(".") and p.is_file())

    def registrations(self):
        """The registered PLY paths, sorted by NAME."""
        return [self.registered(n) for n in self.names("registered")]
