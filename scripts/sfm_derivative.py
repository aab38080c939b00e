"""Write facecli/synthetic/sfm_shape_3448.npz, the compact derivative of the Surrey Face Model
that `facecli simulate --population sfm` draws its faces from (facecli/synthetic/SFM_NOTICE.md).

    git -C EOS show HEAD:share/sfm_shape_3448.bin > /tmp/sfm.bin
    .venv/bin/python scripts/sfm_derivative.py /tmp/sfm.bin [--modes 30] [--commit SHA]

Reads eos's cereal binary archive with numpy (MorphableModel version 1: the shape PcaModel —
mean, orthonormal basis, eigenvalues, triangle list —, an empty colour PcaModel, per-vertex
texture coordinates as doubles). Writes the mean (3448, 3) float32 mm, the first `--modes`
principal components scaled by their standard deviations (modes, 3448, 3) float16 mm, their
standard deviations, the triangles with the mouth slit closed (the model's mouth is a hole
between the lips; the simulated scanner sees closed lips), the texture coordinates and the
nine landmarks' vertices (ibug_to_sfm.txt; the nose bridge is the deepest midline vertex
between the eyes, the sellion).
"""

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "facecli" / "synthetic" / "sfm_shape_3448.npz"
EOS_COMMIT = "ce984207a51c2edd2e7568a64fec9b98ef61aeed"
# facecli's nine landmarks (LANDMARK_NAMES order; left/right from the observer's view) as SFM
# vertices, from eos's share/ibug_to_sfm.txt: ibug 9 chin bottom, 49 the subject's right mouth
# corner, 55 the left one, 31 nose tip, 37/40 the subject's right eye outer/inner corner, 43/46
# the left eye inner/outer corner; the nose bridge is found (below)
IBUG = {"chin": 33, "mouth_left": 398, "mouth_right": 812, "nose_tip": 114, "left_eye_left": 177,
        "left_eye_right": 181, "nose_bridge": None, "right_eye_left": 614, "right_eye_right": 610}


def read_eos_model(path):
    """The shape PcaModel and texture coordinates of an eos MorphableModel file (version 1)."""
    b = Path(path).read_bytes()
    pos = 0

    def take(dtype, n):
        nonlocal pos
        a = np.frombuffer(b, dtype, n, pos)
        pos += a.nbytes
        return a

    def matrix():  # Eigen: int32 rows, int32 cols, column-major data
        r, c = (int(x) for x in take("<i4", 2))
        return take("<f4", r * c).reshape(c, r).T

    def pca():
        mean, basis, ev = matrix(), matrix(), matrix()
        n = int(take("<u8", 1)[0])
        return mean.ravel(), basis, ev.ravel(), take("<i4", 3 * n).reshape(n, 3)

    version = int(take("<u4", 1)[0])
    if version != 1:
        raise SystemExit(f"{path}: MorphableModel version {version}, this reads version 1")
    shape = pca()
    pca()  # the colour model: empty in the shape-only SFM
    n = int(take("<u8", 1)[0])
    uv = take("<f8", 2 * n).reshape(n, 2)
    if pos != len(b):
        raise SystemExit(f"{path}: {len(b) - pos} bytes left over")
    return shape, uv


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="eos's share/sfm_shape_3448.bin")
    ap.add_argument("--modes", type=int, default=30)
    ap.add_argument("--commit", default=EOS_COMMIT, help="the eos commit the file came from")
    a = ap.parse_args()
    (mean, basis, ev, tri), uv = read_eos_model(a.model)
    V = mean.reshape(-1, 3).astype(np.float64)
    sd = np.sqrt(ev[:a.modes])
    comps = (basis[:, :a.modes] * sd).T.reshape(a.modes, -1, 3)

    import sys
    sys.path.insert(0, str(ROOT))
    from facecli.geometry.meshops import close_holes

    closing = close_holes(tri.astype(np.int64), V)
    F = np.concatenate([tri, closing]).astype(np.int32)
    k = dict(IBUG)
    eyes = V[[IBUG["left_eye_right"], IBUG["right_eye_left"]]]
    mid = np.flatnonzero((np.abs(V[:, 0]) < 3) & (V[:, 1] > eyes[:, 1].mean() - 10)
                         & (V[:, 1] < eyes[:, 1].mean() + 25))
    k["nose_bridge"] = int(mid[np.argmin(V[mid, 2])])
    np.savez_compressed(
        OUT, mean=V.astype(np.float32), components=comps.astype(np.float16),
        sd=sd.astype(np.float32), triangles=F, closing_triangles=np.array(len(closing)),
        uv=uv.astype(np.float32), landmark_vertex=np.array(list(k.values()), np.int32),
        landmark_names=np.array(list(k)), source=np.array(
            f"github.com/patrikhuber/eos@{a.commit}:share/sfm_shape_3448.bin (Surrey Face Model, "
            "shape-only, 3448 vertices; free for non-commercial use)"))
    print(f"{OUT}: {len(V)} vertices, {len(F)} triangles ({len(closing)} close the mouth), "
          f"{a.modes} of {len(ev)} modes ({ev[:a.modes].sum() / ev.sum():.1%} of the variance), "
          f"nose bridge vertex {k['nose_bridge']}, {OUT.stat().st_size / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
