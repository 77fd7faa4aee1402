"""Helpers for the controller tests: a lockstep bus server in a thread, emulated motors (and
sensor stand-ins) in a node-runner thread of the test process, and ``python -m m03_ctrl`` as its
own OS process on the same channel (socket directory passed through $M03_CAN_DIR)."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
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


def run_controller(srv, nodes, args, log: Path | None, extra_nodes=(), timeout=300.0) -> Run:
    """Serve ``nodes`` in a thread on ``srv`` and run the controller process to its end."""
    # one member for all nodes: 6 replies and 6 sensor frames can be due at once, more than
    # the default transmit queue of 10 frames holds
    node_bus = join(srv, name="nodes", tx_queue_len=64)
    runner = NodeRunner(node_bus, list(nodes) + list(extra_nodes)).start()
    env = dict(os.environ, M03_CAN_DIR=srv.config.socket_dir)
    cmd = controller_cmd(srv.config.channel, *args, *(["--log", str(log)] if log else []))
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout,
                              cwd=ROOT)
    finally:
        runner.stop()
        node_bus.shutdown()
    return Run(proc, log)


def m03_sensor_nodes(plants):
    return build_sensor_nodes(plants, "knee_l=2,ankle_l=3,knee_r=5,ankle_r=6")
