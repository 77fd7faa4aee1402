"""The controller's per-tick CSV log. Floats are written with ``repr`` (shortest exact round
trip), so two lockstep runs give byte-identical files; nothing wall-clock-dependent goes in
(compute times go to the summary JSON).

The CSV text is made by a writer process (POSIX; forked when the log opens, or earlier by
:func:`start_writer_ahead`, which ``python -m m03_ctrl`` calls before it opens its bus): each
tick the controller hands it the row's values in one ``marshal`` record through a pipe (one
write per tick, a few µs, instead of formatting some hundred floats itself, ~0.1 ms on the
co-simulation's machine), and the writer formats and appends the rows, flushing whatever it has
read. So the file grows while the controller runs, a few rows behind at most. The writer reads
the pipe every ``_POLL_S`` rather than waiting on it (a write then wakes no process), and wakes
at once when the controller closes the log or ends: the controller's exit waits for the writer
only to format its last rows (every row on disk when the controller has exited); a controller
that is killed (SIGKILL, no handler runs) still gets every row it handed over written, the
writer reading the pipe to its end. Where ``os.fork`` is missing (or ``writer="inline"``) the
controller formats and writes each row itself, flushed every tick: the same bytes.
"""
from __future__ import annotations

import itertools
import marshal
import os
import select
import signal
import sys
import time

ENV_LOG_CPUS = "M03_CTRL_LOG_CPUS"   # the CPUs its writer process is to run on (the master's)
_POLL_S = 0.01               # the writer process looks for new rows this often
_TEXT_CACHE_MAX = 1 << 16     # entries; the cache starts afresh past this (bounded memory)
MOTOR_FIELDS = ("q", "dq", "tau", "temp", "err", "age", "p_des", "v_des", "kp", "kd", "t_ff")


def _fmt(x) -> str:
    """repr of a float/int (shortest exact: 'nan', 'inf' included), '' for None, a string
    quoted as CSV does when it holds a comma or a quote."""
    if x is None:
        return ""
    if type(x) is str:
        return '"' + x.replace('"', '""') + '"' if ("," in x or '"' in x) else x
    return repr(x)


class _Uncached(dict):
    """A value of a type without its own cache: formatted on every lookup."""

    def __missing__(self, v):
        return _fmt(v)


class _FloatText(dict):
    """float -> its text, remembered except for zeros (0.0 == -0.0 as dict keys) and NaN."""

    def __missing__(self, v):
        s = _fmt(v)
        if v and v == v:
            self[v] = s
        return s


class _ExactText(dict):
    """int / str / None -> its text (no two values of one such type compare equal)."""

    def __missing__(self, v):
        s = self[v] = _fmt(v)
        return s


class _TextCaches(dict):
    """type -> the cache of its values' texts, one per type, so that values of different types
    that compare equal (0 == 0.0, 25 == 25.0, True == 1) never share a text."""

    def __missing__(self, t):
        return _UNCACHED


_UNCACHED = _Uncached()


class RowText:
    """A row's text (without the newline): ``_fmt`` of each value, taken from a per-type cache
    where that is exact (``repr`` of a float is most of a row's cost, and most of a row's
    values recur from tick to tick: the replies' quantised angles, speeds and torques, gains,
    ages). The lookups run in C (``map``); only new values reach Python."""

    def __init__(self):
        self._caches = _TextCaches({float: _FloatText(), int: _ExactText(), str: _ExactText(),
                                    type(None): _ExactText()})

    def __call__(self, values: list) -> str:
        caches = self._caches
        if sum(map(len, caches.values())) > _TEXT_CACHE_MAX:
            for c in caches.values():
                c.clear()
        return ",".join(map(dict.__getitem__, map(caches.__getitem__, map(type, values)),
                            values))


def _writer_mode(writer: str | None) -> str:
    if writer is None:
        writer = os.environ.get("M03_CTRL_LOG_WRITER") or (
            "process" if hasattr(os, "fork") else "inline")
    if writer not in ("process", "inline"):
        raise ValueError(f"TickLog writer {writer!r}: 'process' or 'inline'")
    return writer


class TickLog:
    """Columns: t (bus time of the tick), t_loop (since the loop's first tick), late (time the
    tick's inputs were read minus tick time: 0 in lockstep), mode (run/safe), event; per motor ``<m>.q .. <m>.t_ff``; per joint
    ``<j>.q_ref, <j>.dq_ref, <j>.q_motor`` (joint angle from the motor angles); per encoder
    ``enc.<e>, enc.<e>.age``; IMU ``imu.pitch, imu.pitch_rate, imu.ax, imu.az, imu.age``; the
    estimates ``<knee>.e_k1_est`` (the paper's Sec. 3 estimator: issue 9; empty until then).

    ``writer``: ``"process"`` (the default where ``os.fork`` exists: see the module docstring)
    or ``"inline"``; unset, ``$M03_CTRL_LOG_WRITER`` chooses (for measuring one against the
    other)."""

    def __init__(self, path, motors, joints, encoders, imu: bool, estimate_names,
                 writer: str | None = None):
        self.motors, self.joints, self.encoders = list(motors), list(joints), list(encoders)
        self.imu, self.estimate_names = imu, list(estimate_names)
        cols = ["t", "t_loop", "late", "mode", "event"]
        cols += [f"{m}.{f}" for m in self.motors for f in MOTOR_FIELDS]
        cols += [f"{j}.{f}" for j in self.joints for f in ("q_ref", "dq_ref", "q_motor")]
        cols += [c for e in self.encoders for c in (f"enc.{e}", f"enc.{e}.age")]
        if imu:
            cols += ["imu.pitch", "imu.pitch_rate", "imu.ax", "imu.az", "imu.age"]
        cols += list(self.estimate_names)
        self.columns = cols
        writer = _writer_mode(writer)
        self.path = path
        self._f = open(path, "w", newline="") if path else None
        if self._f:
            self._f.write(",".join(cols) + "\n")
            self._f.flush()
        self.rows = 0
        self._ended = False
        self.format_row = RowText()     # (a row's text: see RowText)
        self._pipe = self._end = self._pid = None
        if self._f and writer == "process":
            global _AHEAD
            wp, _AHEAD = _AHEAD or _WriterProcess(), None     # (one started ahead, else now)
            self._f.close()                     # (the writer appends to the file by its path)
            self._f = None
            self._pipe, self._end, self._pid = wp.rows, wp.end, wp.pid
            self._send(marshal.dumps(os.path.abspath(path), 2))   # its first record: the file

    def write(self, values: list) -> None:
        """One row; values are floats, ints, None (empty) and short strings (mode, event)."""
        if self._ended:
            raise ValueError(f"{self.path}: a row written after the log ended")
        if self._pipe is not None:
            try:
                rec = marshal.dumps(values, 2)     # (version 2: no refs, ~3x faster)
            except ValueError:                  # a value marshal cannot carry: its text
                rec = marshal.dumps(self.format_row(values), 2)
            self._send(rec)
            self.rows += 1
            return
        if self._f is None:
            return
        self._f.write(self.format_row(values) + "\n")
        self._f.flush()
        self.rows += 1

    def _send(self, rec: bytes) -> None:
        """One length-prefixed record to the writer process."""
        rec = len(rec).to_bytes(4, "little") + rec
        try:
            while rec:
                rec = rec[os.write(self._pipe, rec):]
        except OSError as exc:
            os.close(self._pipe)
            os.close(self._end)
            self._pipe = self._end = None
            raise OSError(exc.errno, f"the log writer of {self.path} is gone "
                                     f"({self._reap()}; see stderr)") from exc

    def end(self) -> None:
        """No more rows: the writer process is told (it writes what it has, then exits) and not
        waited for (:meth:`close` waits). A controller that leaves its bus between the two
        ends a co-simulation without waiting for its log's last rows' formatting."""
        self._ended = True
        if self._pipe is not None:
            os.close(self._pipe)
            self._pipe = None
            os.close(self._end)               # (after the rows' pipe: the writer, woken, finds
            self._end = None                  # that pipe's end and stops)

    def close(self) -> None:
        """Close the log; with a writer process, wait until it has written every row (an
        OSError if it failed: its message went to stderr)."""
        self.end()
        if self._pid is not None:
            status = self._reap()
            if status != "exited 0":
                raise OSError(f"the log writer of {self.path} failed ({status}); see stderr")
        if self._f is not None:
            self._f.close()
            self._f = None

    def _reap(self) -> str:
        if self._pid is None:
            return "not started"
        try:
            _pid, st = os.waitpid(self._pid, 0)
        except ChildProcessError:
            return "already reaped"
        self._pid = None
        if os.WIFSIGNALED(st):
            return f"killed by signal {signal.Signals(os.WTERMSIG(st)).name}"
        return f"exited {os.WEXITSTATUS(st)}"


class _WriterProcess:
    """A log's writer process, forked now; it waits for its file's path (the log's first record),
    then appends the rows of the records that follow (see the module docstring).

    ``rows``: the write end of the records' pipe; ``end``: the write end of a pipe that carries
    nothing, closed (by the log, or the controller's death) after the last record: the writer
    sleeps on it between its polls of the records' pipe, so it wakes at the end at once."""

    def __init__(self):
        r, w = os.pipe()
        try:                                    # room for many rows: the writer may lag a little
            import fcntl
            fcntl.fcntl(w, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
        except OSError:
            pass
        end_r, end_w = os.pipe()
        pid = os.fork()
        if pid == 0:                            # the writer: never returns
            code = 1
            try:
                os.close(w)
                os.close(end_w)
                code = _writer_main(r, end_r)
            except BaseException as exc:        # noqa: BLE001 - report, then leave
                try:
                    print(f"m03_ctrl: log writer: {type(exc).__name__}: {exc}",
                          file=sys.stderr, flush=True)
                except BaseException:           # noqa: BLE001
                    pass
            finally:
                os._exit(code)
        os.close(r)
        os.close(end_r)
        self.rows, self.end, self.pid = w, end_w, pid


# the writer process started ahead for the next TickLog (start_writer_ahead), until one takes it
_AHEAD: _WriterProcess | None = None


def start_writer_ahead(writer: str | None = None) -> None:
    """Fork the next :class:`TickLog`'s writer process now (``writer`` as TickLog's: nothing
    for "inline"). Forking costs the controller the fork and, after it, a copy-on-write fault
    for each memory page it writes (the writer's start-up meanwhile on its CPU): after it joined
    a co-simulation's bus, that slowed its first periods (tests/bench/README.md). ``python -m
    m03_ctrl`` calls this before it opens the bus, where a fork costs its run nothing."""
    global _AHEAD
    if _AHEAD is None and _writer_mode(writer) == "process":
        _AHEAD = _WriterProcess()


def stop_writer_ahead() -> None:
    """End a writer process started ahead that no log took (its pipes closed; it exits)."""
    global _AHEAD
    ahead, _AHEAD = _AHEAD, None
    if ahead is not None:
        os.close(ahead.rows)
        os.close(ahead.end)
        try:
            os.waitpid(ahead.pid, 0)
        except ChildProcessError:
            pass


def _records(r: int, end_r: int):
    """(The writer process.) The length-prefixed marshal records (:meth:`TickLog._send`'s) read
    from ``r``, a list of those complete at each read, until its end (a torn last record of a
    killed controller: dropped). It waits in ``read`` for the first ones (the file's path, sent
    before the run); after them it is not blocked in ``read`` but sleeps between polls, so a
    write by the controller wakes no process (measured: 2-3 us per row instead of ~30 on a woken
    reader), on ``end_r`` (at most ``_POLL_S``), which is readable only once the controller has
    closed the log or ended: its exit need not wait for the next poll."""
    loads = marshal.loads
    buf, polling, ended = b"", False, False
    while True:
        try:
            chunk = os.read(r, 1 << 20)
        except BlockingIOError:
            if ended:         # (the end came, yet the rows' pipe is open: held elsewhere)
                time.sleep(_POLL_S)
            else:
                ended = bool(select.select([end_r], [], [], _POLL_S)[0])
            continue
        if not chunk:
            return                          # the controller closed the pipe (or died)
        buf += chunk
        recs, pos, n = [], 0, len(buf)
        while n - pos >= 4:
            size = int.from_bytes(buf[pos:pos + 4], "little")
            if n - pos - 4 < size:
                break
            recs.append(loads(buf[pos + 4:pos + 4 + size]))
            pos += 4 + size
        buf = buf[pos:]
        if recs:
            if not polling:
                polling = True
                os.set_blocking(r, False)
            yield recs


def _writer_main(r: int, end_r: int) -> int:
    """(The writer process.) Read the records from ``r`` (:func:`_records`) until its end: the
    first the file's path, the others rows, appended to it."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)  # (the controller ends it by closing the pipe)
    null = os.open(os.devnull, os.O_RDWR)  # stdin, stdout: nothing (stderr: the controller's)
    os.dup2(null, 0)
    os.dup2(null, 1)
    os.close(null)
    lo = 3                                  # every other descriptor closed (the bus's socket:
    for fd in sorted({r, end_r}):           # the bus sees the controller leave when it does)
        os.closerange(lo, fd)
        lo = fd + 1
    os.closerange(lo, max(os.sysconf("SC_OPEN_MAX"), lo + 1))
    _leave_controller_cpus()
    try:                                    # nor at its realtime priority
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    batches = _records(r, end_r)
    first = next(batches, None)             # the file (waiting for it: before the run)
    if first is None:
        return 0                            # no log took this writer (or its controller died)
    path = first[0]
    try:
        _append_rows(path, itertools.chain([first[1:]], batches))
    except Exception as exc:                # noqa: BLE001 - named, then the writer ends
        print(f"m03_ctrl: log writer: {path}: {type(exc).__name__}: {exc}", file=sys.stderr,
              flush=True)
        return 1
    return 0


def _append_rows(path, batches) -> None:
    """Append the rows of ``batches`` (lists of records: a row's values, or its text) to the
    file ``path``, flushed after each batch."""
    f, fmt = open(path, "a", newline=""), RowText()
    for recs in batches:
        if recs:
            f.write("\n".join([rec if type(rec) is str else fmt(rec) for rec in recs]) + "\n")
            f.flush()
    f.close()


def _leave_controller_cpus() -> None:
    """(The writer process.) Not on the CPU a controller was pinned to, where it can help it.

    A controller pinned to a CPU would otherwise share it with the writer, whose formatting then
    delays it: pinned by the bus's ``cpu`` option, the writer takes the CPUs the controller had
    before (:data:`_AFFINITY`); started by a master that runs on one CPU (``m03 cosim --cpu``:
    in lockstep master and controller take turns on it, and the controller inherits it), the
    CPUs the master had but that one, which it names in ``$M03_CTRL_LOG_CPUS`` (comma-separated
    numbers). Where neither can be set, the writer stays where it is."""
    try:
        named = os.environ.get(ENV_LOG_CPUS)
        if named:
            try:
                os.sched_setaffinity(0, {int(c) for c in named.split(",")})
                return
            except (ValueError, OSError):       # (not CPU numbers, or none of them usable)
                pass
        if _AFFINITY:
            os.sched_setaffinity(0, _AFFINITY)
    except (AttributeError, OSError):
        pass


try:
    _AFFINITY = os.sched_getaffinity(0)         # before the bus may pin the controller (cpu=)
except (AttributeError, OSError):
    _AFFINITY = None
