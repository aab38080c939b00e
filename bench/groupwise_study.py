"""Groupwise correspondence (statistical non-rigid ICP) on a finished `make all` build: every
scan re-registered with the shape model of the other scans' registrations as the prior, against
ground truth (docs/accuracy.md, "Groupwise correspondence").

    .venv/bin/python bench/groupwise_study.py --data DATA --out OUT [--variants ...]

A second pass, for every scan but the template's: the first-pass registration
(OUT/registered/NAME.ply, the pruned template) is the start; the shape model (align's
generalized Procrustes, the model's PCA with its leave-one-out residual) of the OTHER scans'
current registrations (the template's own included; leave-one-out, so no scan sees its own
answer — `--include-self` builds it with the scan itself, to show what that does) is the prior
of facecli.fit.model_rounds (closest points ↔ shape posterior), the model face is refined by
register.refine_warp (the residual the modes leave out; `refine` iterations, `stiff` its last
stiffness α) and projected onto the scan (closest points). Rounds repeat it from the previous
round's registrations. Other variants: `mean=1` registers the model's mean face (the mean of
the others' registrations) onto the scan with register (TPS through the nine landmark pairs,
`refine` iterations) instead of starting from the first pass (`iters=0`: that alone); `lm=1`
lets the posterior observe the scan's nine landmarks too; `oracle=1` builds the prior from the
others' TRUE correspondents (a bound: what the prior gives when the group's correspondence is
right). For each variant and round: the true correspondence error (mean over every counted
point of every scan but the template's, p95, the range of the per-scan means), its normal and
tangential parts (along the true surface's normal, and in its tangent plane: RMS), CPU seconds
per scan, the mean distance from every scan's manual landmarks to where its registration puts
the template's (no ground truth needed), and how far the model faces lie from their scans.
For the first pass also what its error is made of across the group (systematic). Reads
DATA/gt; writes nothing.

Variant syntax: `modes=M,noise=S,refine=N,stiff=A,rounds=R,iters=I,mean=0|1,lm=0|1,oracle=0|1`
(any subset; defaults modes=all (98 % of the variance), noise=0.25, refine=20, stiff=30,
rounds=1, iters=4 model rounds). docs/accuracy.md has the table.
"""

import argparse
import time
from pathlib import Path

import numpy as np

from facecli.cli.files import read_landmark_json
from facecli.completion import landmark_rows, shape_residual
from facecli.fit import model_rounds
from facecli.formats.mesh import read_mesh
from facecli.geometry import meshops
from facecli.geometry.closest import closest_points, interpolate, surface_tree
from facecli.geometry.layout import from_paper_layout
from facecli.model import PCAModel, build_pca
from facecli.stages import rigid
from facecli.stages.align import align_shapes
from facecli.stages.register import STIFFNESS, refine_warp, register
from facecli.synthetic.groundtruth import load_gt, scan_surface_tree, sidecar_path, source_locations

DEFAULTS = {"modes": 0, "noise": 0.25, "refine": 20, "stiff": STIFFNESS[1], "rounds": 1,
            "iters": 4, "fraction": 0.98, "mean": 0, "lm": 0, "oracle": 0}


def load(data, out):
    """(template NAME, pruned template (vertices (n, 3), faces (m, 3)), {NAME: dict(scan Mesh,
    labels, tree, first-pass vertices (n, 3), valid (n,), gt, landmarks (9, 3))}, the map
    (9, n) from the template's vertices to its landmarks)."""
    names = sorted(p.stem for p in (out / "registered").glob("*.ply"))
    t = data / "template.txt"
    tname = t.read_text().strip() if t.exists() else names[0]
    T = read_mesh(out / "template" / "template.ply", no_texture=True)
    scans = {}
    for n in names:
        mesh = read_mesh(out / "clean" / f"{n}.ply", no_texture=True)
        reg = read_mesh(out / "registered" / f"{n}.ply", no_texture=True)
        labels = mesh.props.get("boundary")
        labels = (meshops.boundary_labels(mesh.vertices, mesh.faces) if labels is None
                  else labels.astype(np.int8))
        scans[n] = {"mesh": mesh, "labels": labels,
                    "tree": surface_tree(mesh.vertices, mesh.faces),
                    "first": np.asarray(reg.vertices, np.float64),
                    "valid": np.asarray(reg.props["valid"]) > 0,
                    "gt": load_gt(sidecar_path(data, n)),
                    "landmarks": read_landmark_json(out / "landmarks" / f"{n}.json")["points"]}
    lm = read_landmark_json(out / "template" / "template.json")
    lmap = landmark_rows(T.faces, lm["triangle"], lm["barycentric"], len(T.vertices))
    return (tname, (np.asarray(T.vertices, np.float64), np.asarray(T.faces, np.int64)), scans,
            lmap)


def truth_of(template_points, gt_template, gt):
    """Where each template point's true correspondent lies on the scan (n, 3), the true
    surface's unit normal there (n, 3), and whether it is counted (n,) bool (on the scanned
    surface: groundtruth.correspondence_error's rule)."""
    tri, bary = source_locations(gt_template, template_points)
    V, F = gt["gt_vertices_posed"], gt["src_triangles"].astype(np.int64)
    truth = interpolate(V, F, tri, bary)
    normals = meshops.face_normals(np.asarray(V, np.float64), F)[tri]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    tree, spacing = scan_surface_tree(gt)
    return truth, normals, tree.query(truth)[0] < 1.5 * spacing


def report(regs, truths, tname, scans=None, lmap=None):
    """mean, p95, worst scan's mean, normal and tangential RMS (mm) over every scan but the
    template's; with scans and lmap also `landmarks`: the mean distance (mm) from each scan's
    manual landmarks to where its registration puts the template's (no ground truth needed:
    a criterion a build could use)."""
    errs, means, normal, tangential, lm = [], [], [], [], []
    for n, X in regs.items():
        if n == tname:
            continue
        if scans is not None:
            lm.append(np.linalg.norm(lmap @ X - scans[n]["landmarks"], axis=1).mean())
        truth, N, counted = truths[n]
        e = (X - truth)[counted]
        en = (e * N[counted]).sum(1)
        d = np.linalg.norm(e, axis=1)
        errs.append(d)
        means.append(d.mean())
        normal.append(en ** 2)
        tangential.append(d ** 2 - en ** 2)
    d = np.concatenate(errs)
    return {"mean": float(d.mean()), "p95": float(np.percentile(d, 95)), "worst": max(means),
            "best": min(means), "normal": float(np.sqrt(np.concatenate(normal).mean())),
            "tangential": float(np.sqrt(np.maximum(np.concatenate(tangential), 0).mean())),
            "landmarks": float(np.mean(lm)) if lm else None}


def shape_model(shapes, valid, modes, fraction):
    """The shape model (PCAModel with its residual) of registrations (k, n, 3) with valid
    (k, n): align's Procrustes (size kept), the PCA, its first `modes` modes (0: all kept)."""
    a = align_shapes(shapes, valid)
    X = np.vstack(list(a["aligned"].runs()))
    m = build_pca(X, ~np.asarray(valid, bool), fraction, tile=3, residual=False)
    keep = m.n_modes if modes <= 0 else min(modes, m.n_modes)
    rho, length = shape_residual(X, keep, m.mean, np.tile(~np.asarray(valid, bool), (1, 3)))
    return PCAModel(m.mean, m.basis[:, :keep], m.variance[:keep], None, m.total_variance,
                    rho, length)


def second_pass(shape, X, TF, tlabels, scan, sample, v, lmap):
    """One scan's registration with `shape` as the prior, from X (n, 3): (vertices, valid).
    mean=1: from the model's mean face registered onto the scan (register: TPS through the
    landmarks, lmap (9, n) their rows on the template, and `refine` iterations) instead of X;
    lm=1: the scan's landmarks observed by the model rounds too."""
    face, labels, tree = scan["mesh"], scan["labels"], scan["tree"]
    if v["mean"]:
        M = from_paper_layout(shape.mean)
        reg = register(M, TF, lmap @ M, face, scan["landmarks"], refine=v["refine"],
                       template_labels=tlabels)
        if v["iters"] == 0:
            return reg["vertices"], reg["valid"]
        X = reg["vertices"]
    lm = ({"landmarks": scan["landmarks"], "landmark_map": lmap} if v["lm"] else {})
    X = model_rounds(shape, X, face, labels, tree, sample, v["iters"], v["noise"], **lm)
    # how far the model face lies from the scan (RMS, mm): what the residual refinement must
    # take up, along the surface as well as across it
    gap = float(np.sqrt((closest_points(face.vertices, face.faces, X, tree)[0] ** 2).mean()))
    GAPS.append(gap)
    if v["refine"] > 0:
        X = refine_warp(X, TF, tlabels, face, labels, tree, v["refine"],
                        stiffness=(STIFFNESS[0], v["stiff"]))
    d, tri, C, bary = closest_points(face.vertices, face.faces, X, tree)
    where = meshops.point_boundary_label(face.faces, labels, tri, bary)
    valid = where == meshops.INTERIOR
    offset = meshops.harmonic_fill(TF, C - X, valid | (where == meshops.OUTER_BORDER))
    return np.where(valid[:, None], C, X + offset), valid


def systematic(regs, valid, truths, tname):
    """Print what the first pass's error is made of across the group: each scan's error field
    (registration − truth, rotated into the common Procrustes frame) split into the group's
    mean error field (a bias every registration shares: no groupwise method sees it), the
    part in the span of the leave-one-out shape model of the others' registrations (the prior
    takes it for shape) and the rest (what a statistical prior can remove)."""
    names = [n for n in regs if n != tname]
    a = align_shapes(np.stack([regs[n] for n in names]), np.stack([valid[n] for n in names]))
    E = []
    for i, n in enumerate(names):
        truth, _, counted = truths[n]
        e = (regs[n] - truth) @ a["rotations"][i].T * a["scales"][i]
        E.append(np.where(counted[:, None], e, 0.0))
    E = np.stack(E)
    total = float((E ** 2).sum())
    bias = E.mean(0)
    shared = float(len(E) * (bias ** 2).sum())
    X = np.vstack(list(a["aligned"].runs()))
    inspan = 0.0
    for i in range(len(names)):
        others = np.delete(X, i, axis=0)
        C = others - others.mean(0)
        U = np.linalg.svd(C, full_matrices=False)[2]          # the others' modes (k - 1, 3n)
        r = to_paper(E[i] - bias)
        inspan += float(((U @ r) ** 2).sum())
    print(f"  first pass's error energy: {100 * shared / total:.0f} % the group's mean error "
          f"field, {100 * inspan / total:.0f} % in the span of the others' modes, "
          f"{100 * (1 - (shared + inspan) / total):.0f} % the rest", flush=True)


def to_paper(points):
    return np.ascontiguousarray(np.asarray(points).T.ravel())


GAPS = []  # the model faces' RMS distances from their scans, of the variant running


def parse(text):
    v = dict(DEFAULTS)
    for part in filter(None, text.split(",")):
        k, val = part.split("=")
        v[k] = type(DEFAULTS[k])(float(val)) if isinstance(DEFAULTS[k], int) else float(val)
    return v


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True, help="a finished make all build of DATA")
    ap.add_argument("--variants", nargs="*", default=["rounds=2"])
    ap.add_argument("--include-self", action="store_true",
                    help="each scan's model built with its own registration too (not leave-one-out)")
    args = ap.parse_args()
    tname, (TV, TF), scans, lmap = load(args.data, args.out)
    tlabels = meshops.boundary_labels(TV, TF)
    sample = rigid.subsample(TV, 3.0)
    truths = {n: truth_of(TV, scans[tname]["gt"], s["gt"]) for n, s in scans.items()}

    def show(label, rep, cpu=None):
        extra = "" if cpu is None else f", {cpu:.1f} s CPU per scan"
        extra += f", landmark residual {rep['landmarks']:.3f} mm" if rep["landmarks"] else ""
        print(f"{label}: mean {rep['mean']:.3f} mm, p95 {rep['p95']:.2f}, per scan "
              f"{rep['best']:.2f}-{rep['worst']:.2f}, normal {rep['normal']:.2f} / tangential "
              f"{rep['tangential']:.2f} mm RMS{extra}", flush=True)

    first = {n: s["first"] for n, s in scans.items()}
    valid0 = {n: s["valid"] for n, s in scans.items()}
    show(f"{args.out.name}: first pass (the build's registered/)",
         report(first, truths, tname, scans, lmap))
    systematic(first, valid0, truths, tname)
    for text in args.variants:
        v = parse(text)
        regs, valid = dict(first), dict(valid0)
        for r in range(int(v["rounds"])):
            start, new, new_valid = time.process_time(), {}, {}
            for n, s in scans.items():
                if n == tname:
                    new[n], new_valid[n] = regs[n], valid[n]
                    continue
                others = [m for m in scans if m != n or args.include_self]
                # oracle=1: the others' true correspondents instead of their registrations (a
                # bound: what the prior gives when the group's correspondence is right)
                src = ({m: truths[m][0] for m in scans} if v["oracle"] else regs)
                ok = ({m: truths[m][2] for m in scans} if v["oracle"] else valid)
                shape = shape_model(np.stack([src[m] for m in others]),
                                    np.stack([ok[m] for m in others]), int(v["modes"]),
                                    v["fraction"])
                new[n], new_valid[n] = second_pass(shape, regs[n], TF, tlabels, s, sample,
                                                   v, lmap)
            regs, valid = new, new_valid
            cpu = (time.process_time() - start) / (len(scans) - 1)
            if GAPS:
                print(f"    the model faces lie {np.mean(GAPS):.2f} mm RMS from their scans "
                      f"(per scan {min(GAPS):.2f}-{max(GAPS):.2f})", flush=True)
                GAPS.clear()
            show(f"  {text or 'defaults'}{' (self included)' if args.include_self else ''}, "
                 f"round {r + 1}", report(regs, truths, tname, scans, lmap), cpu)


if __name__ == "__main__":
    main()
