"""The SocketCAN preload library: unmodified SocketCAN programs on the emulated bus.

``socketcan_shim/m03_socketcan.c`` is an ``LD_PRELOAD`` library that turns ``socket(PF_CAN,
SOCK_RAW, CAN_RAW)`` into a member of a realtime bus server (its reference: "The preload
library" in ``can_emulator/TEST_YOUR_DRIVER.md``: environment, what a program sees, limits).
This module builds it (on demand, with the system C compiler), finds it and prints or applies the
environment that loads it::

    m03 socketcan-env --map can0=m03                 # prints the export lines
    m03 socketcan-env --map can0=m03 -- candump -t a can0
    python -m can_emulator.shim build                # build only (what `make shim` runs)

From Python: ``environment({"can0": "m03"})`` returns the variables to add to a child's
environment.
"""
from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

from .bus_protocol import MAX_TX_QUEUE_LEN, check_channel, whole_number
from . import c_library

SOURCE = Path(__file__).with_name("socketcan_shim") / "m03_socketcan.c"
LIB_NAME = "libm03socketcan.so"
LIBS = ["-ldl", "-lpthread"]
_IFNAME_RE = re.compile(r"^[^\s/=,#]{1,15}$")


class ShimBuildError(RuntimeError):
    """The preload library could not be built (no C compiler, or it failed)."""


def _candidates() -> list[Path]:
    return c_library.candidates(SOURCE, LIB_NAME, "m03-socketcan")


def build(out: Path | None = None, cc: str | None = None) -> Path:
    """Compile the library into ``out`` (default: next to its source, else the user's cache
    directory) and return its path. Raises :class:`ShimBuildError` naming the problem."""
    cc = c_library.compiler(cc)
    if not cc:
        raise ShimBuildError("no C compiler (cc/gcc) on PATH: install one (e.g. `apt-get install "
                             "gcc`) to build the SocketCAN preload library")
    targets = [Path(out)] if out else _candidates()
    return c_library.compile_library(cc, SOURCE, targets, LIBS, ShimBuildError)


def library_path(build_if_missing: bool = True) -> Path:
    """Path of the built library (rebuilt when its source is newer)."""
    for lib in _candidates():
        if c_library.fresh(lib, SOURCE):
            return lib
    if not build_if_missing:
        raise ShimBuildError(f"{LIB_NAME} is not built: run `python -m can_emulator.shim build`")
    return build()


def format_map(mapping: dict[str, str]) -> str:
    """``{"can0": "m03"}`` -> ``"can0=m03"``, validated as the library validates it."""
    if not mapping:
        raise ValueError("the interface map is empty: give at least one ifname=channel")
    parts = []
    for ifname, channel in mapping.items():
        if not _IFNAME_RE.match(ifname):
            raise ValueError(f"bad interface name {ifname!r}: 1-15 characters, no blanks / = , #")
        parts.append(f"{ifname}={check_channel(channel)}")
    return ",".join(parts)


def parse_map(text: str) -> dict[str, str]:
    """``"can0=m03,can1=b"`` -> ``{"can0": "m03", "can1": "b"}`` (ValueError naming a bad entry)."""
    out: dict[str, str] = {}
    for entry in filter(None, (e.strip() for e in text.split(","))):
        if "=" not in entry:
            raise ValueError(f"map entry {entry!r} is not ifname=channel")
        name, channel = (x.strip() for x in entry.split("=", 1))
        if name in out:
            raise ValueError(f"interface {name!r} mapped twice")
        out[name] = channel
    format_map(out)
    return out


def environment(mapping: dict[str, str] | None = None, *, timestamps: str | None = None,
                socket_dir: str | os.PathLike | None = None, spin_us: int | None = None,
                busy_poll_us: int | None = None, tx_queue_len: int | None = None,
                base: dict | None = None) -> dict[str, str]:
    """The environment variables that load the library into a child process. ``base`` (e.g.
    ``os.environ``): its ``LD_PRELOAD`` is kept after ours."""
    env = {"LD_PRELOAD": str(library_path()),
           "M03_CAN_MAP": format_map(mapping or {"can0": "m03"})}
    if base and base.get("LD_PRELOAD"):
        env["LD_PRELOAD"] += " " + base["LD_PRELOAD"]
    if timestamps is not None:
        if timestamps not in ("wall", "bus"):
            raise ValueError(f"timestamps {timestamps!r}: 'wall' or 'bus'")
        env["M03_CAN_TIMESTAMPS"] = timestamps
    if socket_dir is not None:
        env["M03_CAN_DIR"] = os.fspath(socket_dir)
    # the ranges the library accepts (it refuses any other value at socket()): tx_queue_len
    # unset means the server's default, so an explicit 0 is an error here as at the server
    for key, name, value, lo, hi, what in (
            ("M03_CAN_SPIN_US", "spin_us", spin_us, 0, 100_000, "us"),
            ("M03_CAN_BUSY_POLL_US", "busy_poll_us", busy_poll_us, 0, 1_000_000, "us"),
            ("M03_CAN_TX_QUEUE_LEN", "tx_queue_len", tx_queue_len, 1, MAX_TX_QUEUE_LEN,
             "frames; leave it out for the server's default")):
        value = whole_number(name, value, lo, hi, what)
        if value is not None:
            env[key] = str(value)
    return env


def main(argv: list[str] | None = None) -> int:
    """``m03 socketcan-env``: the environment that runs an unmodified SocketCAN program on the emulated bus."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["build"]:
        try:
            print(build())
        except ShimBuildError as exc:
            print(f"m03 socketcan-env: {exc}", file=sys.stderr)
            return 1
        return 0
    cmd: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, cmd = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(prog="m03 socketcan-env",
                                 description="Environment that runs unmodified SocketCAN programs on "
                                             "the emulated bus (LD_PRELOAD library); with `-- CMD` "
                                             "runs CMD in it. `build` only builds the library.")
    ap.add_argument("--map", default="can0=m03", help="ifname=channel[,...] (default can0=m03)")
    ap.add_argument("--timestamps", choices=["wall", "bus"], default=None,
                    help="SO_TIMESTAMP base: wall clock (default, as the kernel) or bus time")
    ap.add_argument("--socket-dir", default=None, help="bus socket directory (M03_CAN_DIR)")
    ap.add_argument("--busy-poll-us", type=int, default=None)
    ap.add_argument("--tx-queue-len", type=int, default=None,
                    help=f"the socket's transmit queue, 1..{MAX_TX_QUEUE_LEN} frames (default: "
                         f"the server's)")
    args = ap.parse_args(argv)
    try:
        env = environment(parse_map(args.map), timestamps=args.timestamps,
                          socket_dir=args.socket_dir, busy_poll_us=args.busy_poll_us,
                          tx_queue_len=args.tx_queue_len, base=os.environ)
    except (ValueError, ShimBuildError) as exc:
        print(f"m03 socketcan-env: {exc}", file=sys.stderr)
        return 2
    if not cmd:
        for key, value in env.items():
            print(f"export {key}={shlex.quote(value)}")
        return 0
    try:
        return subprocess.call(cmd, env={**os.environ, **env})
    except FileNotFoundError:
        print(f"m03 socketcan-env: no such program: {cmd[0]}", file=sys.stderr)
        return 127


if __name__ == "__main__":
    raise SystemExit(main())
