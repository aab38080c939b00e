"""Statistics on the model's aligned shapes: Procrustes ANOVA / regression with permutation tests
by residual randomization (RRPP), and the effects of the terms.

The definitions are those of R's RRPP (`lm.rrpp`, geomorph's `procD.lm`), docs/statistics.md:

- the response Y (k, d) is the aligned shapes (mm) or textures as aligned.npz holds them; sums
  of squares are summed over every coordinate (mm²);
- for each term j a reduced and a full design (column subsets of the whole model's design X,
  by the SS type: I sequential, II, III), SS_j = RSS(reduced) − RSS(full), F_j = (SS_j / df_j) /
  (RSS(whole model) / df_res), R²_j = SS_j / TSS;
- permutations (RRPP): Y* = fitted(reduced) + residuals(reduced)[perm], the same permutations for
  every term, the first one the identity (the observed statistic), p = #(F* ≥ F_obs) /
  (iterations + 1); Z: RRPP's effect size of the observed F in its permutation distribution
  (Box-Cox transformed, `effect_size`).

Everything runs on the k × k Gram matrix K = Y_c Y_cᵀ (Y_c: Y centred): with H the projection
onto a design's columns, ||H Y||² = Σ H ∘ K. For term j with reduced projection H_r, residual
maker R_r = I − H_r, D_j = H_f − H_r and R = I − H_whole, both of which annihilate H_r:
SS*_j = Σ D_j ∘ K_j[p][:, p] and RSS*_j = Σ R ∘ K_j[p][:, p] with K_j = R_r K R_r: the
direct way (_permuted_gather) is one gather of K_j's upper triangle per term and permutation,
whatever the number of points; the fast way (_permuted_projected, the default) works in the
whole model's column space (rank r): one (r × k)(k × k) product per permutation shared by all
the terms, and r × r algebra per term. Permutations permute rows of bases by indexing, never
by k × k permutation matrices. Functions here neither print nor touch files
(facecli/cli/stats.py does).
"""

import math
from dataclasses import dataclass, field

import numpy as np

SS_TYPES = ("I", "II", "III")
MISSING = {"", "na", "nan", "n/a", "null", "none", "."}
P_TOLERANCE = 1e-9  # relative: F* within this of F_obs counts as ≥ (rounding of equal sums)


class StatsError(ValueError):
    """A model that cannot be fitted to these data (the message says why)."""


# ----------------------------------------------------------------------------- covariates

def covariate_table(rows, names, columns):
    """The covariates of the scans `names` (k,) from CSV `rows` (a list of dicts, as
    csv.DictReader gives them), for the `columns` the formula uses.

    Returns (table {column: (k,) float64 or str array}, kinds {column: 'numeric' |
    'categorical'}, extra (rows whose name is no scan)). A column whose every value (over the k
    scans) parses as a finite number is numeric, any other categorical. Raises StatsError for
    duplicate names, a scan missing from the rows, a missing value (empty, NA, NaN …).
    """
    by_name = {}
    for i, row in enumerate(rows):
        name = (row.get("name") or "").strip()
        if name in by_name:
            raise StatsError(f"name {name!r} is on two rows ({by_name[name][0] + 2} and "
                             f"{i + 2})")
        by_name[name] = (i, row)
    missing = [n for n in names if n not in by_name]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise StatsError(f"scan {missing[0]!r}{more} of the aligned stack has no row")
    extra = len(set(by_name) - set(names))
    table, kinds = {}, {}
    for col in columns:
        values = []
        for n in names:
            i, row = by_name[n]
            v = row.get(col)
            v = "" if v is None else str(v).strip()
            if v.lower() in MISSING:
                raise StatsError(f"scan {n!r} (row {i + 2}) has no value for {col!r}")
            values.append(v)
        numbers = _numbers(values)
        if numbers is not None:
            table[col], kinds[col] = numbers, "numeric"
        else:
            table[col], kinds[col] = np.array(values), "categorical"
    return table, kinds, extra


def _numbers(values):
    try:
        x = np.array([float(v) for v in values], np.float64)
    except ValueError:
        return None
    return x if np.isfinite(x).all() else None


# ---------------------------------------------------------------------------------- design

@dataclass
class Design:
    """The model's design matrix X (k, c) with an intercept column first; terms: the formula's
    term names in order; columns: each term's column indices into X; factors: each term's
    variables (a set); column_names (c,); levels {categorical column: sorted levels}."""

    X: np.ndarray
    terms: list
    columns: list
    factors: list
    column_names: list
    levels: dict = field(default_factory=dict)


def required_columns(formula):
    """The covariate columns `formula` (a Wilkinson formula, '~ a + b') names, sorted."""
    f = _formula(formula)
    return sorted(str(v) for v in f.required_variables)


def _formula(formula):
    from formulaic import Formula

    text = formula.strip()
    if not text.startswith("~"):
        if "~" in text:
            raise StatsError(f"formula {formula!r}: no left-hand side (the response is the "
                             "shapes): write '~ a + b'")
        text = "~ " + text
    try:
        f = Formula(text)
    except Exception as e:  # noqa: BLE001 - formulaic's parser raises several types
        raise StatsError(f"formula {formula!r}: {' '.join(str(e).split())}") from None
    if hasattr(f, "lhs"):
        raise StatsError(f"formula {formula!r}: no left-hand side (the response is the shapes)")
    return f


def design_matrix(formula, table, kinds):
    """The Design of `formula` over the covariates `table` (covariate_table's): numeric columns
    as they are, categorical ones treatment-coded against their first level (sorted)."""
    import pandas as pd

    f = _formula(formula)
    levels = {}
    data = {}
    for col, values in table.items():
        if kinds[col] == "numeric":
            data[col] = values
        else:
            lv = sorted(set(values.tolist()))
            if len(lv) < 2:
                raise StatsError(f"column {col!r} is categorical with one level ({lv[0]!r}): "
                                 "a term needs at least two")
            levels[col] = lv
            data[col] = pd.Categorical(values, categories=lv)
    try:
        mm = f.get_model_matrix(pd.DataFrame(data), na_action="raise")
    except Exception as e:  # noqa: BLE001 - formulaic's evaluation raises several types
        raise StatsError(f"formula {formula!r}: {' '.join(str(e).split())}") from None
    spec = mm.model_spec
    X = np.asarray(mm, np.float64)
    names = [str(c) for c in mm.columns]
    terms, columns, factors = [], [], []
    intercept = False
    for term, sl in spec.term_slices.items():
        cols = list(range(X.shape[1]))[sl]
        if str(term) == "1":
            intercept = cols == [0]
            continue
        terms.append(str(term))
        columns.append(cols)
        factors.append({str(fa) for fa in term.factors})
    if not intercept:
        raise StatsError(f"formula {formula!r}: the model needs its intercept (no '- 1' / '+ 0')")
    if not terms:
        raise StatsError(f"formula {formula!r}: no terms to test")
    return Design(X, terms, columns, factors, names, levels)


def term_models(design, ss_type):
    """Per term: (reduced columns, full columns) of design.X for sums of squares of `ss_type`
    (as RRPP's: I terms before j / up to j; II terms that do not contain j / those plus j; III
    all but j / all)."""
    t = len(design.terms)
    every = [0] + [c for cols in design.columns for c in cols]
    out = []
    for j in range(t):
        if ss_type == "I":
            before = [0] + [c for cols in design.columns[:j] for c in cols]
            out.append((before, before + design.columns[j]))
        elif ss_type == "II":
            keep = [i for i in range(t) if i != j and not design.factors[j] <= design.factors[i]]
            red = [0] + [c for i in keep for c in design.columns[i]]
            out.append((red, sorted(red + design.columns[j])))
        elif ss_type == "III":
            drop = set(design.columns[j])
            out.append(([c for c in every if c not in drop], every))
        else:
            raise StatsError(f"unknown SS type {ss_type!r} (want I, II or III)")
    return out


def _basis(A, tol=1e-9):
    """An orthonormal basis (k, r) of the columns of A (k, c), r its numerical rank."""
    U, s, _ = np.linalg.svd(A, full_matrices=False)
    if not len(s):
        return U[:, :0]
    return U[:, s > tol * max(s[0], 1e-300) * max(A.shape)]


# ------------------------------------------------------------------------------ the response

def sweep(source, X, dtype=np.float64):
    """One sweep over the response: (K (k, k) = Y_c Y_cᵀ of the centred response, mean (d,),
    coefficients B (c, d) of the least-squares fit Y ≈ X B).

    source: an array (k, d) or a row source with .shape and .runs() (an NpzMember, read by
    runs of rows into a column-block scratch store, facecli.outofcore.ColumnStore), so memory
    holds K, B and one block of columns, never Y whole.
    """
    from facecli.outofcore import ArrayColumns, ColumnStore

    k, d = source.shape
    if hasattr(source, "runs"):
        store = ColumnStore(k, d, dtype)
        i = 0
        for run in source.runs():
            store.write_rows(i, run)
            i += len(run)
    else:
        store = ArrayColumns(np.asarray(source))
    P = np.linalg.pinv(X)  # (c, k)
    K = np.zeros((k, k))
    mean = np.empty(d)
    B = np.empty((X.shape[1], d))
    for b in range(store.n_blocks):
        cols = store.columns(b)
        Yb = np.asarray(store.block(b), np.float64)
        m = Yb.mean(0)
        mean[cols] = m
        B[:, cols] = P @ Yb
        Yc = Yb - m
        K += Yc @ Yc.T
    if hasattr(store, "close"):
        store.close()
    return (K + K.T) / 2, mean, B


# ------------------------------------------------------------------------------- the tests

def effect_size(values):
    """RRPP's effect size (effect.size) of values[0] (the observed statistic) among `values`
    (n,) (it and the permutations'): a Box-Cox transform whose λ maximizes the profile
    likelihood of the permutations' values (values[1:]) over [−2, 2] (|λ| < 0.001: log), then
    the standard deviate of the transformed observed value among all n (centred, the standard
    deviation over n). Values ≤ 0 anywhere: |x| + 1 first (as RRPP's powerTrans returns them).
    """
    from scipy.optimize import minimize_scalar

    y = np.asarray(values, np.float64)
    if len(np.unique(y)) == 1:
        return 0.0
    if (y <= 0).any():
        y = np.abs(y) + 1
    eps = 1e-3
    perm = y[1:]
    yy = perm / np.exp(np.mean(np.log(perm)))
    logy = np.log(yy)
    n = len(perm)

    def nll(la):
        if abs(la) > eps:
            yt = (yy ** la - 1) / la
        else:
            yt = logy * (1 + (la * logy) / 2 * (1 + (la * logy) / 3 * (1 + (la * logy) / 4)))
        ss = np.sum((yt - yt.mean()) ** 2)
        return n / 2 * np.log(ss) if ss > 0 else -np.inf

    la = float(minimize_scalar(nll, bounds=(-2, 2), method="bounded",
                               options={"xatol": np.finfo(float).eps ** 0.25}).x)
    if abs(la) < eps:
        la = 0.0
    x = np.log(y) if la == 0 else (y ** la - 1) / la
    x = x - x.mean()
    sd = math.sqrt(np.sum(x ** 2) / len(x))
    return float(x[0] / sd) if sd > 0 else 0.0


def permutations(k, iterations, seed):
    """(iterations + 1, k) int32: the identity, then `iterations` random permutations (seeded)."""
    rng = np.random.default_rng(seed)
    P = np.empty((iterations + 1, k), np.int32)
    P[0] = np.arange(k)
    for i in range(1, iterations + 1):
        P[i] = rng.permutation(k)
    return P


def procrustes_anova(K, design, ss_type="I", iterations=999, seed=0, method="projected",
                     block_bytes=32 << 20):
    """The ANOVA table of the response whose centred Gram matrix is K (k, k), on `design`.

    Returns dict: terms [{term, df, SS, MS, R2, F, Z, p}], residual {df, SS}, total {df, SS},
    n (k), and F_perm (t, iterations + 1): every term's F under the permutations (first the
    observed). method: 'projected' (the fast way, _permuted_projected) or 'gather' (the direct
    one, _permuted_gather; the same numbers). block_bytes bounds the scratch memory.
    Raises StatsError when the model has as many columns as faces or a term adds nothing.
    """
    K = np.asarray(K, np.float64)
    K = (K + K.T) / 2
    k = len(K)
    X = design.X
    Qw = _basis(X)
    rank = Qw.shape[1]
    dfe = k - rank
    if dfe < 1:
        raise StatsError(f"{k} faces are too few for a model of {rank} independent columns "
                         f"({len(design.terms)} terms): it needs at least {rank + 1} faces")
    TSS = float(np.trace(K))
    terms = []
    for j, (red, full) in enumerate(term_models(design, ss_type)):
        Qr, Qf = _basis(X[:, red]), _basis(X[:, full])
        df = Qf.shape[1] - Qr.shape[1]
        if df < 1:
            raise StatsError(f"term {design.terms[j]!r} adds nothing to the model (its columns "
                             "are collinear with the other terms')")
        terms.append((Qr, Qf, df))
    P = permutations(k, iterations, seed)
    run = _permuted_projected if method == "projected" else _permuted_gather
    SSp, RSSp = run(K, Qw, terms, P, block_bytes)
    dfs = np.array([df for _, _, df in terms], np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        Fp = (SSp / dfs[:, None]) / (RSSp / dfe)
    RSS = float(RSSp[0, 0])
    rows = []
    for j, term in enumerate(design.terms):
        F = Fp[j]
        f0 = F[0]
        p = float(np.count_nonzero(F >= f0 - P_TOLERANCE * abs(f0)) / (iterations + 1))
        SS = float(SSp[j, 0])
        rows.append({"term": term, "df": int(dfs[j]), "SS": SS,
                     "MS": SS / dfs[j], "R2": SS / TSS if TSS > 0 else 0.0, "F": float(f0),
                     "Z": effect_size(F), "p": p})
    return {"n": k, "terms": rows, "residual": {"df": int(dfe), "SS": RSS},
            "total": {"df": k - 1, "SS": TSS}, "F_perm": Fp}


def _permuted_gather(K, Qw, terms, P, block_bytes):
    """SS* and RSS* (t, b) of every term under the permutations P (b, k), directly: per term
    and permutation one gather of the upper triangle of K_j[p][:, p], K_j = R_r K R_r, weighted
    by D_j and by R (the module's docstring). O(k²) per term and permutation."""
    k = len(K)
    iu = np.triu_indices(k)
    mult = np.where(iu[0] == iu[1], 1.0, 2.0)
    Rw = (np.eye(k) - Qw @ Qw.T)[iu] * mult
    Ks, Ws = [], []
    for Qr, Qf, _ in terms:
        Rr = np.eye(k) - Qr @ Qr.T
        Kj = Rr @ K @ Rr
        Ks.append(((Kj + Kj.T) / 2).ravel())
        Ws.append(np.stack([(Qf @ Qf.T - Qr @ Qr.T)[iu] * mult, Rw], axis=1))
    b = len(P)
    SSp, RSSp = np.empty((len(terms), b)), np.empty((len(terms), b))
    step = max(1, block_bytes // (8 * len(iu[0])))
    for a in range(0, b, step):
        p = P[a:a + step]
        p = p.astype(np.int64)
        idx = p[:, iu[0]] * k + p[:, iu[1]]  # (c, m): K[p][:, p]'s upper triangle
        for j in range(len(terms)):
            v = np.take(Ks[j], idx) @ Ws[j]
            SSp[j, a:a + step], RSSp[j, a:a + step] = v[:, 0], v[:, 1]
    return SSp, RSSp


def _dots(A, B):
    """Σ A ∘ B over all axes but the first: (c,) of two (c, …) arrays (B may lack the first)."""
    B = np.broadcast_to(B, A.shape)
    return np.einsum("ci,ci->c", A.reshape(len(A), -1), np.ascontiguousarray(B).reshape(len(A), -1))


def _permuted_projected(K, Qw, terms, P, block_bytes):
    """SS* and RSS* (t, b) as _permuted_gather gives them, through the whole model's column
    space (rank r): per permutation one (r × k)·(k × k) product shared by all the terms, and
    r × r algebra per term, instead of a k × k gather per term.

    With Q (k, r) an orthonormal basis of the whole design, R = I − Q Qᵀ, and for term j G_j
    an orthonormal basis of the whole model's columns beyond the reduced model's (so that
    E_j = R_r Y = R Y + G_j G_jᵀ Y), T_j = Qᵀ G_j, H_j = T_j T_jᵀ, Ŝ_j = T_j G_jᵀ K G_j T_jᵀ,
    V_j = Qᵀ (the term's own orthonormal directions, D_j = Q V_j V_jᵀ Qᵀ): per permutation
    Qp = Pᵀ Q, Ω = Qpᵀ (R K R) Qp, Π = Qpᵀ Q, Ψ = Qpᵀ R K Q, and
    Γ_j = Qᵀ P K_j Pᵀ Q = Ω + Π H_j Ψᵀ + Ψ H_j Πᵀ + Π Ŝ_j Πᵀ (r × r), so that
    SS*_j = tr(V_jᵀ Γ_j V_j) and RSS*_j = tr(K_j) − tr(Γ_j), with
    tr Γ_j = tr Ω + 2⟨ΠᵀΨ, H_j⟩ + ⟨ΠᵀΠ, Ŝ_j⟩.
    """
    k, r = Qw.shape
    R = np.eye(k) - Qw @ Qw.T
    Kw = R @ K @ R
    Kw = (Kw + Kw.T) / 2
    N = R @ K @ Qw  # (k, r)
    Hs, Shs, Vs, trK = [], [], [], []
    for Qr, Qf, _ in terms:
        G = _basis(Qw - Qr @ (Qr.T @ Qw))  # the whole model beyond the reduced one
        Dj = _basis(Qf - Qr @ (Qr.T @ Qf))  # the term's own directions
        T = Qw.T @ G
        Hs.append((T @ T.T).ravel())
        Shs.append((T @ (G.T @ K @ G) @ T.T).ravel())
        Vs.append(Qw.T @ Dj)
        trK.append(float(np.trace(K) - np.sum((Qr.T @ K) * Qr.T)))
    Hs, Shs = np.array(Hs), np.array(Shs)  # (t, r²)
    U = np.concatenate(Vs, axis=1)  # (r, Σdf)
    edges = np.r_[0, np.cumsum([V.shape[1] for V in Vs])]
    trK = np.array(trK)
    b = len(P)
    SSp, RSSp = np.empty((len(terms), b)), np.empty((len(terms), b))
    per_perm = 8 * (3 * k * r + 6 * r * r + 3 * U.shape[1] * r)
    step = max(1, min(b, block_bytes // per_perm))
    for a in range(0, b, step):
        p = P[a:a + step]
        c = len(p)
        inv = np.argsort(p, axis=1)
        QpT = np.ascontiguousarray(Qw.T[:, inv].transpose(1, 0, 2))  # (c, r, k): (Pᵀ Q)ᵀ
        flat = QpT.reshape(c * r, k)
        # products as 2-D BLAS calls where they can be (numpy's broadcast matmul is slow here)
        KQ = (flat @ Kw).reshape(c, r, k)  # (Pᵀ Q)ᵀ R K R
        Om = np.einsum("crk,csk->crs", KQ, QpT)  # (c, r, r); faster than the batched matmul
        Pi = (flat @ Qw).reshape(c, r, r)
        Psi = (flat @ N).reshape(c, r, r)
        PiT = np.ascontiguousarray(Pi.transpose(0, 2, 1))
        Phi1 = np.matmul(PiT, Psi).reshape(c, r * r)  # Πᵀ Ψ
        Phi2 = np.matmul(PiT, Pi).reshape(c, r * r)  # Πᵀ Π
        trG = np.einsum("cii->c", Om)[:, None] + 2 * Phi1 @ Hs.T + Phi2 @ Shs.T  # (c, t)
        RSSp[:, a:a + c] = (trK[None] - trG).T
        UO = np.einsum("rd,crs->cds", U, Om)  # (c, Σdf, r): Uᵀ Ω, Uᵀ Π, Uᵀ Ψ
        UP = np.einsum("rd,crs->cds", U, Pi)
        UPs = np.einsum("rd,crs->cds", U, Psi)
        for j in range(len(terms)):
            e0, e1 = edges[j], edges[j + 1]
            VP = np.ascontiguousarray(UP[:, e0:e1])  # (c, df, r)
            H, Sh = Hs[j].reshape(r, r), Shs[j].reshape(r, r)
            VPH = (VP.reshape(-1, r) @ H).reshape(VP.shape)
            VPS = (VP.reshape(-1, r) @ Sh).reshape(VP.shape)
            vov = np.einsum("cdr,rd->c", UO[:, e0:e1], U[:, e0:e1])
            SSp[j, a:a + c] = vov + 2 * _dots(VPH, UPs[:, e0:e1]) + _dots(VPS, VP)
    return SSp, RSSp


# -------------------------------------------------------------------------------- effects

def effect_vectors(design, B):
    """The effects to look at: [(file label, term, column name, effect (d,))]: per term, each
    of its columns' coefficient in the whole model's least-squares fit (B (c, d), sweep's): a
    numeric term's change per unit, a categorical level's difference from the reference level
    (treatment coding). The label is the term as the formula writes it, or for a term of
    several columns TERM_LEVEL; characters other than letters, digits and . _ : + - become _
    (and a label already taken gets _2, _3, …)."""
    import re

    out, seen = [], set()
    for term, cols in zip(design.terms, design.columns):
        for c in cols:
            label = term if len(cols) == 1 else f"{term}_{_level(design.column_names[c])}"
            label = re.sub(r"[^A-Za-z0-9._:+-]+", "_", label)
            base, i = label, 1
            while label in seen:
                i += 1
                label = f"{base}_{i}"
            seen.add(label)
            out.append((label, term, design.column_names[c], B[c]))
    return out


def _level(column):
    """'b' of 'group[T.b]', 'b_x' of 'group[T.b]:sex[T.x]', else the column name."""
    import re

    found = re.findall(r"\[(?:T\.)?([^\]]*)\]", column)
    return "_".join(found) if found else column


def table_text(result, formula, ss_type, iterations):
    """The ANOVA table as text (what `facecli stats` prints)."""
    head = f"{'term':<24} {'df':>4} {'SS':>12} {'MS':>12} {'R2':>7} {'F':>9} {'Z':>7} {'p':>7}"
    lines = [f"Procrustes ANOVA, type {ss_type} sums of squares, {iterations} permutations "
             f"(RRPP), n = {result['n']}: {formula}", head]
    for r in result["terms"]:
        z = "" if r["Z"] is None else f"{r['Z']:.2f}"
        lines.append(f"{r['term'][:24]:<24} {r['df']:>4} {r['SS']:>12.5g} {r['MS']:>12.5g} "
                     f"{r['R2']:>7.4f} {r['F']:>9.4g} {z:>7} {r['p']:>7.4f}")
    res, tot = result["residual"], result["total"]
    lines.append(f"{'Residuals':<24} {res['df']:>4} {res['SS']:>12.5g} "
                 f"{res['SS'] / res['df']:>12.5g} {res['SS'] / tot['SS']:>7.4f}")
    lines.append(f"{'Total':<24} {tot['df']:>4} {tot['SS']:>12.5g}")
    return "\n".join(lines)
