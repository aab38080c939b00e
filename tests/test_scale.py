"""Bounded memory: align and pca stream the stack (scratch files, column blocks, row runs) and
give the model the in-memory computation gives, to float32 precision.

The oracle is the in-memory align (textures) and PCA of facecli before streaming, frozen here
verbatim in spirit: whole (k, d) float64 arrays, numpy QR, lstsq gain/offset fits.
"""

import numpy as np
import pytest

from facecli.formats.archive import RowStream, load_npz, save_npz
from facecli.formats.images import linear_to_srgb, write_image
from facecli.formats.mesh import Mesh, write_ply
from facecli.geometry.layout import to_paper_layout
from facecli.geometry.pca import basis_blocks, pca_columns
from facecli.outofcore import ColumnStore

from conftest import run_cli
from oracles import generalized_procrustes

# ------------------------------------------------------------------ the in-memory oracle


def _oracle_gram_pca(X, fraction):
    k = len(X)
    mean = X.mean(0)
    Xc = X - mean
    w, U = np.linalg.eigh(Xc @ Xc.T)
    order = np.argsort(w)[::-1]
    w, U = np.clip(w[order], 0.0, None), U[:, order]
    var = w / (k - 1)
    total = float(var.sum())
    nonzero = int((var > total * 1e-12).sum())
    cum = np.cumsum(var) / total
    m = max(1, min(int(np.searchsorted(cum, fraction - 1e-12) + 1), nonzero, k - 1))
    q, r = np.linalg.qr(Xc.T @ (U[:, :m] / np.sqrt(w[:m])))
    return mean, q * np.sign(np.diag(r)), var[:m], total


def _oracle_pca(data, fraction=0.98, missing=None, em_iterations=100, tol=1e-2):
    X = np.array(data, np.float64)
    k = len(X)
    incomplete = [] if missing is None else [i for i in range(k) if missing[i].any()]
    for _ in range(em_iterations if incomplete else 1):
        mean, basis, var, total = _oracle_gram_pca(X, fraction)
        if basis.shape[1] >= k - 1:
            break
        change = 0.0
        for i in incomplete:
            mis = missing[i]
            r = np.where(mis, 0.0, X[i] - mean)
            normal = np.eye(basis.shape[1]) - basis[mis].T @ basis[mis]
            b = np.linalg.lstsq(normal, basis.T @ r, rcond=1e-10)[0]
            fill = mean[mis] + basis[mis] @ b
            change = max(change, float(np.abs(fill - X[i, mis]).max()))
            X[i, mis] = fill
        if change < tol:
            break
    mean, basis, var, total = _oracle_gram_pca(X, fraction)
    return {"mean": mean, "basis": basis, "variance": var, "params": (X - mean) @ basis,
            "total_variance": total}


def _oracle_gain_offset(x, y):
    out = [np.linalg.lstsq(np.c_[x[:, j], np.ones(len(x))], y[:, j], rcond=None)[0]
           for j in range(x.shape[1])]
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


def _oracle_align_textures(T, valid, tol=1e-7, max_iter=100):
    T = np.asarray(T, np.float64)
    w = valid.astype(np.float64)
    wsum = np.maximum(w.sum(0), 1e-12)[:, None]
    average = (T * w[:, :, None]).sum(0) / wsum
    seen = w.sum(0) > 0
    tm, ts = average[seen].mean(0), average[seen].std(0)
    mean = average.copy()
    k = len(T)
    gain, offset = np.ones((k, 3)), np.zeros((k, 3))

    def fit():
        for i in range(k):
            gain[i], offset[i] = _oracle_gain_offset(T[i, valid[i]], mean[valid[i]])

    for _ in range(max_iter):
        fit()
        new = ((T * gain[:, None] + offset[:, None]) * w[:, :, None]).sum(0) / wsum
        m, s = new[seen].mean(0), new[seen].std(0)
        new = (new - m) / np.where(s > 0, s, 1.0) * ts + tm
        change = np.abs(new - mean)[seen].max(initial=0.0)
        mean = new
        if change < tol:
            break
    fit()
    return T * gain[:, None] + offset[:, None], mean


def _oracle_model(shapes, valid, images, fraction=0.98, min_coverage=0.5):
    """The model arrays the in-memory pipeline computed from registered shapes (k, n, 3),
    valid (k, n) and texwarp images (k, H, W, 4)."""
    aligned, gpa_mean, _ = generalized_procrustes(shapes, valid.astype(float))
    S = to_paper_layout(aligned)
    shape = _oracle_pca(S, fraction, np.tile(~valid, (1, 3)))
    ok = images[..., 3] > 0.5
    mask = ok.mean(0) >= min_coverage
    T, tvalid = linear_to_srgb(images[:, mask, :3]), ok[:, mask]
    at, tmean = _oracle_align_textures(T, tvalid)
    X = np.ascontiguousarray(at.transpose(0, 2, 1)).reshape(len(at), -1)
    missing = np.tile(~tvalid, (1, 3))
    count = np.maximum((~missing).sum(0), 1)
    X[missing] = np.broadcast_to(np.where(missing, 0.0, X).sum(0) / count, X.shape)[missing]
    texture = _oracle_pca(X, fraction, missing)
    vs, vt = shape["params"].var(0, ddof=1).sum(), texture["params"].var(0, ddof=1).sum()
    r = np.sqrt(vt / vs)
    combined = _oracle_pca(np.hstack([r * shape["params"], texture["params"]]), fraction)
    out = {"shape_weight": r, "texture_mask": mask, "texture_reference": tmean.T.ravel(),
           "shape_reference": to_paper_layout(gpa_mean[None])[0]}
    for name, p in (("shape", shape), ("texture", texture), ("combined", combined)):
        for key in ("mean", "basis", "variance", "params", "total_variance"):
            if not (name == "combined" and key == "mean"):
                out[f"{name}_{key}"] = p[key]
    return out


# ------------------------------------------------------------------ a small study on disk


def _grid(nx=40, ny=30):
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.r_[np.c_[a.ravel(), b.ravel(), c.ravel()], np.c_[b.ravel(), d.ravel(), c.ravel()]]
    return np.c_[u.ravel(), v.ravel()], faces


def _study(k=8, seed=0, size=(48, 24)):
    """k faces: low-rank shape and texture variation plus noise, random poses and colour
    balance, missing points and texels. Returns (shapes (k, n, 3), valid (k, n), faces,
    uv (n, 2), images (k, H, W, 4))."""
    rng = np.random.default_rng(seed)
    uv, faces = _grid()
    n = len(uv)
    base = np.c_[uv * [150.0, 110.0], 30 * np.sin(3 * uv[:, :1]) * np.cos(2 * uv[:, 1:])]
    modes = rng.normal(size=(4, n, 3)) * np.linspace(4, 0.5, 4)[:, None, None]
    shapes, valid = [], []
    for i in range(k):
        s = base + np.einsum("j,jnc->nc", rng.normal(size=4), modes) + rng.normal(0, .05, (n, 3))
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        R = q * np.sign(np.linalg.det(q))
        shapes.append(s @ R.T + rng.normal(0, 20, 3))
        ok = np.ones(n, bool)
        ok[rng.choice(n, 40 + 10 * i, replace=False)] = False
        ok[:3] = False  # points no scan has
        valid.append(ok)
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w] / [[h], [w]][0][0]
    tmodes = rng.normal(size=(3, h, w, 3)) * 0.05
    images = []
    for i in range(k):
        rgb = 0.3 + 0.2 * np.sin(6 * xx)[..., None] * [1, .8, .6] + \
            np.einsum("j,jhwc->hwc", rng.normal(size=3), tmodes) + rng.normal(0, .01, (h, w, 3))
        rgb = np.clip(rgb * rng.uniform(.8, 1.2, 3) + rng.uniform(-.05, .05, 3), 0.01, 1.0)
        alpha = np.ones((h, w))
        alpha[:, : 2 + i % 3] = 0  # a border some scans lack: the coverage mask decides
        alpha[rng.random((h, w)) < 0.03] = 0  # scattered missing texels
        images.append(np.dstack([rgb, alpha]).astype(np.float32))
    return np.array(shapes), np.array(valid), faces, uv, np.array(images)


def _write_study(root, shapes, valid, faces, uv, images):
    reg, tex = root / "registered", root / "textures"
    for i, (s, ok, im) in enumerate(zip(shapes, valid, images)):
        write_ply(reg / f"f{i:02d}.ply", Mesh(s, faces, uv, None, {"valid": ok.astype(np.uint8)}))
        write_image(tex / f"f{i:02d}.exr", im)
    return sorted(reg.glob("*.ply")), tex


def _relative(a, b):
    return float(np.abs(np.asarray(a, np.float64) - b).max() / max(np.abs(b).max(), 1e-300))


def test_streamed_align_and_pca_give_the_in_memory_model_to_float32_precision(tmp_path,
                                                                            monkeypatch):
    study = _study()
    shapes, valid, faces, uv, images = study
    regs, tex = _write_study(tmp_path, *study)
    # tiny blocks and runs: every sweep crosses many column blocks and row runs
    monkeypatch.setenv("FACECLI_BLOCK_MB", "0.02")
    res = run_cli("align", *regs, "--textures", tex, "-o", tmp_path / "aligned.npz")
    assert res.returncode == 0, res.stderr
    res = run_cli("pca", tmp_path / "aligned.npz", "-o", tmp_path / "model.npz")
    assert res.returncode == 0, res.stderr
    model = load_npz(tmp_path / "model.npz", "model")
    want = _oracle_model(shapes, valid, images)
    k = len(shapes)
    assert len(model["shape_variance"]) < k - 1  # the shape EM imputation ran
    assert np.array_equal(model["texture_mask"], want["texture_mask"])
    for key, value in want.items():
        if key != "texture_mask":
            assert model[key].shape == np.shape(value), key
            assert _relative(model[key], value) < 1e-5, key
    aligned = load_npz(tmp_path / "aligned.npz", "aligned")
    assert aligned["textures"].dtype == np.float32 and aligned["shapes"].dtype == np.float64


def test_column_pca_with_missing_entries_equals_the_in_memory_em():
    rng = np.random.default_rng(3)
    k, d = 12, 900
    X = rng.normal(size=(k, 3)) @ rng.normal(size=(3, d)) + rng.normal(0, 0.05, (k, d))
    missing = rng.random((k, d)) < 0.05
    missing[0] = False  # a complete example too
    start = np.where(missing, 0.0, X)
    want = _oracle_pca(start, 0.9, missing, tol=1e-6)
    store = ColumnStore(k, d, np.float64, block_cols=64)
    store.write_rows(0, start[:5])
    store.write_rows(5, start[5:])
    miss = ColumnStore(k, d, bool, block_cols=64)
    miss.write_rows(0, missing)
    got = pca_columns(store, miss, 0.9, tol=1e-6)
    basis = np.concatenate([B for _, B in basis_blocks(store, got["mean"], got["coef"])])
    assert len(got["variance"]) == 3 < k - 1
    for key in ("mean", "variance", "params", "total_variance"):
        assert _relative(got[key], want[key]) < 1e-9, key
    assert _relative(basis, want["basis"]) < 1e-9
    # the imputed values were written back: the store now holds the completed data
    filled = np.concatenate([store.block(b) for b in range(store.n_blocks)], axis=1)
    assert np.abs(filled[missing] - X[missing]).max() < 0.3
    assert np.array_equal(filled[~missing], start[~missing])


def test_streamed_archive_members_round_trip_and_refuse_nan(tmp_path):
    a = np.random.default_rng(0).normal(size=(37, 101)).astype(np.float32)
    runs = lambda: (a[i:i + 5] for i in range(0, len(a), 5))  # noqa: E731
    save_npz(tmp_path / "s.npz", "aligned", {"x": RowStream(a.shape, np.float32, runs)})
    with np.load(tmp_path / "s.npz") as z:
        assert np.array_equal(z["x"], a)
    member = load_npz(tmp_path / "s.npz", "aligned", lazy=("x",))["x"]
    assert member.shape == a.shape and np.array_equal(np.concatenate(list(member.runs(7))), a)
    a[20, 3] = np.nan
    save_npz(tmp_path / "n.npz", "aligned", {"x": RowStream(a.shape, np.float32, runs)})
    member = load_npz(tmp_path / "n.npz", "aligned", lazy=("x",))["x"]
    with pytest.raises(Exception, match=r"n\.npz.*'x' has NaN"):
        list(member.runs(7))


def test_pca_of_a_stack_with_nan_texels_is_one_line_naming_the_file(tmp_path):
    shapes, valid, faces, uv, images = _study(k=4)
    regs, tex = _write_study(tmp_path, shapes, valid, faces, uv, images)
    assert run_cli("align", *regs, "--textures", tex, "-o", tmp_path / "a.npz").returncode == 0
    data = load_npz(tmp_path / "a.npz", "aligned")
    data["textures"][2, 10] = np.nan
    save_npz(tmp_path / "bad.npz", "aligned", {k: v for k, v in data.items()
                                               if k not in ("kind", "format_version")})
    res = run_cli("pca", tmp_path / "bad.npz", "-o", tmp_path / "m.npz")
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert "bad.npz" in res.stderr and "NaN" in res.stderr and len(res.stderr.splitlines()) == 1
    assert not (tmp_path / "m.npz").exists() and not (tmp_path / "m.csv").exists()


def test_observed_entry_fits_are_lstsqs_minimum_norm_even_when_a_mode_is_unobserved():
    from facecli.geometry.pca import _fit_observed_columns, _modes, _sweep, fit_observed
    from facecli.outofcore import ArrayColumns

    rng = np.random.default_rng(5)
    k, d = 14, 400
    X = rng.normal(size=(k, 3)) @ rng.normal(size=(3, d))  # rank 4 in all: 4 modes
    X[:, :30] += 4 * rng.normal(size=(k, 1)) * rng.normal(size=30)  # a mode living on 30 columns
    missing = rng.random((k, d)) < 0.05
    missing[0, :30] = True  # example 0 sees none of it: its normal matrix is singular
    missing[1] = False
    store, miss = ArrayColumns(X.copy(), block_cols=48), ArrayColumns(missing, block_cols=48)
    mean, G, sumsq, _ = _sweep(store)
    coef, _, _ = _modes(G, sumsq, d, 0.999)
    basis = (X - mean).T @ coef
    Bm = basis[missing[0]]
    assert np.linalg.svd(np.eye(coef.shape[1]) - Bm.T @ Bm, compute_uv=False).min() < 1e-10
    rows = np.flatnonzero(missing.any(1))
    fits, missed = _fit_observed_columns(store, miss, mean, coef, G, rows)
    missed.close()
    want = np.array([fit_observed(basis, mean, X[i], missing[i]) for i in rows])
    assert _relative(fits, want) < 1e-8


_LAUNCH = ("import os, subprocess, sys\n"
           "p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL)\n"
           "_, status, usage = os.wait4(p.pid, 0)\n"
           "print(os.waitstatus_to_exitcode(status), usage.ru_maxrss)\n")


def _peak_mb(cmd, env):
    """Peak resident memory (MB) of one subprocess, the kernel's (wait4). A small launcher
    starts it: a process forked from this one would start from this one's high-water mark."""
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", _LAUNCH, *cmd], env=env, capture_output=True,
                         text=True)
    code, kib = res.stdout.split()
    assert code == "0", res.stderr
    return int(kib) / 1024


def _aligned_stack(path, k, q, seed=0):
    """An aligned.npz of k faces (1 200 points, q texels), rank-4 variation plus noise, 0.5 %
    missing points and texels."""
    rng = np.random.default_rng(seed)
    uv, faces = _grid()
    n = len(uv)
    shapes = rng.normal(size=(k, 4)) @ rng.normal(size=(4, 3 * n)) + rng.normal(0, .01, (k, 3 * n))
    tex = 0.5 + 0.05 * rng.normal(size=(k, 4)) @ rng.normal(size=(4, 3 * q)).astype(np.float32)
    tex += rng.normal(0, 1e-3, tex.shape).astype(np.float32)
    side = int(np.ceil(np.sqrt(q)))
    mask = np.zeros(side * side, bool)
    mask[:q] = True
    save_npz(path, "aligned", {
        "names": np.array([f"f{i:03d}" for i in range(k)]), "shapes": shapes,
        "valid": rng.random((k, n)) > 0.005, "mean_shape": shapes.mean(0), "faces": faces,
        "uv": uv, "scaled": np.array(False), "textures": tex.astype(np.float32),
        "texture_valid": rng.random((k, q)) > 0.005, "mean_texture": tex.mean(0).astype(float),
        "texture_mask": mask.reshape(side, side)})


def test_pca_peak_memory_does_not_grow_with_the_number_of_faces(tmp_path):
    import os
    import sys

    q = 60_000  # 3q = 180 000 texture values a face: 16 more faces are 23 MB as float64
    env = {**os.environ, "FACECLI_BLOCK_MB": "2"}
    peaks = {}
    for k in (16, 32):
        _aligned_stack(tmp_path / f"a{k}.npz", k, q)
        peaks[k] = _peak_mb([sys.executable, "-m", "facecli", "pca", str(tmp_path / f"a{k}.npz"),
                             "-q", "-o", str(tmp_path / f"m{k}.npz")], env)
    model = load_npz(tmp_path / "m32.npz", "model")
    assert model["texture_basis"].shape[1] < 31  # the EM imputation ran at both sizes
    assert peaks[32] - peaks[16] < 8, peaks


def _model_file(path, m, q=60_000, k=10, seed=0):
    """A model.npz of 1 200 points and q texels whose texture model has m modes."""
    from facecli.model import AppearanceModel, PCAModel

    rng = np.random.default_rng(seed)
    uv, faces = _grid()
    n = len(uv)
    side = int(np.ceil(np.sqrt(q)))
    mask = np.zeros(side * side, bool)
    mask[:q] = True

    def part(d, modes, mean):
        basis = np.linalg.qr(rng.normal(size=(d, modes)))[0]
        var = np.linspace(2.0, 1.0, modes) * (1e-3 if mean is not None and mean.mean() < 1 else 1)
        return PCAModel(np.zeros(d) if mean is None else mean, basis, var,
                        rng.normal(size=(k, modes)) * np.sqrt(var), float(var.sum()))

    shape = part(3 * n, 4, np.c_[uv * 100, np.zeros(n)].T.ravel())
    texture = part(3 * q, m, np.full(3 * q, 0.5))
    AppearanceModel(shape=shape, faces=faces, uv=uv, names=np.array([f"f{i}" for i in range(k)]),
                    texture=texture, combined=part(4 + m, 3, None), shape_weight=0.01,
                    texture_mask=mask.reshape(side, side), shape_reference=shape.mean,
                    texture_reference=texture.mean).save(path)


def test_synth_reads_the_bases_by_runs_and_gives_the_faces_of_the_whole_model(tmp_path,
                                                                              monkeypatch):
    import os
    import sys

    from facecli.model import AppearanceModel

    _model_file(tmp_path / "m.npz", 8, q=5000)
    monkeypatch.setenv("FACECLI_BLOCK_MB", "0.05")  # many runs of rows
    whole, lazy = AppearanceModel.load(tmp_path / "m.npz"), \
        AppearanceModel.load(tmp_path / "m.npz", lazy=True)
    c = whole.combined.sample(4, seed=1)
    for a, b in zip(whole.synthesize("combined", c), lazy.synthesize("combined", c)):
        assert np.array_equal(a, b)
    # peak memory: 56 more texture modes are 80 MB of basis, none of which synth holds
    env = {**os.environ, "FACECLI_BLOCK_MB": "2"}
    peaks = {}
    for m in (8, 64):
        _model_file(tmp_path / f"m{m}.npz", m)
        peaks[m] = _peak_mb([sys.executable, "-m", "facecli", "synth", str(tmp_path / f"m{m}.npz"),
                             "--random", "2", "-q", "-o", str(tmp_path / f"s{m}" / "face.ply")],
                            env)
    assert (tmp_path / "s64" / "face_002.ply").is_file()
    assert peaks[64] - peaks[8] < 20, peaks
