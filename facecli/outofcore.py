"""Scratch storage for the steps over all scans (align, pca): matrices too large to hold, kept
on disk and read a block at a time, so memory does not grow with the number of scans.

Every scratch file is created in the temporary folder (TMPDIR) and unlinked at once: it lives
as long as its open descriptor, so nothing is left behind, even when the process is killed.
Reads and writes go through os.pread/os.pwrite (the page cache, not the process's memory).

- RowStore (k, *row): one row per scan (raw shapes, textures): write_rows(i, rows),
  rows(i0, i1), numbered_runs() yielding (i0, rows).
- ColumnStore (k, d): a data matrix kept as column blocks (k, db), each contiguous on disk,
  for the Gram-matrix PCA and its EM imputation, which sweep the columns: write_rows(i0, rows)
  fills it, block(b) and write_block(b, block) sweep it (ArrayColumns: the same over an array).
  (An archive's row sources, formats.archive.RowStream and NpzMember, give runs() of row
  arrays and array(), the whole.)
- disk_array: an np.memmap of an unlinked scratch file (a model basis (d, m) written block by
  block); facecli.formats.archive streams it into an NPZ without paging it all in.
- Lazy: a sequence whose items a function reads on demand (one scan's file at a time).
"""

import mmap
import os
import tempfile
import weakref
from collections.abc import Sequence

import numpy as np


def block_bytes():
    """Bytes of one block or run a sweep holds in memory (as float64): the knob that bounds
    peak memory; FACECLI_BLOCK_MB sets it (default 32)."""
    try:
        mb = float(os.environ.get("FACECLI_BLOCK_MB", "32"))
    except ValueError:
        mb = 32.0
    return max(int(mb * 2 ** 20), 1024)


def _scratch_fd():
    fd, path = tempfile.mkstemp(prefix="facecli-scratch-")
    os.unlink(path)
    return fd


def _pread(fd, n, offset):
    """Exactly n bytes at offset (pread may return fewer at a time)."""
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        r = os.preadv(fd, [view[got:]], offset + got)
        if r <= 0:
            raise OSError(f"scratch file ended after {got} of {n} bytes")
        got += r
    return buf


def _pwrite(fd, data, offset):
    view, done = memoryview(data).cast("B"), 0
    while done < len(view):
        done += os.pwrite(fd, view[done:], offset + done)


class _Scratch:
    def __init__(self):
        self.fd = _scratch_fd()
        self._close = weakref.finalize(self, os.close, self.fd)

    def close(self):
        self._close()


class RowStore(_Scratch):
    """k rows of shape `row` and dtype `dtype` on disk; rows written one at a time or in runs."""

    def __init__(self, k, row, dtype):
        super().__init__()
        self.k, self.row, self.dtype = int(k), tuple(row), np.dtype(dtype)
        self.row_bytes = int(np.prod(self.row, dtype=np.int64)) * self.dtype.itemsize
        os.ftruncate(self.fd, self.k * self.row_bytes)

    @property
    def shape(self):
        return (self.k, *self.row)

    def write_rows(self, i, rows):
        """Rows i, i+1, … from `rows` (r, *row) (or one row (*row,))."""
        rows = np.ascontiguousarray(rows, self.dtype).reshape(-1, *self.row)
        _pwrite(self.fd, rows, i * self.row_bytes)

    def rows(self, i0, i1):
        """Rows i0…i1−1 as a new array (i1 − i0, *row)."""
        i1 = min(i1, self.k)
        buf = _pread(self.fd, (i1 - i0) * self.row_bytes, i0 * self.row_bytes)
        return np.frombuffer(buf, self.dtype).reshape(i1 - i0, *self.row)

    def chunk_rows(self, budget=None):
        """Rows per run so that a run of them, as float64, fits in `budget` bytes."""
        per = max(self.row_bytes // self.dtype.itemsize * 8, 1)
        return max(1, (budget or block_bytes()) // per)

    def numbered_runs(self, budget=None):
        """(i0, rows) for consecutive runs of rows, in order."""
        step = self.chunk_rows(budget)
        for i0 in range(0, self.k, step):
            yield i0, self.rows(i0, i0 + step)


class ColumnStore(_Scratch):
    """A (k, d) matrix stored as column blocks: block b holds columns starts[b]…starts[b+1]−1
    of every row, contiguous (k, db) on disk. Filled by rows (write_rows), swept by blocks."""

    def __init__(self, k, d, dtype, block_cols=None):
        super().__init__()
        self.k, self.d, self.dtype = int(k), int(d), np.dtype(dtype)
        if block_cols is None:
            block_cols = max(1, block_bytes() // (8 * max(self.k, 1)))
        self.starts = np.r_[np.arange(0, self.d, block_cols), self.d].astype(np.int64)
        self.offsets = self.starts * self.k * self.dtype.itemsize
        os.ftruncate(self.fd, self.k * self.d * self.dtype.itemsize)

    @property
    def shape(self):
        return (self.k, self.d)

    @property
    def n_blocks(self):
        return len(self.starts) - 1

    def columns(self, b):
        return slice(int(self.starts[b]), int(self.starts[b + 1]))

    def write_rows(self, i0, rows):
        """Rows i0… (r, d) of the matrix, written into every block."""
        rows = np.asarray(rows)
        size = self.dtype.itemsize
        for b in range(self.n_blocks):
            cols = self.columns(b)
            width = cols.stop - cols.start
            part = np.ascontiguousarray(rows[:, cols], self.dtype)
            _pwrite(self.fd, part, int(self.offsets[b]) + i0 * width * size)

    def block(self, b):
        """Block b as a new (k, db) array of the store's dtype."""
        cols = self.columns(b)
        n = self.k * (cols.stop - cols.start)
        buf = _pread(self.fd, n * self.dtype.itemsize, int(self.offsets[b]))
        return np.frombuffer(buf, self.dtype).reshape(self.k, -1)

    def write_block(self, b, block):
        _pwrite(self.fd, np.ascontiguousarray(block, self.dtype), int(self.offsets[b]))


class ArrayColumns:
    """The ColumnStore interface over an in-memory (k, d) array (small problems, tests)."""

    def __init__(self, array, block_cols=None):
        self.array = array
        self.k, self.d = array.shape
        self.dtype = array.dtype
        if block_cols is None:
            block_cols = max(1, block_bytes() // (8 * max(self.k, 1)))
        self.starts = np.r_[np.arange(0, self.d, block_cols), self.d].astype(np.int64)

    shape = property(lambda self: (self.k, self.d))
    n_blocks = ColumnStore.n_blocks
    columns = ColumnStore.columns

    def block(self, b):
        return np.array(self.array[:, self.columns(b)])

    def write_block(self, b, block):
        self.array[:, self.columns(b)] = block


def disk_array(shape, dtype=np.float64):
    """A zero-filled np.memmap of `shape` on an unlinked scratch file, and the file's
    descriptor for block writes (os.pwrite at row offsets); the file goes with the array."""
    fd = _scratch_fd()
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    os.ftruncate(fd, max(nbytes, 1))
    with os.fdopen(os.dup(fd), "r+b") as f:
        arr = np.memmap(f, dtype=dtype, mode="r+", shape=tuple(shape))
    weakref.finalize(arr, os.close, fd)
    return arr, fd


def write_rows(fd, arr, i0, rows):
    """Write rows i0… of the disk_array `arr` through its descriptor (no pages mapped in)."""
    row_bytes = int(np.prod(arr.shape[1:], dtype=np.int64)) * arr.dtype.itemsize
    _pwrite(fd, np.ascontiguousarray(rows, arr.dtype), i0 * row_bytes)


def release(arr):
    """Drop the pages of a memmap from this process's memory (they stay in the page cache)."""
    m = getattr(arr, "_mmap", None)
    if m is not None:
        try:
            m.madvise(mmap.MADV_DONTNEED)
        except (OSError, ValueError, AttributeError):
            pass


class Lazy(Sequence):
    """A sequence of k items read on demand by `read(i)` (e.g. one scan's file)."""

    def __init__(self, k, read):
        self.k, self._read = int(k), read

    def __len__(self):
        return self.k

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self.k))]
        if not -self.k <= i < self.k:
            raise IndexError(i)
        return self._read(i % self.k)
