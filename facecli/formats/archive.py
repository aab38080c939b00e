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
    got = str(data.get("kind", ""))
    if got != kind:
        raise InputError(f"{path}: is {'a ' + repr(got) if got else 'not a facecli'} archive, "
                         f"want {kind!r}")
    version = int(data.get("format_version", -1))
    if version != FORMAT_VERSION:
        raise InputError(f"{path}: format version {version}, this facecli reads {FORMAT_VERSION}")
    missing = [k for k in required if k not in data]
    if missing:
        raise InputError(f"{path}: missing key {missing[0]!r}")
    return data
