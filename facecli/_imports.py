"""Import-time costs the facecli program avoids (issue 10, throughput).

Every make step is a process of its own, so whatever a stage imports is paid once per scan.
Importing scipy (scipy.sparse, which libigl's module imports too) imports scipy's array-API
shim for numpy, scipy._lib.array_api_compat.numpy, which copies numpy's namespace with
`from numpy import *` and a `hasattr` over `dir(numpy)`: both name numpy's lazily loaded
submodules, so the copy imports numpy.f2py (about 60 regular expressions compiled), numpy.testing
(unittest, importlib.metadata, email, …), numpy.ma, numpy.polynomial and the like, none of
which facecli uses: about 0.1 s of every stage that touches scipy or libigl.

quiet_numpy_shim() (called by facecli.__main__ before the command is imported) lets the shim
copy only the submodules already imported when it runs; the rest it forwards to numpy on first
use (a module `__getattr__`), so `np_compat.testing` is still numpy.testing and every array
function is the same object as before: no result changes. With a numpy that does not list its
lazy submodules (`__numpy_submodules__`) the shim is imported as it is.
"""

import sys

SHIM = "scipy._lib.array_api_compat.numpy"


class _Loader:
    """Wraps the shim's loader: numpy's lazy submodules not yet imported are hidden from
    `dir(numpy)` and `numpy.__all__` while the shim copies the namespace."""

    def __init__(self, loader):
        self.loader = loader

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module):
        import numpy

        lazy = getattr(numpy, "__numpy_submodules__", None)
        own_dir, own_all = numpy.__dict__.get("__dir__"), numpy.__dict__.get("__all__")
        if not lazy or own_dir is None or own_all is None:
            return self.loader.exec_module(module)
        hidden = {n for n in lazy if f"numpy.{n}" not in sys.modules}
        numpy.__dir__ = lambda: [n for n in own_dir() if n not in hidden]
        numpy.__all__ = [n for n in own_all if n not in hidden]
        try:
            self.loader.exec_module(module)
        finally:
            numpy.__dir__, numpy.__all__ = own_dir, own_all
        copied = module.__dict__

        def __getattr__(name):  # the hidden submodules (and any other numpy name) on first use
            if name in hidden:
                value = getattr(numpy, name)
                copied[name] = value
                return value
            raise AttributeError(f"module {SHIM!r} has no attribute {name!r}")

        module.__getattr__ = __getattr__


class _Finder:
    """A meta path finder that answers only for the shim, once (then it leaves sys.meta_path)."""

    @classmethod
    def find_spec(cls, name, path=None, target=None):
        if name != SHIM:
            return None
        from importlib.machinery import PathFinder

        if cls in sys.meta_path:
            sys.meta_path.remove(cls)
        spec = PathFinder.find_spec(name, path, target)
        if spec is not None and spec.loader is not None:
            spec.loader = _Loader(spec.loader)
        return spec


def quiet_numpy_shim():
    """Make scipy's array-API shim, when something imports it later in this process, copy
    numpy's namespace without importing numpy's unused lazy submodules. No-op if scipy has
    already been imported."""
    if SHIM not in sys.modules and _Finder not in sys.meta_path:
        sys.meta_path.insert(0, _Finder)


KDTREE = "scipy.spatial._ckdtree"


def load_extension(name, folder, stem):
    """The compiled module `name` loaded from folder/stem<extension suffix> without importing
    its package (whose __init__ may cost more than the module: kdtree_class, clean's
    pymeshlab), registered in sys.modules under its own name; None when no such file exists."""
    import importlib.machinery
    import importlib.util
    from pathlib import Path

    found = [p for p in (Path(folder) / f"{stem}{s}" for s in importlib.machinery.EXTENSION_SUFFIXES)
             if p.is_file()]
    if not found:
        return None
    loader = importlib.machinery.ExtensionFileLoader(name, str(found[0]))
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader(name, loader))
    loader.exec_module(module)
    sys.modules[name] = module
    return module


def kdtree_class():
    """scipy's cKDTree, without importing the scipy.spatial package when it has not been
    imported: the package's __init__ imports qhull, Voronoi, the distance metrics and the
    rotations (scipy.spatial.transform), about 0.1 s, where register needs only the k-d tree
    (geometry.closest.NearVertexSearch). The compiled module is loaded from its file under its
    own name (load_extension), so a later `import scipy.spatial` reuses it (the same class);
    when the file is not where scipy keeps it, the package is imported."""
    if KDTREE not in sys.modules and "scipy.spatial" not in sys.modules:
        import os

        import scipy

        load_extension(KDTREE, os.path.join(os.path.dirname(scipy.__file__), "spatial"), "_ckdtree")
    if KDTREE in sys.modules:
        return sys.modules[KDTREE].cKDTree
    from scipy.spatial import cKDTree

    return cKDTree


# the entry point's choice (facecli.__main__): load pymeshlab's compiled module and only the
# plugins a command uses, in a process that uses pymeshlab for nothing else
LIGHT_MESHLAB = [False]
_light_meshlab = {}  # plugin -> pymeshlab.pmeshlab with that plugin loaded


def meshlab_with_plugin(plugin):
    """pymeshlab (MeshSet, Mesh) with the MeshLab plugin `plugin` (a file stem, e.g.
    "filter_unsharp": Taubin smoothing).

    `import pymeshlab` loads all of MeshLab's ~60 plugins (0.1–0.2 s) for the one filter clean
    applies. Where the entry point allowed it (LIGHT_MESHLAB) and pymeshlab is not imported yet,
    this loads the module pymeshlab.pmeshlab without the package's __init__, and that plugin;
    elsewhere (pytest, a notebook) the package, as a pymeshlab imported after the one plugin
    would have none of its file formats.
    """
    import importlib.util
    from pathlib import Path

    if plugin in _light_meshlab:
        return _light_meshlab[plugin]
    module = plugins = None
    if LIGHT_MESHLAB[0] and "pymeshlab" not in sys.modules and "pymeshlab.pmeshlab" not in sys.modules:
        spec = importlib.util.find_spec("pymeshlab")
        root = Path(spec.origin).parent if spec is not None and spec.origin else Path()
        plugins = sorted((root / "lib").glob(f"**/*{plugin}.*"))
        if plugins:
            module = load_extension("pymeshlab.pmeshlab", root, "pmeshlab")
    if module is None:
        import pymeshlab  # the package, all plugins

        return pymeshlab
    module.load_plugin(str(plugins[0]))
    _light_meshlab[plugin] = module
    return module
