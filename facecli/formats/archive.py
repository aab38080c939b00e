"""NPZ archives of facecli (aligned stacks, models): typed, versioned, never pickled."""

import io
import zipfile
from pathlib import Path

import numpy as np

from facecli.errors import InputError
from facecli.formats.atomic import atomic_path

FORMAT_VERSION = 1


def write_npz(path, arrays, compresslevel=1):
    """Write `arrays` (dict name -> array) as an NPZ archive np.load reads, atomically.

    Unlike np.savez_compressed the bytes are reproducible (fixed member timestamps), so the
    same arrays always give the same file. Object arrays are refused (no pickle).
    """
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w") as zf:
        for key, value in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            zf.writestr(info, buf.getvalue(), compress_type=zipfile.ZIP_DEFLATED,
                        compresslevel=compresslevel)


def save_npz(path, kind, arrays):
    """Write a facecli archive: `arrays` plus `kind` and `format_version` keys (see write_npz)."""
    for k, v in arrays.items():
        if np.asarray(v).dtype == object:
            raise TypeError(f"{k}: object arrays cannot be stored without pickle")
    write_npz(path, {"kind": np.array(kind), "format_version": np.array(FORMAT_VERSION), **arrays})


def load_npz(path, kind, required=()):
    """Read an archive written by save_npz; check its kind, version and required keys.

    Returns a dict name -> array. Raises InputError naming the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise InputError(f"{path}: not a readable NPZ archive ({e})") from None
    except Exception as e:  # noqa: BLE001 - zipfile raises its own error types
        raise InputError(f"{path}: not a readable NPZ archive ({type(e).__name__})") from None
    got = data.get("kind")
    got = str(got) if got is not None and got.ndim == 0 and got.dtype.kind == "U" else ""
    if got != kind:
        raise InputError(f"{path}: is {'a ' + repr(got) if got else 'not a facecli'} archive, "
                         f"want {kind!r}")
    version = data.get("format_version")
    version = int(version) if version is not None and version.ndim == 0 \
        and version.dtype.kind in "iu" else None
    if version != FORMAT_VERSION:
        raise InputError(f"{path}: format version {version if version is not None else 'missing'}"
                         f", this facecli reads {FORMAT_VERSION}")
    missing = [k for k in required if k not in data]
    if missing:
        raise InputError(f"{path}: missing key {missing[0]!r}")
    problem = CHECKS.get(kind, lambda d: None)(data)
    if problem:
        raise InputError(f"{path}: not a valid {kind} archive: {problem}")
    return data


# ------------------------------------------------------------------------- structure checks
# Each returns a phrase naming the first inconsistency among the keys present, or None; keys
# that are absent are not required here (load_npz's `required` says which are).

def _shape(data, key):
    return data[key].shape if key in data else None


def _check_common(data, n=None):
    """faces (m, 3) integer indices < n, uv (n, 2), names (k,) str; returns (problem, n, k)."""
    if "uv" in data:
        uv = data["uv"]
        if uv.ndim != 2 or uv.shape[1] != 2:
            return f"'uv' has shape {uv.shape}, want (n, 2)", n, None
        if n is not None and len(uv) != n:
            return f"'uv' has {len(uv)} rows for {n} points", n, None
        n = len(uv) if n is None else n
    if "faces" in data:
        F = data["faces"]
        if F.ndim != 2 or F.shape[1] != 3 or F.dtype.kind not in "iu":
            return f"'faces' has shape {F.shape} ({F.dtype}), want (m, 3) integers", n, None
        if F.size and (F.min() < 0 or (n is not None and F.max() >= n)):
            return f"'faces' index out of range 0..{n - 1 if n else '?'}", n, None
    k = None
    if "names" in data:
        names = data["names"]
        if names.ndim != 1 or names.dtype.kind not in "US":
            return f"'names' has shape {names.shape} ({names.dtype}), want (k,) strings", n, None
        k = len(names)
    return None, n, k


def _check_matrix(data, key, rows=None, cols=None):
    """None, or what is wrong with 2-D float array data[key] against rows/cols."""
    a = data[key]
    if a.ndim != 2 or a.dtype.kind not in "fiub":
        return f"'{key}' has shape {a.shape} ({a.dtype}), want a 2-D numeric array"
    if rows is not None and a.shape[0] != rows:
        return f"'{key}' has {a.shape[0]} rows, want {rows}"
    if cols is not None and a.shape[1] != cols:
        return f"'{key}' has {a.shape[1]} columns, want {cols}"
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        return f"'{key}' has NaN or infinite values"
    return None


def _check_aligned(data):
    shapes = _shape(data, "shapes")
    n = shapes[1] // 3 if shapes is not None and len(shapes) == 2 else None
    problem, n, k = _check_common(data, n)
    if problem:
        return problem
    if "shapes" in data:
        if len(shapes) != 2 or shapes[1] % 3:
            return f"'shapes' has shape {shapes}, want (k, 3n)"
        problem = _check_matrix(data, "shapes", rows=k)
        if problem:
            return problem
        k = shapes[0]
    if "valid" in data and (problem := _check_matrix(data, "valid", rows=k, cols=n)):
        return problem
    if "textures" in data:
        mask = data.get("texture_mask")
        q = int(mask.sum()) if mask is not None and mask.ndim == 2 else None
        if mask is not None and q is None:
            return f"'texture_mask' has shape {mask.shape}, want (H, W)"
        if problem := _check_matrix(data, "textures", rows=k, cols=None if q is None else 3 * q):
            return problem
        if "texture_valid" in data and (problem := _check_matrix(
                data, "texture_valid", rows=k, cols=data["textures"].shape[1] // 3)):
            return problem
    return None


def _check_model(data):
    mean = _shape(data, "shape_mean")
    n = mean[0] // 3 if mean is not None and len(mean) == 1 else None
    problem, n, k = _check_common(data, n)
    if problem:
        return problem
    dims = {}
    for part in ("shape", "texture"):
        key = f"{part}_mean"
        if key not in data:
            continue
        m = data[key]
        if m.ndim != 1 or m.size % 3 or not np.isfinite(m).all():
            return f"'{key}' has shape {m.shape}, want (3n,) finite numbers"
        dims[part] = len(m)
    if "texture_mask" in data and "texture" in dims:
        mask = data["texture_mask"]
        if mask.ndim != 2 or 3 * int(mask.sum()) != dims["texture"]:
            return (f"'texture_mask' ({mask.shape}, {int(mask.sum()) if mask.ndim == 2 else '?'} "
                    f"texels) does not fit 'texture_mean' ({dims['texture']} values)")
    modes = {}
    for part in ("shape", "texture", "combined"):
        var = data.get(f"{part}_variance")
        if var is None:
            continue
        if var.ndim != 1 or not np.isfinite(var).all() or (var < 0).any():
            return f"'{part}_variance' must be (m,) finite non-negative numbers"
        modes[part] = len(var)
        basis = f"{part}_basis"
        if basis not in data:
            return f"'{part}_variance' without '{basis}'"
        rows = dims.get(part)
        if part == "combined":
            rows = modes.get("shape", 0) + modes.get("texture", 0) if "texture" in modes else None
        if problem := _check_matrix(data, basis, rows=rows, cols=len(var)):
            return problem
        params = f"{part}_params"
        if params in data and (problem := _check_matrix(data, params, rows=k, cols=len(var))):
            return problem
    if "combined" in modes:
        w = data.get("shape_weight")
        if w is None or w.ndim != 0 or not np.isfinite(w) or float(w) <= 0:
            return "'shape_weight' must be one positive number"
    return None


CHECKS = {"aligned": _check_aligned, "model": _check_model}
