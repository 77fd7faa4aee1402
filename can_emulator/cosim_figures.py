"""Figures of a co-simulation run folder (matplotlib, object API, no pyplot state).

Always: each motor's commanded vs measured angle (``tracking.png``), the bus timeline (every
frame at its end of frame, by CAN ID) and the command→reply latency histogram (``bus.png``).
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
    # the bus: timeline by ID and latency histogram
    if len(sim.timeline_t):
        fig, (ax1, ax2) = _figure(rows=2, height=3.2)
        tt = np.frombuffer(sim.timeline_t, dtype=np.int64) * 1e-9
        ids = np.frombuffer(sim.timeline_id, dtype=np.int64)
        ax1.scatter(tt, ids, s=1, marker="|")
        ax1.set_xlabel("end of frame [s]")
        ax1.set_ylabel("CAN ID")
        from .cosim import TIMELINE_FRAMES
        first = "the first " if len(tt) >= TIMELINE_FRAMES else ""
        ax1.set_title(f"Bus timeline ({first}{len(tt)} frames)")
        ax1.grid(True, alpha=0.3)
        lat = np.frombuffer(sim.latency_samples(), dtype=np.int64) * 1e-6
        if lat.size:
            ax2.hist(lat, bins=60)
        ax2.set_xlabel("command end of frame -> reply end of frame [ms]")
        ax2.set_ylabel("replies")
        ax2.set_title("Command -> reply latency")
        ax2.grid(True, alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "bus.png", dpi=100)
        files.append("bus.png")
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
