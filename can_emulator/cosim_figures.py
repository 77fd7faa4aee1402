"""Figures of a co-simulation run folder (matplotlib, object API, no pyplot state).

Always: each motor's commanded vs measured angle (``tracking.png``) and the bus (``bus.png``,
read from the run's ``can.log``): one control period frame by frame, start of frame to end of
frame, on a row per sender and frame (as a logic analyser shows it); the bus load of every
control period over the run; the command→reply latency histogram.
Plus the wiring's own ``[[figure]]`` tables: any recorded signals, selected by name patterns
(``fnmatch``), optionally with derived signals ``scale * (a - b)`` — so a plant's own views (the
M03 wiring's knee errors, cable tensions, base height, contact forces) need no plant knowledge here.
"""
from __future__ import annotations

import fnmatch
from pathlib import Path

import numpy as np


def _figure(width=9.0, height=4.5, rows=1):
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width, height * rows))
    axes = [fig.add_subplot(rows, 1, i + 1) for i in range(rows)]
    return fig, axes


def write_figures(out: Path, sim) -> list[str]:
    """Write the run's figures into ``out``; returns their file names."""
    from .cosim import load_signals
    sig = load_signals(out)
    t = sig["time"]
    files = []
    # tracking: commanded position vs motor angle, per motor (SI at the output shaft)
    ports = [p for p in sim.motors if "p_des" in p.binding.command and "q" in p.binding.state]
    if ports:
        fig, axes = _figure(rows=min(len(ports), 6), height=1.8)
        for ax, port in zip(axes, ports):
            mb = port.binding
            q = mb.state["q"].from_fmu(sig[mb.state["q"].name])
            ax.plot(t, mb.command["p_des"].from_fmu(sig[mb.command["p_des"].name]), lw=1,
                    label=f"{mb.name} p_des")
            ax.plot(t, q, lw=1, label=f"{mb.name} q")
            ax.set_ylabel("rad")
            ax.legend(fontsize=7, loc="upper right")
            ax.grid(True, alpha=0.3)
        axes[-1].set_xlabel("time [s]")
        axes[0].set_title("Motor tracking: MIT position command vs output-shaft angle")
        fig.tight_layout()
        fig.savefig(out / "tracking.png", dpi=100)
        files.append("tracking.png")
    # the bus, from the run's own CAN log: one control period frame by frame, the load over the run,
    # the command->reply latencies
    if (out / "can.log").is_file():
        name = bus_figure(out, out / "can.log", sim.config.bitrate, frame_labels(sim),
                          np.frombuffer(sim.latency_samples(), dtype=np.int64))
        if name:
            files.append(name)
    for spec in getattr(sim, "figure_specs", []):
        name = _wiring_figure(out, t, sig, spec)
        if name:
            files.append(name)
    return files


def _wiring_figure(out: Path, t, sig: dict, spec: dict) -> str | None:
    series = {}
    for pattern in spec.get("signals", []):
        for name in fnmatch.filter(sig, pattern):
            series[name] = sig[name]
    for name, d in (spec.get("derived") or {}).items():
        if d["a"] in sig and d["b"] in sig:
            series[name] = d.get("scale", 1.0) * (sig[d["a"]] - sig[d["b"]])
    if not series:
        return None
    fig, (ax,) = _figure()
    for name, y in series.items():
        ax.plot(t, y, lw=1, label=name)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(spec.get("ylabel", ""))
    ax.set_title(spec.get("title", spec["file"]))
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / spec["file"], dpi=100)
    return spec["file"]


def frame_labels(sim) -> dict:
    """What each frame of the run is, for the bus figure: {(CAN ID, first data byte or None):
    label}. Motor commands by their ID, replies (on the reply ID) by the motor ID in their first
    byte, sensor frames by their ID; other frames are labelled by their ID alone."""
    from .sensor_protocol import IMU_ACCEL_ID, IMU_ORIENTATION_ID
    labels = {}
    for port in sim.motors:
        mb = port.binding
        labels[(mb.can_id, None)] = f"{mb.name} command"
        labels[(port.node.config.reply_id, mb.can_id)] = f"{mb.name} reply"
    for e in sim.bound.encoders:
        labels[(e.can_id, None)] = f"encoder {e.joint}"
    if sim.bound.imu is not None:
        labels[(IMU_ORIENTATION_ID, None)] = "IMU orientation"
        labels[(IMU_ACCEL_ID, None)] = "IMU accel"
    return labels


def _command_period(times: np.ndarray, ids: np.ndarray, command_id: int | None) -> float | None:
    """The controller's period (s): the median interval between commands to the first motor
    (None without commands)."""
    t = times[ids == command_id] if command_id is not None else times[:0]
    if len(t) < 3:
        return None
    return float(np.median(np.diff(t)))


FIGURE_FRAMES = 200_000   # frames of the CAN log the bus figure reads (the first ones: ~1 s)


def read_frame_times(can_log: Path, bitrate: int, labels: dict, limit: int | None = None):
    """Start of frame, end of frame (s), arbitration ID and label key of the first ``limit``
    (default :data:`FIGURE_FRAMES`) data and remote frames of a candump-format CAN log whose
    timestamps are end-of-frame times, as the co-simulation's are. The start of a frame is its end
    less its exact bit length up to the end of its EOF field (stuff bits included,
    :mod:`can_emulator.frame_timing`)."""
    import can
    from .bus_model import EOF_TO_BUS_FREE_BITS
    from .frame_timing import message_bits
    limit = FIGURE_FRAMES if limit is None else limit
    eof, sof, ids, keys = [], [], [], []
    with can.LogReader(str(can_log)) as reader:
        for msg in reader:
            if msg.is_error_frame:
                continue
            if len(eof) >= limit:
                break
            bits = message_bits(msg) - EOF_TO_BUS_FREE_BITS
            eof.append(msg.timestamp)
            sof.append(msg.timestamp - bits / bitrate)
            ids.append(msg.arbitration_id)
            key = (msg.arbitration_id, msg.data[0] if len(msg.data) else None)
            keys.append(key if key in labels else (msg.arbitration_id, None))
    return np.array(sof), np.array(eof), np.array(ids, dtype=np.int64), keys


def load_per_window(sof: np.ndarray, eof: np.ndarray, bitrate: int, period: float):
    """The bus load of consecutive windows of ``period`` s from t = 0: (window starts, the
    fraction of each window that frames occupy the bus, start of frame to bus free). Frames do
    not overlap, so the busy time before an instant is that of the frames started before it,
    the last of them only up to that instant."""
    from .bus_model import EOF_TO_BUS_FREE_BITS
    busy = (eof - sof) + EOF_TO_BUS_FREE_BITS / bitrate
    edges = np.arange(0.0, eof[-1] + 2 * period, period)
    last = np.searchsorted(sof, edges, side="right") - 1
    done = np.concatenate(([0.0], np.cumsum(busy)))
    safe = np.maximum(last, 0)
    before = np.where(last >= 0, done[safe] + np.minimum(edges - sof[safe], busy[safe]), 0.0)
    return edges[:-1], np.diff(before) / period


def bus_figure(out: Path, can_log: Path, bitrate: int, labels: dict, latency_ns: np.ndarray,
               file: str = "bus.png") -> str | None:
    """``bus.png`` of a run's CAN log (see :func:`read_frame_times`; a log longer than
    :data:`FIGURE_FRAMES` frames is shown up to there, and the load panel says so)."""
    sof, eof, ids, keys = read_frame_times(can_log, bitrate, labels)
    if not len(eof):
        return None
    truncated = len(eof) >= FIGURE_FRAMES
    # the first motor's command ID (labels keep the wiring's order)
    first_command = next((k[0] for k, v in labels.items()
                          if k[1] is None and v.endswith(" command")), None)
    period = _command_period(eof, ids, first_command) or 0.005
    fig, (ax1, ax2, ax3) = _figure(rows=3, height=3.0)
    # one control period frame by frame: the one that starts with the first motor's command
    # nearest the middle of the run (a quiet stretch does not show the traffic the run is about)
    starts = sof[ids == first_command] if first_command is not None else sof
    if not len(starts):
        starts = sof
    t0 = float(starts[max(0, np.searchsorted(starts, 0.5 * (sof[0] + eof[-1])) - 1)])
    window = (sof >= t0) & (sof < t0 + period)
    rows = {}
    for i in np.flatnonzero(window):
        k = keys[i]
        label = labels.get(k) or f"ID 0x{k[0]:03X}"
        rows.setdefault(label, []).append(((sof[i] - t0) * 1e6, (eof[i] - sof[i]) * 1e6))
    order = sorted(rows, key=lambda r: min(s for s, _d in rows[r]))
    kinds = {"command": "tab:blue", "reply": "tab:orange", "other": "tab:green"}
    for y, label in enumerate(order):
        kind = label.rsplit(" ", 1)[-1]
        ax1.broken_barh(rows[label], (y - 0.4, 0.8), facecolors=kinds.get(kind, kinds["other"]))
    from matplotlib.patches import Patch
    ax1.legend(handles=[Patch(color=c, label=k if k != "other" else "sensor / other")
                        for k, c in kinds.items()], fontsize=7, loc="upper right")
    ax1.set_yticks(range(len(order)), order, fontsize=7)
    ax1.invert_yaxis()
    ax1.set_xlabel(f"time since {t0:.6f} s [µs] (start of frame to end of frame)")
    ax1.set_title(f"One control period on the bus ({period * 1e3:g} ms, "
                  f"{int(window.sum())} frames)")
    ax1.grid(True, axis="x", alpha=0.3)
    edges, load = load_per_window(sof, eof, bitrate, period)
    ax2.step(edges, 100 * load, where="post", lw=1)
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("bus load [%]")
    ax2.set_title(f"Bus load per {period * 1e3:g} ms ({'the first ' if truncated else ''}"
                  f"{len(eof)} frames, highest {100 * load.max():.1f} %)")
    ax2.set_ylim(0, 100)
    ax2.grid(True, alpha=0.3)
    lat = latency_ns * 1e-6
    if lat.size:
        ax3.hist(lat, bins=60)
    ax3.set_xlabel("command end of frame -> reply end of frame [ms]")
    ax3.set_ylabel("replies")
    ax3.set_title("Command -> reply latency")
    ax3.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / file, dpi=100)
    return file
