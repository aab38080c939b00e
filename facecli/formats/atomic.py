"""Atomic output: write to a temporary name in the target folder, then rename into place.

Every file facecli writes goes through `atomic_path` (directly or through write_bytes,
write_text, formats.mesh.write_ply, formats.images.write_image, formats.archive.write_npz). A
reader never sees a half-written file, and an interrupted writer leaves no temporary file (the
`stage` decorator of facecli.cli turns SIGTERM/SIGHUP into an exception, so the cleanup runs).

Commands that write several files (clean: PLY + texture; texwarp: EXR + PNG; prune: PLY + JSON +
texture; pca: NPZ + CSV; synth: several faces) run inside `all_or_nothing()`: if the command
fails or is interrupted after some of its files were renamed into place, those are removed
again, so a failed command leaves none of its outputs behind.

Inside `keep_identical()` (prune), a file whose new bytes equal the existing file's is left as
it was, mtime and all, so that make does not rebuild what depends on it (docs/makefile.md).

An output is dated no earlier than the newest input its command recorded
(provenance.note_inputs): a scan dated in the future gives outputs dated alike, which make then
takes as up to date, instead of rebuilding them on every run.
"""

import contextlib
import errno
import filecmp
import os
import tempfile
import time
from pathlib import Path

from facecli.provenance import newest_input

_transactions = []  # stack of lists: the final paths written inside each all_or_nothing()
_live = set()  # temporary files being written right now
_keep = []  # non-empty inside keep_identical()


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside `path`; on success rename it to `path`, on failure delete it.

    The temporary name (`.STEM.XXXX.tmpSUFFIX`) keeps the suffix, so writers that look at the
    extension work. Inside keep_identical(), an existing `path` with the same bytes is kept and
    the temporary file removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}",
                                   dir=path.parent)
        _live.add(tmp)
        os.close(fd)
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        if _transactions:
            _transactions[-1].append(path)  # before the rename: a kill in between still undoes it
        if _keep and path.is_file() and filecmp.cmp(tmp, path, shallow=False):
            os.unlink(tmp)
        else:
            os.replace(tmp, path)
            if newest_input() > time.time_ns():
                os.utime(path, ns=(newest_input(), newest_input()))
    except OSError as e:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        if e.errno in WRITE_ERRNOS:  # the output's problem: name it, in one line
            from facecli.errors import OutputError

            raise OutputError(f"{path}: {os.strerror(e.errno)}") from None
        raise
    except BaseException:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise
    finally:
        _live.discard(tmp)


# errors that only writing gives: an OSError with one of these, while an output is written, is
# that output's (the writer's own message may lack the file, or name the temporary one and run
# over several lines, as h5py's does)
WRITE_ERRNOS = frozenset(getattr(errno, n) for n in ("ENOSPC", "EDQUOT", "EFBIG", "EROFS")
                         if hasattr(errno, n))


def write_probe(folder, nbytes):
    """Write `nbytes` to a temporary file in `folder`, flushed to disk, and remove it: the
    system's reason (OSError.strerror) when that fails, else None. For writers whose library
    reports a failed write without its errno (OpenImageIO): a full disk fails here too and
    says so ("No space left on device")."""
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=".probe.", suffix=".tmp", dir=folder)
        _live.add(tmp)
        with os.fdopen(fd, "wb") as f:
            f.write(b"\0" * max(int(nbytes), 1))
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        return e.strerror or str(e)
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            _live.discard(tmp)
    return None


def abandon():
    """Remove every temporary file being written and every file written inside the open
    all_or_nothing() groups: for a process about to end at once (os._exit) on a signal that
    arrived where raising is not safe (inside an import of a compiled module)."""
    for p in list(_live):
        with contextlib.suppress(OSError):
            os.unlink(p)
    for written in _transactions:
        for p in written:
            with contextlib.suppress(OSError):
                os.unlink(p)


@contextlib.contextmanager
def all_or_nothing():
    """Group the atomic writes of one command: if the block raises (any exception, including
    KeyboardInterrupt), the files it had already renamed into place are removed.

    Yields the list of paths written so far. A nested group that fails removes its own files;
    one that succeeds hands them to the enclosing group.
    """
    written = []
    _transactions.append(written)
    try:
        yield written
        if len(_transactions) > 1:  # a nested group that succeeded: its files join the outer one
            _transactions[-2].extend(written)
    except BaseException:
        for p in reversed(written):
            with contextlib.suppress(OSError):
                os.unlink(p)
        raise
    finally:
        for i in range(len(_transactions) - 1, -1, -1):  # by identity: equal lists are not it
            if _transactions[i] is written:
                del _transactions[i]
                break


@contextlib.contextmanager
def keep_identical():
    """Within the block, atomic writes leave an existing file untouched (same mtime) when the
    new bytes are identical to it."""
    _keep.append(True)
    try:
        yield
    finally:
        _keep.pop()


def write_bytes(path, data):
    """Write `data` (bytes) to `path` atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(data)


def write_text(path, text):
    """Write `text` (str, UTF-8) to `path` atomically."""
    write_bytes(path, text.encode("utf-8"))


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask
