"""The emulator's modules that run compiled: plain Python that Cython compiles (pure Python mode).

A module listed in :data:`MODULES` is ordinary Python — the one definition of its code, which runs
as it is under the interpreter — with Cython's declarations for its per-frame path: its ``.pxd``
gives its classes a C layout (typed attributes), ``cython.locals`` types the hot methods' locals;
annotations are not C types (:data:`DIRECTIVES`), so a call behaves as it does interpreted.
Built, it is a C extension module doing the same thing with C attribute reads and C integer
arithmetic there (what it saves: tests/bench/README.md).

- ``make`` builds them (``python -m can_emulator.native build``, which also builds the frame-timing
  library) into ``can_emulator/native/`` (else the user's cache, ``$XDG_CACHE_HOME/m03-native``),
  each named after the SHA-256 of its sources (the .py, its .pxd, the C it includes, the .pxd
  files it cimports) and of how they are compiled (Cython's directives, the C flags): a
  build is used only for the exact sources and options it was made from, so an edited module
  never runs stale compiled code (the newest few builds of other sources stay, for a checkout
  that switches branches). A module whose build cimports another listed module runs
  compiled only with that one compiled too (else interpreted, with a warning).
- On import a module whose build is missing is built on demand (Cython and a C compiler, ~20 s);
  when that cannot be done it runs interpreted, with a warning naming why.
- ``M03_INTERPRETED=1`` runs them interpreted (debugging; the test that compiled and interpreted
  runs give byte-identical co-simulation logs).

:func:`install` (called by the package's ``__init__``) puts the finder that serves the builds in
front of Python's own; the rest is imported when a listed module is, so importing the package
stays cheap (a controller imports only the protocol codecs from it).
"""
from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
from pathlib import Path

PACKAGE = __name__.rpartition(".")[0]            # "can_emulator"
HERE = Path(__file__).resolve().parent
NATIVE_DIR = HERE / "native"
# the compiled modules, by their name in the package, each with what its build is made from
# besides its .py: its .pxd, the .pxd files it cimports, the C source it includes
MODULES = {"bus_model": ("bus_model.pxd", "native/m03_frame.c", "bus_stats.pxd"),
           "bus_stats": ("bus_stats.pxd",),
           "ak_protocol": ("ak_protocol.pxd",),   # (the codec: MitCodec declared, the rest as written)
           "sensor_protocol": ("sensor_protocol.pxd",),   # (its packers C functions)
           "bus_server": ("bus_server.pxd", "bus_model.pxd", "bus_stats.pxd",
                          "native/m03_frame.c"),   # (bus_model.pxd's C comes with its cimport)
           "sensor_nodes": ("sensor_nodes.pxd", "sensor_protocol.pxd", "bus_model.pxd",
                            "bus_stats.pxd", "native/m03_frame.c"),
           "ak_node": ("ak_node.pxd", "ak_protocol.pxd", "bus_model.pxd", "bus_stats.pxd",
                       "native/m03_frame.c"),
           "fmu_stepper": ("fmu_stepper.pxd", "ak_node.pxd", "ak_protocol.pxd", "bus_model.pxd",
                           "bus_stats.pxd", "native/m03_frame.c")}
SUFFIX = importlib.machinery.EXTENSION_SUFFIXES[0]   # a build's file ending (this Python's ABI)
ENV_INTERPRETED = "M03_INTERPRETED"
KEEP_BUILDS = 4                                  # per module, in the checkout's native/
# (Cython's generated C warns by design: -w. -ffp-contract=off: no a*b+c fused into one FMA
# rounding, which some targets' GCC does by default, so that C double arithmetic rounds as
# Python's does: the compiled and interpreted runs give the same bits)
CFLAGS = ["-O2", "-fPIC", "-shared", "-w", "-ffp-contract=off"]
# How Cython compiles them. annotation_typing off: the C types are the .pxd's and the
# cython.locals' only; an annotation is documentation, as it is interpreted (Cython would
# otherwise convert a float passed for `x: int` to an int, refuse a bytearray for `x: bytes`,
# make `x: bool` a C truth value). warn.unreachable off: a module's `if cython.compiled:`
# branches are that by design.
DIRECTIVES = {"annotation_typing": False, "warn.unreachable": False}
LANGUAGE_LEVEL = 3


class CompiledBuildError(ImportError):
    """A compiled module could not be built (no Cython, no C compiler, or the build failed)."""


def source(name: str) -> Path:
    return HERE / f"{name}.py"


def build_name(name: str) -> str:
    """The file name of ``name``'s build for its current sources (and this Python's ABI)."""
    import hashlib
    # (how it is built too: a build made with other directives or flags is another build)
    h = hashlib.sha256(repr((sorted(DIRECTIVES.items()), LANGUAGE_LEVEL, CFLAGS)).encode())
    h.update(source(name).read_bytes())
    for dep in MODULES[name]:
        h.update((HERE / dep).read_bytes())
    digest = h.hexdigest()[:16]
    return f"{name}.{digest}{SUFFIX}"


def _candidates(name: str) -> list[Path]:
    from . import c_library
    lib = build_name(name)
    return c_library.candidates(NATIVE_DIR / lib, lib, "m03-native")


def find_build(name: str) -> Path | None:
    """The build of ``name`` made from its current source, or None."""
    for path in _candidates(name):
        if path.is_file():
            return path
    return None


def build(name: str, cc: str | None = None) -> Path:
    """Compile ``name`` (Cython to C, then the C compiler) and return the build's path."""
    import sysconfig
    import tempfile

    from . import c_library
    cc = c_library.compiler(cc)
    if not cc:
        raise CompiledBuildError(f"no C compiler (cc/gcc) on PATH to build {PACKAGE}.{name}: "
                                 "install one (e.g. `apt-get install gcc`), then run `make`")
    try:
        from Cython.Build import cythonize
    except ImportError as exc:
        raise CompiledBuildError(f"building {PACKAGE}.{name} needs Cython ({exc}): "
                                 "`pip install cython`, then run `make`") from None
    targets = _candidates(name)
    with tempfile.TemporaryDirectory(prefix="m03-cython-") as tmp:
        try:
            (ext,) = cythonize(str(source(name)), build_dir=tmp, quiet=True, force=True,
                               language_level=LANGUAGE_LEVEL, compiler_directives=DIRECTIVES)
        except Exception as exc:   # Cython reports its own errors on stderr; name the module
            raise CompiledBuildError(f"Cython could not compile {source(name)} ({exc})") from None
        include = sysconfig.get_paths()["include"]
        lib = c_library.compile_library(cc, Path(ext.sources[0]), targets, [],
                                        CompiledBuildError,
                                        cflags=[*CFLAGS, f"-I{include}", f"-I{HERE}"])
    if lib.parent == NATIVE_DIR:   # (not the user's cache: installs of others may share it)
        prune(NATIVE_DIR, name, keep=lib)
    return lib


def prune(folder: Path, name: str, keep: Path) -> None:
    """Remove ``name``'s builds in ``folder`` but ``keep`` and the KEEP_BUILDS newest (a checkout
    that goes back and forth between branches does not rebuild at every switch)."""
    def age(path: Path) -> float:
        try:
            return path.stat().st_mtime
        except OSError:          # (removed meanwhile by another build)
            return 0.0
    builds = sorted(folder.glob(f"{name}.*{SUFFIX}"),
                    key=age, reverse=True)
    for old in builds[KEEP_BUILDS:]:
        if old != keep:
            old.unlink(missing_ok=True)


def build_all() -> list[Path]:
    """Every listed module's build (made where missing, on all CPUs: each is a C compile)."""
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        return list(pool.map(lambda name: find_build(name) or build(name), MODULES))


def _cimports(name: str) -> list[str]:
    """The listed modules whose C declarations (.pxd) ``name``'s build uses: it runs only with
    their builds (it checks their extension types' C layout on import)."""
    return [dep[:-len(".pxd")] for dep in MODULES[name]
            if dep.endswith(".pxd") and dep[:-len(".pxd")] in MODULES and dep != f"{name}.pxd"]


def is_build(path: str) -> bool:
    """Whether the module whose ``__file__`` is ``path`` runs as its build (an extension module):
    what Cython's ``cython.compiled`` says, for the listed modules that do not import Cython."""
    return path.endswith(SUFFIX)


def _origin(mod) -> str:
    """A loaded module's build path, or "interpreted"."""
    origin = getattr(mod, "__file__", None) or ""
    return origin if is_build(origin) else "interpreted"


def status() -> dict[str, str]:
    """How each listed module this process imported runs: its build's path, or "interpreted"."""
    return {name: _origin(sys.modules[f"{PACKAGE}.{name}"]) for name in MODULES
            if f"{PACKAGE}.{name}" in sys.modules}


class _Finder(importlib.abc.MetaPathFinder):
    """Serves a listed module from its build (built on demand), else leaves it to the source."""

    def find_spec(self, fullname, path=None, target=None):
        pkg, _, name = fullname.rpartition(".")
        if pkg != PACKAGE or name not in MODULES or os.environ.get(ENV_INTERPRETED):
            return None
        import warnings
        for dep in _cimports(name):
            if _origin(importlib.import_module(f"{PACKAGE}.{dep}")) == "interpreted":
                warnings.warn(f"{fullname} runs interpreted (slower, same results): its build "
                              f"needs {PACKAGE}.{dep} compiled, which runs interpreted",
                              RuntimeWarning, stacklevel=2)
                return None
        lib = find_build(name)
        if lib is None:
            print(f"{fullname}: compiling it with Cython for its current source (once, ~20 s; "
                  f"`make` does it ahead)", file=sys.stderr, flush=True)
            try:
                lib = build(name)
            except CompiledBuildError as exc:
                warnings.warn(f"{fullname} runs interpreted (slower, same results): {exc}",
                              RuntimeWarning, stacklevel=2)
                return None
        return importlib.util.spec_from_file_location(
            fullname, lib, loader=_BuildLoader(fullname, str(lib), source(name)))


class _BuildLoader(importlib.machinery.ExtensionFileLoader):
    """Loads a build; its code and source are those of its .py, by Python's own source loader:
    ``python -m`` of a listed module (which runs its code as ``__main__``; an extension module
    has none) runs the source as it always did, and tools that read a module's source
    (``m03 --help``) get it."""

    def __init__(self, fullname: str, path: str, py: Path):
        super().__init__(fullname, path)
        self._source = importlib.machinery.SourceFileLoader(fullname, str(py))

    def get_code(self, fullname):
        return self._source.get_code(fullname)

    def get_source(self, fullname):
        return self._source.get_source(fullname)


_FINDER = _Finder()


def install() -> None:
    if _FINDER not in sys.meta_path:
        sys.meta_path.insert(0, _FINDER)
