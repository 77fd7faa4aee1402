"""Helpers for the controller tests: a lockstep bus server in a thread, emulated motors (and
sensor stand-ins) in a node-runner thread of the test process, and ``python -m m03_ctrl`` as its
own OS process on the same channel (socket directory passed through $M03_CAN_DIR)."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import can
from can_bus_helpers import bus_server, join

from can_emulator.ak_node import AkNode, AkNodeConfig
from can_emulator.node_runner import NodeRunner, build_sensor_nodes
from can_emulator.tiny_plant import TinyPlant

ROOT = Path(__file__).resolve().parents[1]


def controller_cmd(channel: str, *args: str) -> list[str]:
    return [sys.executable, "-m", "m03_ctrl", "--interface", "can_emulator", "--channel",
            channel, *args]


def motor_nodes(ids, ranges=None, plants=None, **config):
    """AkNodes with TinyPlants; ``ranges`` {id: MitRanges or name} (default AK80-9)."""
    plants = plants or {i: TinyPlant() for i in ids}
    nodes = [AkNode(AkNodeConfig(motor_id=i, ranges=(ranges or {}).get(i, "AK80-9"), **config),
                    plants[i]) for i in ids]
    return nodes, plants


class Run:
    """Result of one controller run: exit code, stdout/stderr, the log rows and the summary."""

    def __init__(self, proc: subprocess.CompletedProcess, log: Path | None):
        self.code, self.out, self.err = proc.returncode, proc.stdout, proc.stderr
        self.log_path = log
        self.rows = []
        if log is not None and log.exists():
            with open(log, newline="") as f:
                self.rows = list(csv.DictReader(f))
        lines = [ln for ln in self.out.strip().splitlines() if ln.startswith("{")]
        self.summary = json.loads(lines[-1]) if lines else None

    def col(self, name: str) -> list[float]:
        return [float(r[name]) if r[name] != "" else float("nan") for r in self.rows]


@contextmanager
def lockstep_bus():
    """A lockstep server that waits for 2 members (nodes + controller) before time moves."""
    with bus_server("lockstep", start_members=2) as srv:
        yield srv


def run_controller(srv, nodes, args, log: Path | None, extra_nodes=(), during=None,
                   timeout=300.0) -> Run:
    """Serve ``nodes`` in a thread on ``srv`` and run the controller process to its end.
    ``during(proc, runner, node_bus)`` runs (in this thread) while the process runs."""
    # one member for all nodes: 6 replies and 6 sensor frames can be due at once, more than
    # the default transmit queue of 10 frames holds
    node_bus = join(srv, name="nodes", tx_queue_len=64)
    runner = NodeRunner(node_bus, list(nodes) + list(extra_nodes)).start()
    env = dict(os.environ, M03_CAN_DIR=srv.config.socket_dir)
    cmd = controller_cmd(srv.config.channel, *args, *(["--log", str(log)] if log else []))
    stopped = False
    try:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, cwd=ROOT)
        try:
            if during is not None:
                stopped = during(proc, runner, node_bus)
            out, err = proc.communicate(timeout=timeout)
        except BaseException:
            proc.kill()
            proc.communicate()
            raise
    finally:
        if not stopped:
            runner.stop()
            node_bus.shutdown()
    return Run(subprocess.CompletedProcess(cmd, proc.returncode, out, err), log)


def wait_rows(log: Path, n: int, proc, timeout: float = 120.0) -> None:
    """Wait (wall clock, generously) until the controller's log has ``n`` data rows."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if log.exists() and log.read_text().count("\n") > n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"controller ended early: {proc.communicate()}")
        time.sleep(0.02)
    raise AssertionError(f"log {log} did not reach {n} rows")


class At:
    """A pseudo-node that calls ``action(now)`` once at bus time ``t`` (in the runner thread, so
    lockstep runs stay deterministic)."""

    def __init__(self, t: float, action):
        self.t, self.action, self.done = t, action, False

    def attach(self, send):
        pass

    def handle(self, msg, now):
        pass

    def next_deadline(self):
        return None if self.done else self.t

    def poll(self, now):
        if not self.done and now >= self.t:
            self.done = True
            self.action(now)


class Silenced:
    """Wraps a node: from bus time ``t_off`` on it hears nothing (so it sends no replies)."""

    def __init__(self, node, t_off: float):
        self.node, self.t_off = node, t_off

    def __getattr__(self, name):
        return getattr(self.node, name)

    def handle(self, msg, now):
        if now < self.t_off:
            self.node.handle(msg, now)


def m03_sensor_nodes(plants):
    return build_sensor_nodes(plants, "knee_l=2,ankle_l=3,knee_r=5,ankle_r=6")
