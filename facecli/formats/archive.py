"""NPZ archives of facecli (aligned stacks, models): typed, versioned, never pickled."""

import io
import zipfile
from pathlib import Path

import numpy as np

from facecli.errors import InputError
from facecli.formats.atomic import atomic_path

FORMAT_VERSION = 1


class RowStream:
    """An array too large to hold, given as consecutive runs of rows: shape, dtype, and
    `runs()` yielding arrays (r, *shape[1:]) whose rows add up to shape[0]. write_npz writes it
    run by run; `array()` assembles it (small cases only)."""

    def __init__(self, shape, dtype, runs):
        self.shape, self.dtype, self._runs = tuple(shape), np.dtype(dtype), runs

    ndim = property(lambda self: len(self.shape))

    def runs(self):
        return self._runs()

    def array(self):
        return np.concatenate(list(self.runs())) if self.shape[0] else \
            np.zeros(self.shape, self.dtype)


def _streamed(value):
    """Whether write_npz writes `value` run by run (it is not held in memory whole)."""
    return isinstance(value, (RowStream, NpzMember, np.memmap))


def _memmap_runs(arr):
    """Row runs of a memmap, each one's pages dropped from memory after it is copied."""
    from facecli.outofcore import block_bytes, release

    budget = block_bytes()
    row = max(int(np.prod(arr.shape[1:], dtype=np.int64)) * arr.dtype.itemsize, 1)
    step = max(1, budget // row)
    for i in range(0, max(len(arr), 1) if arr.ndim else 1, step):
        run = np.array(arr[i:i + step]) if arr.ndim else np.array(arr)
        release(arr)
        yield run


def _write_member(zf, key, value, compresslevel):
    info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
    info.compress_type = zipfile.ZIP_DEFLATED
    if not _streamed(value):
        buf = io.BytesIO()
        np.lib.format.write_array(buf, np.asanyarray(value), allow_pickle=False)
        zf.writestr(info, buf.getvalue(), compress_type=zipfile.ZIP_DEFLATED,
                    compresslevel=compresslevel)
        return
    if value.dtype == object:
        raise TypeError(f"{key}: object arrays cannot be stored without pickle")
    shape, dtype = tuple(value.shape), np.dtype(value.dtype)
    runs = value.runs() if not isinstance(value, np.memmap) else _memmap_runs(value)
    header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
              "shape": shape}
    head = io.BytesIO()
    try:  # the version np.save picks: 1.0 unless the header needs more room
        np.lib.format.write_array_header_1_0(head, header)
    except ValueError:
        head = io.BytesIO()
        np.lib.format.write_array_header_2_0(head, header)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    info.file_size = len(head.getvalue()) + nbytes  # decides zip64 before the data is seen
    info._compresslevel = compresslevel
    written = 0
    # a member of the zip that is being written at the atomic tmp path
    with zf.open(info, mode="w") as f:
        f.write(head.getvalue())
        for run in runs:
            run = np.ascontiguousarray(run, dtype)
            f.write(run.data if run.size else b"")
            written += run.nbytes
    if written != nbytes:
        raise ValueError(f"{key}: {written} bytes streamed for a {shape} {dtype} array")


def write_npz(path, arrays, compresslevel=1):
    """Write `arrays` (dict name -> array) as an NPZ archive np.load reads, atomically.

    Unlike np.savez_compressed the bytes are reproducible (fixed member timestamps), so the
    same arrays always give the same file. Object arrays are refused (no pickle). A RowStream,
    an NpzMember or an np.memmap value is written run by run of rows, never held whole.
    """
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", allowZip64=True) as zf:
        for key, value in arrays.items():
            _write_member(zf, key, value, compresslevel)


def save_npz(path, kind, arrays):
    """Write a facecli archive: `arrays` plus `kind` and `format_version` keys (see write_npz)."""
    for k, v in arrays.items():
        if not _streamed(v) and np.asarray(v).dtype == object:
            raise TypeError(f"{k}: object arrays cannot be stored without pickle")
    write_npz(path, {"kind": np.array(kind), "format_version": np.array(FORMAT_VERSION), **arrays})


class NpzMember:
    """One array of an NPZ archive, read run by run of rows (never whole unless asked).

    shape, dtype and ndim as the array's; runs(rows) yields consecutive (r, *shape[1:]) arrays;
    array() the whole array. A float array with NaN or infinite values raises InputError (naming
    the file and key) when the run holding them is read.
    """

    def __init__(self, path, key):
        self.path, self.key = Path(path), key
        with zipfile.ZipFile(self.path) as zf, zf.open(f"{key}.npy") as f:
            self._header(f)

    def _header(self, f):
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
            np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(f)
        if dtype.hasobject:
            raise ValueError("object arrays are not read (no pickle)")
        self.shape, self.fortran, self.dtype = tuple(shape), fortran, dtype
        return f

    ndim = property(lambda self: len(self.shape))

    def runs(self, rows=None):
        """Consecutive runs of `rows` rows (default: as many as fit in
        facecli.outofcore.block_bytes())."""
        from facecli.outofcore import block_bytes

        if self.fortran or self.ndim == 0:
            yield self.array()
            return
        row = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize
        rows = rows or max(1, block_bytes() // max(row, 1))
        with zipfile.ZipFile(self.path) as zf, zf.open(f"{self.key}.npy") as f:
            self._header(f)
            for i in range(0, self.shape[0], rows):
                r = min(rows, self.shape[0] - i)
                data = f.read(r * row)
                if len(data) != r * row:
                    raise InputError(f"{self.path}: '{self.key}' is truncated")
                run = np.frombuffer(data, self.dtype).reshape(r, *self.shape[1:])
                self._check(run)
                yield run

    def array(self):
        with np.load(self.path, allow_pickle=False) as z:
            a = z[self.key]
        self._check(a)
        return a

    def _check(self, a):
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise InputError(f"{self.path}: not a valid archive: '{self.key}' has NaN or "
                             "infinite values")


def load_npz(path, kind, required=(), lazy=()):
    """Read an archive written by save_npz; check its kind, version and required keys.

    Returns a dict name -> array; the keys named in `lazy` are NpzMember handles instead (read
    run by run; their values are checked as they are read). Raises InputError naming the
    file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: (NpzMember(path, k) if k in lazy else z[k]) for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise InputError(f"{path}: not a readable NPZ archive ({e})") from None
    except Exception as e:  # noqa: BLE001 - zipfile raises its own error types
        raise InputError(f"{path}: not a readable NPZ archive ({type(e).__name__})") from None
    got = data.get("kind")
    got = str(got) if isinstance(got, np.ndarray) and got.ndim == 0 and got.dtype.kind == "U" \
        else ""
    if got != kind:
        raise InputError(f"{path}: is {'a ' + repr(got) if got else 'not a facecli'} archive, "
                         f"want {kind!r}")
    version = data.get("format_version")
    version = int(version) if isinstance(version, np.ndarray) and version.ndim == 0 \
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
    if a.dtype.kind == "f" and not isinstance(a, NpzMember) and not np.isfinite(a).all():
        return f"'{key}' has NaN or infinite values"  # an NpzMember checks as it is read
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
    res, length = data.get("shape_residual_variance"), data.get("shape_residual_length")
    if (res is None) != (length is None):
        return "'shape_residual_variance' and 'shape_residual_length' come together"
    if res is not None:
        points = dims["shape"] // 3 if "shape" in dims else None
        if res.ndim != 1 or (points is not None and len(res) != points) \
                or not np.isfinite(res).all() or (res < 0).any():
            return (f"'shape_residual_variance' has shape {res.shape}, want ({points},) finite "
                    "non-negative numbers")
        if length.ndim != 0 or not np.isfinite(length) or float(length) < 0:
            return "'shape_residual_length' must be one non-negative number"
    tri, bary = data.get("landmark_triangle"), data.get("landmark_barycentric")
    if (tri is None) != (bary is None):
        return "'landmark_triangle' and 'landmark_barycentric' come together"
    if tri is not None:
        faces = data.get("faces")
        m = len(faces) if faces is not None and faces.ndim == 2 else None
        if tri.shape != (9,) or tri.dtype.kind not in "iu" or (tri < 0).any() \
                or (m is not None and (tri >= m).any()):
            return f"'landmark_triangle' must be 9 indices of the model's {m} triangles"
        if bary.shape != (9, 3) or not np.isfinite(bary).all():
            return f"'landmark_barycentric' has shape {bary.shape}, want (9, 3) finite numbers"
    return None


CHECKS = {"aligned": _check_aligned, "model": _check_model}
