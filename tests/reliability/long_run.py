"""Reliability figure 1: a long lockstep squat co-simulation with its memory measured.

The `make demo` wiring (M03 FMU at 1 ms, six AK80-9 nodes, four joint encoders and the IMU at
500 Hz on the lockstep bus, ``python -m m03_ctrl --task squat --repeat`` at 200 Hz in its own
process), run for ``--duration`` simulated seconds (default 3600: the squat-stand cycle, 5.5 s,
back to back). Every ``--sample-every`` simulated seconds an event on the bus's own clock
(``BusModel.call_at``) reads the resident set size (``VmRSS`` of ``/proc/PID/status``) of this
process — the master: bus model, nodes, FMU — and of the controller process, and appends it to
``memory.jsonl`` in the run folder (flushed: a run cut short keeps its samples).

At the end ``memory.json`` has, per process, the least-squares slope of RSS against simulated
time over the samples after ``--warmup`` (bounded buffers — the latency reservoirs of 1,000,000
samples, the bus figure's first 200,000 frames — fill during the first minutes), with its
standard error and the growth over the fitted span; the run's summary is ``summary.json``.

Usage: python tests/reliability/long_run.py [--duration S] [--sample-every S] [--warmup S]
                                            [--out DIR] [--fmu-dir DIR]
       python tests/reliability/long_run.py --analyse RUN [--warmup S]   (the figures from a
       run folder's memory.jsonl, also of a run still going or cut short)
(`make reliability` = the full hour; run it under ``nice``: about one wall hour per simulated hour.)
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
WIRING = ROOT / "can_emulator" / "wirings" / "m03.toml"

CONTROLLER = ["{python}", "-m", "m03_ctrl", "--interface", "{interface}", "--channel", "{channel}",
              "--config", "m03", "--task", "squat", "--repeat", "--duration", "{duration}",
              "--log", "{log}"]


def rss_kib(pid: int | str = "self") -> int | None:
    """VmRSS of a process in KiB (None when it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def fit_slope(t: list[float], y: list[float]) -> dict:
    """Ordinary least squares y = a + b t: slope b, its standard error, and n.

    The standard error is the textbook one (residual variance / sum of squared deviations of t);
    with fewer than three points it is not defined (None)."""
    n = len(t)
    if n < 2:
        raise ValueError(f"a slope needs at least 2 samples, got {n}")
    mt, my = sum(t) / n, sum(y) / n
    sxx = sum((x - mt) ** 2 for x in t)
    if sxx == 0:
        raise ValueError("all samples at the same time: no slope")
    b = sum((x - mt) * (v - my) for x, v in zip(t, y)) / sxx
    a = my - b * mt
    se = None
    if n > 2:
        rss = sum((v - a - b * x) ** 2 for x, v in zip(t, y))
        se = math.sqrt(rss / (n - 2) / sxx)
    return {"slope": b, "stderr": se, "intercept": a, "n": n}


def memory_figures(samples: list[dict], warmup: float) -> dict:
    """Per process (master, controller): slope of RSS vs simulated time after ``warmup`` in
    KiB per simulated hour with its standard error, the first/last/max RSS in MiB."""
    res = {"warmup_s": warmup}
    for who in ("master", "controller"):
        pts = [(s["t"], s[f"{who}_rss_kib"]) for s in samples
               if s["t"] >= warmup and s.get(f"{who}_rss_kib") is not None]
        allv = [s[f"{who}_rss_kib"] for s in samples if s.get(f"{who}_rss_kib") is not None]
        if len(pts) < 3:
            res[who] = {"samples": len(pts), "note": "too few samples after the warm-up"}
            continue
        f = fit_slope([p[0] for p in pts], [float(p[1]) for p in pts])
        span = pts[-1][0] - pts[0][0]
        res[who] = {
            "samples": f["n"],
            "fit_from_s": pts[0][0], "fit_to_s": pts[-1][0],
            "slope_kib_per_h": f["slope"] * 3600,
            "slope_stderr_kib_per_h": f["stderr"] * 3600,
            "growth_over_fit_kib": f["slope"] * span,
            "rss_first_mib": allv[0] / 1024, "rss_after_warmup_mib": pts[0][1] / 1024,
            "rss_last_mib": allv[-1] / 1024, "rss_max_mib": max(allv) / 1024,
        }
    return res


def load_samples(run_dir: Path) -> list[dict]:
    """The samples of a run folder's ``memory.jsonl`` (a last line cut by a kill is skipped)."""
    out = []
    for line in (Path(run_dir) / "memory.jsonl").read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out


def _print_memory(m: dict) -> None:
    for who in ("master", "controller"):
        r = m.get(who, {})
        if "slope_kib_per_h" in r:
            print(f"  {who}: RSS {r['rss_after_warmup_mib']:.1f} -> {r['rss_last_mib']:.1f} MiB "
                  f"(max {r['rss_max_mib']:.1f}); slope over {r['fit_from_s']:g}-"
                  f"{r['fit_to_s']:g} s: {r['slope_kib_per_h']:.0f} +- "
                  f"{r['slope_stderr_kib_per_h']:.0f} KiB per simulated hour "
                  f"({r['samples']} samples)")
        else:
            print(f"  {who}: {r}")


def run(duration: float, sample_every: float, warmup: float, out: Path, fmu: Path,
        record_every: int = 100, seed: int = 0) -> dict:
    """One long run; returns {"summary": ..., "memory": ...} (also written to ``out``)."""
    from can_emulator.cosim import CoSimulation, RunOptions
    from can_emulator.wiring import load_wiring

    bound = load_wiring(WIRING).bind(fmu_path=fmu)
    out = Path(out).resolve()
    values = dict(channel=bound.bus.get("channel") or "m03", interface="can_emulator",
                  duration=f"{duration:g}", log=str(out / "controller.csv"), run=str(out),
                  seed=str(seed), python=sys.executable)
    command = [part.format(**values) for part in CONTROLLER]
    opts = RunOptions(out=out, duration=duration, controller=command, progress=False,
                      figures=False, seed=seed, record_every=record_every)
    samples: list[dict] = []
    wall0 = time.monotonic()

    class Sampled(CoSimulation):
        def _build(self, sock_dir):
            super()._build(sock_dir)
            self._mem = open(out / "memory.jsonl", "w")
            self.model.call_at(0, self._sample)

        def _sample(self, t_ns):
            pid = self.participants.get("controller", {}).get("pid")
            s = {"t": t_ns / 1e9, "wall_s": time.monotonic() - wall0,
                 "master_rss_kib": rss_kib(), "controller_rss_kib": rss_kib(pid) if pid else None}
            samples.append(s)
            self._mem.write(json.dumps(s) + "\n")
            self._mem.flush()
            nxt = t_ns + int(round(sample_every * 1e9))
            if nxt <= self.n_steps * self.h_ns and not self.steps_done:
                self.model.call_at(nxt, self._sample)

    sim = Sampled(bound, fmu, opts)
    summary = sim.run()
    sim._mem.close()
    mem = memory_figures(samples, warmup)
    mem.update(simulated_time_s=summary["simulated_time_s"], wall_time_s=summary["wall_time_s"],
               status=summary["status"], reason=summary["reason"], frames=summary["frames"],
               loadavg=Path("/proc/loadavg").read_text().split()[:3])
    (out / "memory.json").write_text(json.dumps(mem, indent=1))
    return {"summary": summary, "memory": mem}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="simulated s (default 3600)")
    ap.add_argument("--sample-every", type=float, default=60.0,
                    help="simulated s between RSS samples (default 60)")
    ap.add_argument("--warmup", type=float, default=None,
                    help="simulated s left out of the fit (default: a quarter of the run)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "reliability")
    ap.add_argument("--fmu-dir", type=Path, default=Path(os.environ.get("M03_FMU_DIR",
                                                                         ROOT / "build" / "fmu")))
    ap.add_argument("--record-every", type=int, default=100,
                    help="signals: a row every N master steps (default 100: 0.1 s)")
    ap.add_argument("--analyse", type=Path, default=None, metavar="RUN",
                    help="only compute the figures from RUN/memory.jsonl")
    args = ap.parse_args(argv)
    if args.analyse is not None:
        samples = load_samples(args.analyse)
        if not samples:
            print(f"long_run: no samples in {args.analyse / 'memory.jsonl'}", file=sys.stderr)
            return 2
        span = samples[-1]["t"]
        warmup = args.warmup if args.warmup is not None else span / 4
        m = memory_figures(samples, warmup)
        print(f"long_run: {len(samples)} samples to {span:g} s simulated "
              f"({samples[-1]['wall_s']:.0f} s wall); load average now "
              f"{' '.join(Path('/proc/loadavg').read_text().split()[:3])}")
        _print_memory(m)
        return 0
    warmup = args.warmup if args.warmup is not None else args.duration / 4
    fmu = args.fmu_dir / "m03_fmi3.fmu"
    if not fmu.is_file():
        print(f"long_run: FMU not found: {fmu} (make fmu)", file=sys.stderr)
        return 2
    res = run(args.duration, args.sample_every, warmup, args.out, fmu, args.record_every)
    s, m = res["summary"], res["memory"]
    print(f"long_run: {s['status']}" + (f" ({s['reason']})" if s.get("reason") else ""))
    print(f"  simulated {s['simulated_time_s']:.1f} s in {s['wall_time_s']:.1f} s wall, "
          f"{s['frames']} frames; load average at the end {' '.join(m['loadavg'])}")
    _print_memory(m)
    print(f"  run folder: {args.out}")
    return 0 if s["status"] == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
