"""One Co-Simulation FMU driven through fmpy's low-level API, by value reference, on
preallocated arrays (no per-name lookups or per-call allocations on the step path).

The co-simulation master owns one :class:`FmuPort`: it writes the command variables the wiring
binds (``set_inputs``), steps (``step``), and reads the outputs it records and the nodes report
(``read``). FMI 2.0 and 3.0 are handled alike; a variable's FMI type decides which getter/setter
carries it (Real/Float64, Integer/Int32, Boolean).

What the FMU logs reaches :class:`FmuLog` (bounded, for the summary and error messages) and,
given a ``log_file``, that file, a line per message as it comes (:meth:`FmuPort.log_line`).
Its debug logging (``log_categories``) is switched on before the start values are set, the
same way in FMI 2 and 3 (``_set_debug_logging``; can_emulator/WIRING.md, "The FMU's log", says
how the two standards differ).
"""
from __future__ import annotations

import ctypes
import re
import shutil
from collections import deque
from pathlib import Path

import numpy as np


class FmuError(RuntimeError):
    """An FMU call failed; the message names the call, the time and what the FMU logged."""


_REAL = {"Real", "Float64", "Float32"}
_INT = {"Integer", "Int32", "Int64", "Int16", "Int8", "UInt8", "UInt16", "UInt32", "UInt64",
        "Enumeration"}


def _fmi2_boolean(value: float, _i: int) -> int:
    """An FMI 2 Boolean (fmi2Boolean, an int): true for a value above 0.5, as FMI 3's."""
    return 1 if value > 0.5 else 0


# a number standing alone (not the 3 of fmi3SetFloat64): decimal, exponent, nan, inf, infinity;
# (the look-ahead first: the look-behind is then tried only where a number may start)
_NUMBER = re.compile(r"(?=[-+.\dnNiI])(?<![\w.])[-+]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
                     r"|[nN][aA][nN]|[iI][nN][fF](?:[iI][nN][iI][tT][yY])?)(?![\w])")
_STATUS = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}
# a message's line in the log file: its tabs, line breaks and backslashes written as escapes
_ESCAPES = str.maketrans({"\\": "\\\\", "\t": "\\t", "\n": "\\n", "\r": "\\r"})
LOG_FILE_HEADER = "time\tstatus\tcategory\tmessage\n"
# FMI 2.0 (2.1.5): a message names a variable as #<type><value reference># (r Real, i Integer or
# Enumeration, b Boolean, s String), the environment writes its name there; ## is one #
_FMI2_VARIABLE_REF = re.compile(r"##|#([ribs])(\d+)#")
_FMI2_REF_TYPE = {"Real": "r", "Integer": "i", "Enumeration": "i", "Boolean": "b", "String": "s"}


class _Fmi2Logging:
    """The FMI 2 logger callback of every FmuPort in this process, one for all, alive as long as
    the process: each port's callbacks carry its own ``componentEnvironment``, by which a message
    reaches its port.

    Why one: FMI 2's logger is variadic (printf), which ctypes cannot receive, so messages go
    through fmpy's native proxy (``fmpy.logging.addLoggerProxy``), and that proxy keeps ONE
    target for the whole process (its last registration). A callback per port would get every
    FMI 2 FMU's messages once registered last, and leave the proxy pointing at freed memory once
    its port is gone — the next message of any FMU in the process would crash it. A message with
    no port's environment (a plain fmpy FMU2Slave's) goes to fmpy's own printer, as it would
    without us."""

    def __init__(self):
        from fmpy.fmi2 import fmi2CallbackLoggerTYPE, printLogMessage
        self._ports: dict[int, object] = {}     # componentEnvironment -> weakref to the port
        self._next = 1
        self._fmpy_printer = printLogMessage

        def dispatch(env, instance_name, status, category, message):
            ref = self._ports.get(env or 0)
            port = ref() if ref is not None else None
            if port is None:
                self._fmpy_printer(env, instance_name, status, category, message)
            else:
                port._on_message(status, category, message)
        self._logger = fmi2CallbackLoggerTYPE(dispatch)

    def callbacks(self, port) -> tuple[object, int]:
        """A new callbacks structure for ``port`` (it must outlive the FMU instance) and its
        environment id (for :meth:`forget`)."""
        import weakref

        from fmpy.fmi2 import (calloc, fmi2CallbackAllocateMemoryTYPE,
                               fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions, free)
        from fmpy.logging import addLoggerProxy
        env, self._next = self._next, self._next + 1
        cb = fmi2CallbackFunctions()
        cb.logger = self._logger
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(ctypes.byref(cb))    # (the proxy's one target: always this logger)
        cb.componentEnvironment = env
        self._ports[env] = weakref.ref(port)
        return cb, env

    def forget(self, env: int) -> None:
        self._ports.pop(env, None)


_FMI2_LOGGING: _Fmi2Logging | None = None     # made with the first FMI 2 port


class FmuLog:
    """What an FMU logged, in bounded memory however long the run: the first ``FIRST`` and the
    last ``LAST`` messages as they were, and a count of every message by its kind — status,
    category and the text with its numbers written ``#`` (``fmi3SetFloat64: knee.kp = # is
    outside its range [#, #]; clamped to #``), so an FMU that warns every step costs a counter,
    not a message a step.
    At most ``KINDS`` kinds are counted one by one (the rest together, as ``other kinds``) and a
    message is kept to ``MAX_CHARS`` characters."""

    FIRST = 10
    LAST = 20
    KINDS = 100
    MAX_CHARS = 2000

    def __init__(self):
        self.n = 0                                  # messages logged
        self.first: list[str] = []
        self._last: deque[str] = deque(maxlen=self.LAST)
        self.kinds: dict[tuple[str, str, str], int] = {}
        self.other_kinds = 0                        # messages of kinds beyond KINDS

    def add(self, status: int, category: str, text: str) -> None:
        if len(text) > self.MAX_CHARS:
            text = f"{text[:self.MAX_CHARS]}… ({len(text)} characters)"
        self.n += 1
        if len(self.first) < self.FIRST:
            self.first.append(text)
        else:
            self._last.append(text)
        key = (_STATUS.get(status, str(status)), category, _NUMBER.sub("#", text))
        count = self.kinds.get(key)
        if count is not None:
            self.kinds[key] = count + 1
        elif len(self.kinds) < self.KINDS:
            self.kinds[key] = 1
        else:
            self.other_kinds += 1

    def __len__(self) -> int:
        return self.n

    @property
    def last(self) -> str | None:
        """The latest message (None: nothing logged)."""
        return self._last[-1] if self._last else self.first[-1] if self.first else None

    def tail(self) -> str:
        """'; the FMU logged: <latest message>' for an error message ('' when it logged none)."""
        return f"; the FMU logged: {self.last}" if self.n else ""

    def summary(self) -> dict:
        """For summary.json: how many messages, how many of them not kept, the kept ones, and
        the count of each kind (most frequent first)."""
        kinds = [{"status": st, "category": cat, "message": msg, "count": c}
                 for (st, cat, msg), c in sorted(self.kinds.items(), key=lambda kv: -kv[1])]
        if self.other_kinds:
            kinds.append({"status": None, "category": None, "message": "other kinds",
                          "count": self.other_kinds})
        return {"messages": self.n, "not_kept": self.n - len(self.first) - len(self._last),
                "first": list(self.first), "last": list(self._last), "kinds": kinds}


class _Group:
    """Variables of one FMI type in one direction: value references and a value buffer."""

    def __init__(self, fmi3: bool, kind: str, vrs, dll, component, setter: bool):
        self.n = len(vrs)
        self.vr = (ctypes.c_uint32 * self.n)(*vrs)
        if kind == "real":
            self.ctype = ctypes.c_double
            fname = "Float64" if fmi3 else "Real"
        elif kind == "int":
            self.ctype = ctypes.c_int32
            fname = "Int32" if fmi3 else "Integer"
        else:
            self.ctype = ctypes.c_bool if fmi3 else ctypes.c_int32
            fname = "Boolean"
        self.buf = (self.ctype * self.n)()
        # a numpy view of the buffer (FMI 3 Booleans too: one byte each, numpy's bool)
        self.view = np.ctypeslib.as_array(self.buf) if kind != "bool" or not fmi3 else \
            np.frombuffer(self.buf, dtype=np.bool_)
        self.is_bool = kind == "bool" and fmi3   # (FMI 2 Booleans are int32: as the integers)
        self.bool_var = kind == "bool"
        prefix = "fmi3" if fmi3 else "fmi2"
        fn = getattr(dll, f"{prefix}{'Set' if setter else 'Get'}{fname}")
        fn.restype = ctypes.c_int
        self.name = f"{prefix}{'Set' if setter else 'Get'}{fname}"
        # every argument made once: a call is one ctypes call, no conversions
        n = ctypes.c_size_t(self.n)
        self.args = (component, self.vr, n, self.buf, n) if fmi3 else \
            (component, self.vr, n, self.buf)
        self.fn = fn

    def call(self) -> int:
        return self.fn(*self.args)


class _CGroup(ctypes.Structure):     # m03_group of native/m03_frame.c
    _fields_ = [("fn", ctypes.c_void_p), ("vr", ctypes.c_void_p), ("n", ctypes.c_size_t),
                ("buf", ctypes.c_void_p), ("idx", ctypes.c_void_p), ("kind", ctypes.c_int)]


class _CFmu(ctypes.Structure):       # m03_fmu of native/m03_frame.c
    _fields_ = [("fmi3", ctypes.c_int), ("instance", ctypes.c_void_p), ("do_step", ctypes.c_void_p),
                ("n_in", ctypes.c_int), ("n_out", ctypes.c_int), ("inputs", ctypes.c_void_p),
                ("outputs", ctypes.c_void_p), ("flags", ctypes.c_bool * 3), ("last", ctypes.c_double)]


class _Native:
    """The per-step calls of one FmuPort in the compiled library (``native/m03_frame.c``): the
    same FMI functions on the same buffers, one ctypes call per input latch and per step."""

    def __init__(self, port: "FmuPort"):
        from . import native
        self.set_inputs = native.fmu_set_inputs
        self.step_read = native.fmu_step_read
        self._keep = []
        self.inputs_ok = all(g.ctype is ctypes.c_double or g.is_bool for _s, g in port.inputs)

        def groups(pairs, n_total):
            arr = (_CGroup * max(len(pairs), 1))()
            for k, (sel, g) in enumerate(pairs):
                idx = list(range(n_total))[sel] if isinstance(sel, slice) else sel.tolist()
                ia = (ctypes.c_int64 * len(idx))(*idx)
                self._keep.append(ia)
                arr[k] = _CGroup(ctypes.cast(g.fn, ctypes.c_void_p).value, ctypes.addressof(g.vr),
                                 g.n, ctypes.addressof(g.buf), ctypes.addressof(ia),
                                 0 if g.ctype is ctypes.c_double else 1 if g.is_bool else 2)
            self._keep.append(arr)
            return ctypes.addressof(arr)

        inst = port._comp.value if isinstance(port._comp, ctypes.c_void_p) else port._comp
        self.fmu = _CFmu(1 if port.fmi3 else 0, inst, ctypes.cast(port._dostep, ctypes.c_void_p).value,
                         len(port.inputs), len(port.outputs), groups(port.inputs, port.n_in),
                         groups(port.outputs, port.n_out))
        self.ref = ctypes.addressof(self.fmu)
        self.failed = ctypes.c_int(0)
        self.failed_ref = ctypes.addressof(self.failed)
        self._last = [(None, 0), (None, 0)]  # per direction: the last array given, its address

    def address(self, a: np.ndarray, n: int, direction: int) -> int | None:
        """The data address of a float64 vector of n values (None: not usable as it is)."""
        last, addr = self._last[direction]
        if a is last:
            return addr
        if type(a) is not np.ndarray or a.dtype != np.float64 or a.shape != (n,):
            return None
        flags = a.flags
        if not (flags.c_contiguous and flags.aligned) or (direction == 1 and not flags.writeable):
            return None                                    # (outputs are written into)
        self._last[direction] = (a, a.ctypes.data)
        return self._last[direction][1]


class FmuPort:
    """An instantiated, initialised FMU. ``inputs`` / ``outputs`` are lists of (name, vr, type);
    values cross as float64 numpy arrays in those orders.

    ``log_categories``: the FMU's debug logging, None off (it logs what it logs regardless,
    usually its errors), [] every category, or those named (checked against the model
    description beforehand: :func:`can_emulator.wiring.log_categories`). ``log_file``: an open
    text file that gets :meth:`log_line` of every message, written through at once (opened
    line-buffered, a master that crashes in the FMU keeps every message before)."""

    def __init__(self, path: Path, inputs, outputs, start=(), step: float = 1e-3,
                 start_time: float = 0.0, stop_time: float | None = None,
                 instance_name: str = "cosim", log_categories: list[str] | None = None,
                 log_file=None):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave

        self.path = Path(path)
        self.md = read_model_description(str(self.path))
        if self.md.coSimulation is None:
            raise FmuError(f"{self.path}: not a Co-Simulation FMU")
        self.fmi3 = self.md.fmiVersion.startswith("3")
        self._unzip = extract(str(self.path))
        self.log = FmuLog()
        self._ref_names: dict | None = None   # FMI 2 log messages' variable references
        cls = FMU3Slave if self.fmi3 else FMU2Slave
        kwargs = dict(guid=self.md.guid, unzipDirectory=self._unzip,
                      modelIdentifier=self.md.coSimulation.modelIdentifier,
                      instanceName=instance_name)
        self.slave = cls(**kwargs)
        self.time = float(start_time)       # (the time of the messages logged from here on)
        self.log_file = log_file
        self.log_file_error: str | None = None   # why log_file stopped being written
        self.debug_logging = log_categories is not None

        logging_on = log_categories == []     # every category from the start (see above)
        self._fmi2_env = None
        if self.fmi3:
            # (fmpy passes (instanceEnvironment, status, category, message))
            self.slave.instantiate(loggingOn=logging_on,
                                   logMessage=lambda _env, *msg: self._on_message(*msg))
        else:
            global _FMI2_LOGGING
            if _FMI2_LOGGING is None:
                _FMI2_LOGGING = _Fmi2Logging()
            # (the structure must outlive the instance: kept by the port)
            self._callbacks, self._fmi2_env = _FMI2_LOGGING.callbacks(self)
            self.slave.instantiate(loggingOn=logging_on, callbacks=self._callbacks)
        self.step_size = float(step)
        what = "switching its debug logging on"
        try:
            if log_categories is not None:
                self._set_debug_logging(log_categories)
            what = "setting the start values"
            for vr, typ, value in start:
                self._set_one(vr, typ, value)
            what = "initialisation"
            if self.fmi3:
                self.slave.enterInitializationMode(startTime=start_time, stopTime=stop_time)
            else:
                self.slave.setupExperiment(startTime=start_time, stopTime=stop_time)
                self.slave.enterInitializationMode()
            self.slave.exitInitializationMode()
        except FmuError:
            raise
        except Exception as exc:   # fmpy raises its own exception type for a failed call
            raise FmuError(f"{self.path.name}: {what} failed ({exc}){self._logged()}") from None
        dll, comp = self.slave.dll, self.slave.component
        self._dostep = dll.fmi3DoStep if self.fmi3 else dll.fmi2DoStep
        self._dostep.restype = ctypes.c_int
        self._comp = comp
        # doStep's arguments made once (the time and step are updated in place)
        self._t_arg = ctypes.c_double(self.time)
        self._h_arg = ctypes.c_double(self.step_size)
        if self.fmi3:
            self._b = [ctypes.c_bool() for _ in range(3)]
            self._last = ctypes.c_double()
            self._step_args = (comp, self._t_arg, self._h_arg, ctypes.c_bool(True),
                               *(ctypes.byref(b) for b in self._b), ctypes.byref(self._last))
        else:
            self._step_args = (comp, self._t_arg, self._h_arg, ctypes.c_int(1))
        self.inputs = _split(inputs, self.fmi3, dll, comp, setter=True)
        self.outputs = _split(outputs, self.fmi3, dll, comp, setter=False)
        # per input group: its indices into the value vector and how a value is converted
        n_in = len(inputs)
        self._in_names = [name for name, _vr, _typ in inputs]
        self._in = [(g, list(range(n_in))[sel] if isinstance(sel, slice) else sel.tolist(),
                     bool if g.is_bool else None if g.ctype is ctypes.c_double
                     else _fmi2_boolean if g.bool_var else self._int32)
                    for sel, g in self.inputs]
        self.n_in = sum(g.n for _idx, g in self.inputs)
        self.n_out = sum(g.n for _idx, g in self.outputs)
        self._native = _Native(self)

    def _on_message(self, status, category, text) -> None:
        """A message the FMU logged: into the port's bounded log and its log file."""
        text, category = ("" if v is None else v.decode(errors="replace")
                          if isinstance(v, bytes) else str(v) for v in (text, category))
        if not self.fmi3 and "#" in text:
            text = self._fmi2_variable_names(text)
        self.log.add(status, category, text)
        if self.log_file is not None:
            try:
                self.log_file.write(self.log_line(status, category, text))
            except (OSError, ValueError) as exc:   # (disk full; a file closed too early)
                self.log_file, self.log_file_error = None, f"{type(exc).__name__}: {exc}"

    def _fmi2_variable_names(self, text: str) -> str:
        """An FMI 2 message with its variable references (#r12#) written as the variables'
        names (a reference to no variable is left as it is)."""
        names = self._ref_names
        if names is None:     # (made at the first such message)
            names = self._ref_names = {(_FMI2_REF_TYPE.get(v.type), v.valueReference): v.name
                                       for v in self.md.modelVariables}

        def name(m: re.Match) -> str:
            if m.group(0) == "##":
                return "#"
            return names.get((m.group(1), int(m.group(2))), m.group(0))
        return _FMI2_VARIABLE_REF.sub(name, text)

    # -- per step --------------------------------------------------------------------------------
    def set_inputs(self, values) -> None:
        """Write every input (the order given at construction); ``values`` a float64 array or
        a sequence of floats."""
        nat = self._native
        if nat.inputs_ok:
            addr = nat.address(values, self.n_in, 0)
            if addr is not None:       # the compiled path: one call for every group
                status = nat.set_inputs(nat.ref, addr, nat.failed_ref)
                if status:
                    self.raise_set_inputs_error(status, nat.failed.value)
                return
        vals = values.tolist() if isinstance(values, np.ndarray) else values
        check = self._check
        for g, idx, conv in self._in:
            # (a list into the ctypes buffer: cheaper than numpy for a few dozen values)
            if conv is None:
                g.buf[:] = [vals[i] for i in idx]
            elif conv is bool:    # an FMI 3 Boolean is true for a value above 0.5
                g.buf[:] = [vals[i] > 0.5 for i in idx]
            else:                 # FMI 2 Booleans (int32) the same; integers rounded, checked
                g.buf[:] = [conv(vals[i], i) for i in idx]
            status = g.fn(*g.args)
            if status & ~1:       # not OK (0) or Warning (1)
                check(status, g.name)

    def _int32(self, value: float, i: int) -> int:
        """An integer input's value: the nearest whole number (a scaled quantity such as
        0.7 / 0.1 = 6.999999999999999 is meant as 7); NaN, infinities and values outside Int32
        are an error naming the variable, not a wrapped or saturated number."""
        if not -2147483648.5 < value < 2147483647.5:       # (False for NaN too)
            raise FmuError(f"{self.path.name}: input {self._in_names[i]} = {value!r} at "
                           f"t = {self.time:.6f} s is not an Int32 value")
        return round(value)

    def read(self, out: np.ndarray) -> np.ndarray:
        """Read every output into ``out`` (the order given at construction)."""
        for sel, g in self.outputs:
            status = g.fn(*g.args)
            if status & ~1:       # not OK (0) or Warning (1)
                self._check(status, g.name)
            out[sel] = g.view
        return out

    def step(self, h: float) -> None:
        """One doStep of ``h`` seconds from the FMU's current time."""
        self._t_arg.value = self.time
        if h != self._h_arg.value:
            self._h_arg.value = h
        status = self._dostep(*self._step_args)
        if status & ~1:           # not OK (0) or Warning (1)
            self._check(status, "doStep", h)
        self.time += h

    def step_read(self, h: float, out: np.ndarray) -> np.ndarray:
        """:meth:`step`, then :meth:`read` into ``out``: the same calls, compiled (one ctypes
        call) when ``out`` is a float64 vector of the outputs."""
        nat = self._native
        addr = nat.address(out, self.n_out, 1)
        if addr is None:
            self.step(h)
            return self.read(out)
        status = nat.step_read(nat.ref, self.time, h, addr, nat.failed_ref)
        if status:
            self.raise_step_error(status, h, nat.failed.value)
        self.time += h
        return out

    def raise_step_error(self, status: int, h: float, failed: int) -> None:
        """The FmuError of the native step of ``h`` s that returned ``status`` (not OK or
        Warning): its doStep failed (``failed`` < 0), or the getter of output group ``failed``
        after the step was made (the error's time is then the step's end)."""
        if failed < 0:
            self._check(status, "doStep", h)
        self.time += h
        self._check(status, self.outputs[failed][1].name)

    def raise_set_inputs_error(self, status: int, failed: int) -> None:
        """The FmuError of the native input latch that returned ``status``: the setter of input
        group ``failed``."""
        self._check(status, self.inputs[failed][1].name)

    def _check(self, status: int, what: str, h: float | None = None) -> None:
        if status in (0, 1):      # OK, Warning
            return
        step = f" of {h:g} s" if h is not None else ""
        raise FmuError(f"{self.path.name}: {what}{step} at t = {self.time:.6f} s returned "
                       f"{_STATUS.get(status, status)}{self._logged()}")

    def _logged(self) -> str:
        """What a failed call's error adds: the FMU's latest message, or, when it logged none
        with its debug logging off, how to switch it on (some FMUs, pythonfmu's among them, log
        even their errors only then)."""
        if self.log.n or self.debug_logging:
            return self.log.tail()
        return ("; the FMU logged nothing (its debug logging was off: the wiring's [fmu] log = "
                "true, or m03 cosim --fmu-log, switches it on)")

    def _set_debug_logging(self, categories: list[str]) -> None:
        """Debug logging on for ``categories`` only, or for every category when none are named
        (the instance was made with ``loggingOn`` false, or true for every category).

        Only these: every category off, then those on (FMI 3's sequence: its call switches only
        the categories it names; FMI 2 leaves that open, and the same sequence is valid there).
        Every category: nCategories = 0 with a NULL list, which FMI 3 requires (fmpy's
        ``setDebugLogging`` would pass an empty array, so its wrapped function is called)."""
        s = self.slave
        set_debug_logging = s.fmi3SetDebugLogging if self.fmi3 else s.fmi2SetDebugLogging
        if categories:
            set_debug_logging(s.component, False, 0, None)
            names = (ctypes.c_char_p * len(categories))(*(c.encode() for c in categories))
            set_debug_logging(s.component, True, len(categories), names)
        else:
            set_debug_logging(s.component, True, 0, None)

    def log_line(self, status: int, category: str, text: str) -> str:
        """One message as a line of the log file: the FMU's time (the communication point the
        call started from: a doStep's start), status, category and text, tab-separated, the
        text's tabs and line breaks escaped (see LOG_FILE_HEADER)."""
        return (f"{self.time:.9f}\t{_STATUS.get(status, status)}\t{category.translate(_ESCAPES)}"
                f"\t{text.translate(_ESCAPES)}\n")

    def _set_one(self, vr: int, typ: str, value) -> None:
        s = self.slave
        if typ in _REAL:
            (s.setFloat64 if self.fmi3 else s.setReal)([vr], [float(value)])
        elif typ in _INT:
            (s.setInt32 if self.fmi3 else s.setInteger)([vr], [int(value)])
        elif typ == "Boolean":
            s.setBoolean([vr], [bool(value)])
        elif typ == "String":
            s.setString([vr], [str(value)])
        else:
            raise FmuError(f"{self.path.name}: cannot set a variable of type {typ}")

    def close(self) -> None:
        """Terminate and free the instance (errors while terminating are ignored: the run's
        data are already recorded), then remove the extracted files."""
        try:
            self.slave.terminate()
        except Exception:   # noqa: BLE001 - a failed FMU may refuse terminate
            pass
        try:
            self.slave.freeInstance()
        except Exception:   # noqa: BLE001
            pass
        if self._fmi2_env is not None:
            _FMI2_LOGGING.forget(self._fmi2_env)   # (its messages, if any come, go to fmpy's)
        shutil.rmtree(self._unzip, ignore_errors=True)


def _split(variables, fmi3: bool, dll, comp, setter: bool):
    """Group (name, vr, type) by FMI type: [(indices into the value vector, _Group)]."""
    kinds: dict[str, list[int]] = {}
    for i, (_name, _vr, typ) in enumerate(variables):
        kind = "real" if typ in _REAL else "int" if typ in _INT else "bool" if typ == "Boolean" \
            else None
        if kind is None:
            raise FmuError(f"variable {_name!r} has FMI type {typ}, which cannot carry a number")
        kinds.setdefault(kind, []).append(i)
    groups = []
    for kind, idx in kinds.items():
        vrs = [variables[i][1] for i in idx]
        # a contiguous run of indices as a slice (a view, not a gather: the per-step path)
        sel = (slice(idx[0], idx[-1] + 1) if idx == list(range(idx[0], idx[-1] + 1))
               else np.array(idx, dtype=np.intp))
        groups.append((sel, _Group(fmi3, kind, vrs, dll, comp, setter)))
    return groups
