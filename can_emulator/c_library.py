"""Building the package's small C shared libraries at run time (the frame-timing library of
:mod:`can_emulator.native`, the SocketCAN preload library of :mod:`can_emulator.shim`, the
Cython-generated C of :mod:`can_emulator.compiled`): one source file, compiled next to it or,
where that is not writable, into the user's cache."""
from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import tempfile
from pathlib import Path

CFLAGS = ["-O2", "-Wall", "-Wextra", "-fPIC", "-shared"]


def compiler(cc: str | None = None) -> str | None:
    """The C compiler to use: `cc`, else $CC, else cc/gcc on PATH; None when there is none."""
    return cc or os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def candidates(source: Path, lib_name: str, cache_dir: str) -> list[Path]:
    """Where the library may live: next to its source, else ~/.cache/<cache_dir>."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / cache_dir
    return [source.with_name(lib_name), cache / lib_name]


def fresh(lib: Path, source: Path) -> bool:
    return lib.is_file() and lib.stat().st_mtime >= source.stat().st_mtime


def compile_library(cc: str, source: Path, targets: list[Path], libs: list[str],
                    error: type[Exception], cflags: list[str] = CFLAGS) -> Path:
    """Compile `source` into the first writable target and return it; `error` names the problem."""
    last = None
    for lib in targets:
        try:
            lib.parent.mkdir(parents=True, exist_ok=True)
            # build under a temporary name, then rename: a process loading it never sees half a
            # file, and concurrent builds (parallel test processes) do not collide
            fd, tmp = tempfile.mkstemp(dir=lib.parent, prefix=f".{lib.stem}-", suffix=".so")
            os.close(fd)
        except OSError as exc:
            last = f"{lib.parent}: {exc}"
            continue
        cmd = [cc, *cflags, "-o", tmp, str(source), *libs]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as exc:
            os.unlink(tmp)
            raise error(f"cannot run the C compiler {cc!r} to build {lib.name} ({exc}): "
                        "install one or set CC, then run `make`") from None
        if proc.returncode != 0:
            os.unlink(tmp)
            raise error(f"building {lib} failed ({shlex.join(cmd)}):\n{proc.stderr}")
        os.chmod(tmp, 0o755)
        os.replace(tmp, lib)
        return lib
    raise error(f"no writable place for {targets[0].name}: {last}")
