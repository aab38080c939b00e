"""HDF5 writers for the statismo 0.9 layout and the Basel (BFM) multi-model layout.

The layouts are those that statismo's `StatismoIO` / `ModelInfo` (C++) and scalismo's
`StatismoIO` / scalismo-faces' `MoMoIO` (Scala, jhdf) read and write; see docs/formats.md,
"Exports". What those readers demand, and this module therefore writes:

- numbers: float32 (`H5T_NATIVE_FLOAT`) and int32 only; `/version/majorVersion` and
  `minorVersion` scalar int32 datasets (0 and 9: the basis is orthonormal, not U·√λ);
- vectors 1-D (`mean` (3N,), `pcaVariance` (k,), `noiseVariance` (1,)), matrices 2-D row-major
  (`pcaBasis` (3N, k), `representer/points` (3, N), `representer/cells` (3, M));
- strings as statismo writes them: scalar, fixed length, NUL-terminated; the representer's
  `name`, `version` and `datasetType` as scalar string attributes;
- `/modelinfo`: `build-time`, `scores` (k, K) and `modelBuilder-0` with `builderName`,
  `buildTime` and the groups `dataInfo` and `parameters`, whose every member is a string.

Scalar versus one-element: scalismo reads through jhdf, whose `getData()` returns a bare value
only for a scalar dataspace, so its `readInt`/`readString` casts need scalars, while MoMoIO
reads `noiseVariance` with `readArrayFloat`, which needs a 1-D array.
"""

import contextlib
import io
from dataclasses import dataclass, field

import numpy as np

from facecli.formats.atomic import write_bytes

MAJOR_VERSION, MINOR_VERSION = 0, 9
# the oldest file format, and nothing newer than HDF5 1.8's: statismo was built on HDF5 1.8,
# and scalismo's reader (jhdf) reads these versions
LIBVER = ("earliest", "v108")


@dataclass
class PointModel:
    """One point-distribution model on a triangle mesh, as statismo stores it.

    points (N, 3) the reference mesh (float, mm); cells (M, 3) triangles (int); mean (d,) the
    mean, absolute, interleaved per point (x0 y0 z0 x1 … for shape, r0 g0 b0 r1 … for colour);
    basis (d, k) orthonormal columns; variance (k,) per-mode sample variances; scores (k, K)
    every training example's coefficients in standard deviations; noise_variance a scalar.
    """

    points: np.ndarray
    cells: np.ndarray
    mean: np.ndarray
    basis: np.ndarray
    variance: np.ndarray
    scores: np.ndarray
    noise_variance: float = 0.0


@dataclass
class BuildInfo:
    """What `/modelinfo` records: build_time (text), builder name, data_info {key: text} (the
    training examples) and parameters {key: text} (how the model was built)."""

    build_time: str
    builder_name: str = "facecli"
    data_info: dict = field(default_factory=dict)
    parameters: dict = field(default_factory=dict)


def write_statismo(path, model, info):
    """Write PointModel `model` (a shape model) as a statismo 0.9 file at `path`, atomically."""

    with _h5_file(path) as f:
        _version(f)
        _point_model(f, model, info, "itkStandardMeshRepresenter", "0.1")


@contextlib.contextmanager
def _h5_file(path):
    """An HDF5 file to fill, built in memory and written to `path` atomically when complete.
    HDF5 writing into a file itself reports a full disk as tracebacks on stderr (while it
    flushes on close) and a message that names the temporary file over several lines; from
    memory the bytes are written by Python, whose OSError atomic_path names in one line."""
    import h5py

    buffer = io.BytesIO()
    with h5py.File(buffer, "w", libver=LIBVER) as f:
        yield f
    write_bytes(path, buffer.getvalue())


def write_bfm(path, shape, colour, info, landmarks=None):
    """Write a Basel multi-model file (scalismo-faces' MoMo without expressions) at `path`,
    atomically: PointModel `shape` (mm) and `colour` (RGB in [0, 1]) on the same points, and
    `landmarks` {name: (3,) mm} as scalismo's landmark JSON in /metadata/landmarks/json."""
    import json


    if not np.array_equal(np.asarray(shape.points, np.float32), np.asarray(colour.points, np.float32)):
        raise ValueError("the shape and colour models must share their points")
    with _h5_file(path) as f:
        _version(f)
        catalog = f.create_group("catalog")
        for entry, model_type, model_path in (
                ("MorphableModel", "CUSTOM_MODEL", "/"),
                ("MorphableModel.shape", "POLYGON_MESH_MODEL", "/shape"),
                ("MorphableModel.color", "POLYGON_MESH_DATA_MODEL", "/color")):
            g = catalog.create_group(entry)
            _string(g, "modelType", model_type)
            _string(g, "modelPath", model_path)
        g = f.create_group("shape")
        _version(g)
        _point_model(g, shape, info, "gravis::MeshShapeRepresenter", None)
        g = f.create_group("color")
        _version(g)
        _point_model(g, colour, info, "gravis::MeshColorRepresenter", None)
        _string(g["representer"], "colorspace", "RGB")
        g = f.create_group("metadata/landmarks")
        if landmarks:
            _string(g, "json", json.dumps([
                {"id": str(name), "coordinates": [float(c) for c in np.asarray(p, float)]}
                for name, p in landmarks.items()]))


def _float32(name, values):
    """`values` as float32 (the layouts' only float type); ValueError naming the dataset when
    a value is NaN or infinite, or becomes so (beyond float32's range): readers would take
    inf or NaN for the model's numbers."""
    values = np.asarray(values)
    with np.errstate(over="ignore", invalid="ignore"):
        out = values.astype(np.float32)
    if not np.isfinite(out).all():
        raise ValueError(f"{name} would hold numbers that are not finite float32 (NaN, "
                         "infinite, or beyond ±3.4e38): an edited or broken model; rebuild it "
                         "with facecli pca")
    return out


def _point_model(g, model, info, representer_name, representer_version):
    """representer/, model/ and modelinfo/ of one model, in group g. Raises ValueError (before
    writing anything of it) when a number cannot be stored as a finite float32."""
    arrays = {"points": np.ascontiguousarray(np.asarray(model.points, np.float64).T),
              "mean": model.mean, "noiseVariance": np.array([model.noise_variance]),
              "pcaBasis": np.ascontiguousarray(model.basis), "pcaVariance": model.variance,
              "scores": model.scores}
    where = {"points": "representer", "scores": "modelinfo"}
    arrays = {k: _float32(f"{g.name.rstrip('/')}/{where.get(k, 'model')}/{k}", v)
              for k, v in arrays.items()}
    points = np.asarray(model.points, np.float64)
    cells = np.asarray(model.cells)
    if cells.size and (cells.min() < 0 or cells.max() >= len(points)):
        raise ValueError("cells refer to points that do not exist")
    rep = g.create_group("representer")
    _string_attribute(rep, "name", representer_name)
    if representer_version is not None:
        _string_attribute(rep, "version", representer_version)
    _string_attribute(rep, "datasetType", "POLYGON_MESH")
    rep.create_dataset("points", data=arrays["points"])
    rep.create_dataset("cells", data=np.ascontiguousarray(cells.T, np.int32))
    m = g.create_group("model")
    for key in ("mean", "noiseVariance", "pcaBasis", "pcaVariance"):
        m.create_dataset(key, data=arrays[key])
    mi = g.create_group("modelinfo")
    _string(mi, "build-time", info.build_time)
    scores = arrays["scores"]
    # statismo writes a 1×1 zero matrix when there are no scores (HDF5 refuses empty ones)
    mi.create_dataset("scores", data=scores if scores.size else np.zeros((1, 1), np.float32))
    b = mi.create_group("modelBuilder-0")
    _string(b, "builderName", info.builder_name)
    _string(b, "buildTime", info.build_time)
    for name, entries in (("dataInfo", info.data_info), ("parameters", info.parameters)):
        sub = b.create_group(name)
        for key, value in entries.items():
            _string(sub, _member_name(key), str(value))


def _version(g):
    v = g.create_group("version")
    _int(v, "majorVersion", MAJOR_VERSION)
    _int(v, "minorVersion", MINOR_VERSION)


def _member_name(key):
    """An HDF5 link name for `key`: '/' separates groups and a leading '.' is special."""
    key = str(key).replace("/", "_")
    return key if key and key != "." and key != ".." else f"_{key}"


def _string_type(text):
    """(type id, bytes) of a fixed-length NUL-terminated string as statismo's HDF5Utils writes
    it (length + 1); UTF-8 character set when the text is not ASCII."""
    import h5py

    data = text.encode("utf-8")
    tid = h5py.h5t.C_S1.copy()
    tid.set_size(len(data) + 1)
    tid.set_strpad(h5py.h5t.STR_NULLTERM)
    if not data.isascii():
        tid.set_cset(h5py.h5t.CSET_UTF8)
    return tid, np.array(data + b"\0", dtype=f"S{len(data) + 1}")


def _string(g, name, text):
    """A scalar string dataset `name` in group g."""
    import h5py

    tid, buf = _string_type(text)
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_obj_track_times(False)  # no time stamps: the same model gives the same bytes
    ds = h5py.h5d.create(g.id, name.encode("utf-8"), tid, h5py.h5s.create(h5py.h5s.SCALAR),
                         dcpl=dcpl)
    ds.write(h5py.h5s.ALL, h5py.h5s.ALL, buf, mtype=tid)


def _string_attribute(obj, name, text):
    """A scalar string attribute `name` of group or dataset obj."""
    import h5py

    tid, buf = _string_type(text)
    attr = h5py.h5a.create(obj.id, name.encode("utf-8"), tid, h5py.h5s.create(h5py.h5s.SCALAR))
    attr.write(buf, mtype=tid)


def _int(g, name, value):
    """A scalar int32 dataset `name` in group g."""
    g.create_dataset(name, data=np.int32(value))
