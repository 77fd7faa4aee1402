"""``python -m m03_ctrl``: the robot's controller as its own process, speaking only CAN.

Imports python-can, the standard library and the two stdlib-only codecs
``can_emulator.ak_protocol`` and ``can_emulator.sensor_protocol`` — never the bus server, the
emulator's python-can plugin (python-can itself loads it when ``--interface can_emulator`` is
asked for), the nodes, fmpy or m03_plant. See m03_ctrl/README.md for options, log and exit codes.
"""
from __future__ import annotations

import argparse
import ast
import json
import math
import sys

from . import log as tick_log
from .config import ConfigError, load_config
from .runner import EXIT_CODES, EXIT_ERROR, EXIT_USAGE, ControllerRun, write_summary

PROG = "m03_ctrl"


class _Parser(argparse.ArgumentParser):
    def error(self, message):                       # one line, exit 2 (argparse's code too)
        print(f"{PROG}: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _kwarg(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"--bus-kwargs entry {text!r} is not key=value")
    try:
        v = ast.literal_eval(value)               # numbers, True/False/None, quoted strings
    except (ValueError, SyntaxError):
        v = value                                 # a bare word is a string
    return key, v


def _target(text: str) -> tuple[str | None, float]:
    name, sep, value = text.rpartition("=")
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--target {text!r}: RAD or JOINT=RAD") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"--target {text!r}: not a finite angle")
    return (name if sep else None), x


def _positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (x > 0 and math.isfinite(x)):
        raise argparse.ArgumentTypeError(f"{text!r} must be positive")
    return x


def build_parser() -> argparse.ArgumentParser:
    codes = "; ".join(f"{k} {v}" for k, v in EXIT_CODES.items())
    ap = _Parser(prog=f"python -m {PROG}",
                 description="The controller of M03 as its own process, speaking only CAN "
                             "through python-can (see m03_ctrl/README.md).",
                 epilog=f"exit codes: {codes}")
    ap.add_argument("--interface", default="can_emulator",
                    help="python-can interface (default can_emulator; socketcan, virtual, ...)")
    ap.add_argument("--channel", default="m03", help="bus channel (default m03)")
    ap.add_argument("--bus-kwargs", nargs="*", type=_kwarg, default=[], metavar="K=V",
                    help="extra keyword arguments for can.Bus, e.g. receive_own_messages=True")
    ap.add_argument("--config", default="m03",
                    help="config file, or the name of a shipped one: m03 (default), joint_bench, "
                         "single_motor")
    ap.add_argument("--task", choices=["squat", "hold", "walk"], default="squat",
                    help="squat-stand from the ready pose (default), hold a pose, or walk "
                         "(m03_ctrl/walking.py)")
    ap.add_argument("--velocity", type=float, default=0.15,
                    help="walk: desired COM velocity m/s (default 0.15; negative walks backward)")
    ap.add_argument("--steps", type=int, default=20, help="walk: number of steps (default 20)")
    ap.add_argument("--back-and-forth", action="store_true",
                    help="walk: the first half of the steps forward, the second half backward")
    ap.add_argument("--walk-config", default=None,
                    help="walk: gait/geometry file (default m03_ctrl/gaits/walk.toml)")
    ap.add_argument("--repeat", action="store_true",
                    help="squat: repeat the squat-stand cycle until --duration (or SIGTERM)")
    ap.add_argument("--controller", default="pd",
                    help="the control law (m03_ctrl.control.CONTROLLERS): pd = constant-gain "
                         "joint PD of eqs. 1-2 (default)")
    ap.add_argument("--gain-k", type=float, default=None, metavar="K",
                    help="paper_pd: K_k of eq. 2; virtual_leg: K_l of eq. 22 (paper units, the "
                         "config's [paper] maps them to SI; default its K)")
    ap.add_argument("--gain-d", type=float, default=None, metavar="D",
                    help="paper_pd: D_k; virtual_leg: D_l (paper units; default the config's D)")
    ap.add_argument("--target", action="append", type=_target, default=[], metavar="[JOINT=]RAD",
                    help="hold: target joint angle (all joints, or JOINT=RAD; repeatable); "
                         "default: hold the ready pose")
    ap.add_argument("--move-time", type=_positive, default=1.0,
                    help="hold: seconds to reach --target (one quintic, default 1)")
    ap.add_argument("--period", type=_positive, default=None,
                    help="control period s (default: the config's, 0.005)")
    ap.add_argument("--duration", type=_positive, default=None,
                    help="s of bus time, then exit motor mode and exit 0 (default: squat: its "
                         "plan's length; hold: until SIGTERM/SIGINT)")
    ap.add_argument("--missing-limit", type=int, default=None,
                    help="periods a motor may stay silent before the safe action (default: "
                         "the config's)")
    ap.add_argument("--on-fault", choices=["safe", "continue"], default="safe",
                    help="a motor fault: safe action for all (default) or only that motor limp")
    ap.add_argument("--log", default=None, help="per-tick CSV log file")
    ap.add_argument("--summary", default=None,
                    help="counters JSON file (default: LOG.summary.json with --log); the same "
                         "JSON is printed as the last line on stdout")
    ap.add_argument("--debug-modules", default=None, metavar="FILE",
                    help="write sorted(sys.modules) before opening the bus and at exit (JSON)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.log:
        # its log's writer process forked first, while nothing runs yet: after the bus is
        # joined, the fork would cost a co-simulation's run (tick_log.start_writer_ahead)
        tick_log.start_writer_ahead()
    try:
        return _main(args)
    finally:
        tick_log.stop_writer_ahead()      # (one no log took: the run ended before its log)


def _main(args) -> int:
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    period = args.period if args.period is not None else cfg.period
    missing_limit = args.missing_limit if args.missing_limit is not None else cfg.missing_limit
    if missing_limit < 1:
        print(f"{PROG}: --missing-limit must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    from .control import CONTROLLERS, JointMap, hold_task, squat_task
    if args.controller not in CONTROLLERS:
        print(f"{PROG}: --controller {args.controller!r}: one of {', '.join(CONTROLLERS)}",
              file=sys.stderr)
        return EXIT_USAGE
    controller_cls = CONTROLLERS[args.controller]
    kinds = {m.joint: m.kind for m in cfg.motors}
    walk = None
    if args.task != "walk" and (args.back_and_forth or args.walk_config):
        print(f"{PROG}: --back-and-forth/--walk-config apply to --task walk only", file=sys.stderr)
        return EXIT_USAGE
    if args.task == "walk":
        from .walking import load_walk_config, planned_duration, velocity_profile
        if args.target:
            print(f"{PROG}: --target applies to --task hold only", file=sys.stderr)
            return EXIT_USAGE
        if not (math.isfinite(args.velocity) and abs(args.velocity) <= 0.5) or args.steps < 1:
            print(f"{PROG}: --velocity must be within +-0.5 m/s and --steps at least 1",
                  file=sys.stderr)
            return EXIT_USAGE
        try:
            wcfg = load_walk_config(args.walk_config)
        except ConfigError as exc:
            print(f"{PROG}: {exc}", file=sys.stderr)
            return EXIT_USAGE
        walk = (wcfg, velocity_profile(args.velocity, args.steps, args.back_and_forth))
        task = None
        duration = args.duration if args.duration is not None else planned_duration(wcfg, args.steps)
    elif args.task == "squat":
        if args.target:
            print(f"{PROG}: --target applies to --task hold only", file=sys.stderr)
            return EXIT_USAGE
        task, gains = squat_task(cfg.squat, kinds, args.repeat), cfg.gains["squat"]
        duration = args.duration if args.duration is not None else task.duration
    else:
        if args.repeat:
            print(f"{PROG}: --repeat applies to --task squat only", file=sys.stderr)
            return EXIT_USAGE
        targets = {}
        for name, x in args.target:
            if name is None:
                targets.update({j: x for j in kinds})
            elif name not in kinds:
                print(f"{PROG}: --target joint {name!r} is not in config {cfg.path} "
                      f"(joints: {', '.join(kinds)})", file=sys.stderr)
                return EXIT_USAGE
            else:
                targets[name] = x
        task, gains = hold_task(targets, args.move_time), cfg.gains["hold"]
        duration = args.duration
    for name in ("gain_k", "gain_d"):
        x = getattr(args, name)
        if x is not None and not (math.isfinite(x) and x >= 0):
            print(f"{PROG}: --{name.replace('_', '-')} {x!r}: a finite gain >= 0", file=sys.stderr)
            return EXIT_USAGE
    if getattr(controller_cls, "needs_config", False):
        try:
            controller_cls(JointMap(cfg.motors), task, gains, cfg, K=args.gain_k, D=args.gain_d)
        except ValueError as exc:
            print(f"{PROG}: --controller {args.controller}: {exc}", file=sys.stderr)
            return EXIT_USAGE

        def factory(jmap):
            return controller_cls(jmap, task, gains, cfg, K=args.gain_k, D=args.gain_d)
    elif args.gain_k is not None or args.gain_d is not None:
        print(f"{PROG}: --gain-k/--gain-d apply to paper_pd and virtual_leg", file=sys.stderr)
        return EXIT_USAGE
    else:
        def factory(jmap):
            return controller_cls(jmap, task, gains)
    summary_path = args.summary or (f"{args.log}.summary.json" if args.log else None)
    for p in (args.log, summary_path, args.debug_modules):
        if p:
            try:
                open(p, "a").close()
            except OSError as exc:
                print(f"{PROG}: cannot write {p}: {exc.strerror}", file=sys.stderr)
                return EXIT_USAGE
    modules_before = sorted(sys.modules)
    import can
    try:
        bus = can.Bus(interface=args.interface, channel=args.channel, **dict(args.bus_kwargs))
    except Exception as exc:                         # noqa: BLE001 - any backend's failure
        print(f"{PROG}: cannot open {args.interface} channel {args.channel!r}: {exc}",
              file=sys.stderr)
        return EXIT_ERROR
    if walk is not None:
        from .walking import WalkingController
        walk_log = (args.log[:-4] if args.log.endswith(".csv") else args.log) + ".walk.csv" \
            if args.log else None
        factory = (lambda jmap: WalkingController(jmap, walk[0], walk[1], period, walk_log,
                                                    sys.stderr))
        task_name = "walk"
    else:
        task_name = task.name                        # factory: the control law chosen above
    run = None
    try:
        run = ControllerRun(bus, cfg, factory, task_name, duration, period, missing_limit,
                            args.on_fault, args.log)
        code = run.run(leave=bus.shutdown)
    except ConfigError as exc:                       # the walking controller's joint check
        print(f"{PROG}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        bus.shutdown()
        if hasattr(getattr(run, "controller", None), "close"):
            run.controller.close()
    summary = run.summary
    summary["interface"], summary["channel"] = args.interface, args.channel
    summary["controller"] = {"name": args.controller,
                             "gain_k": getattr(run.controller, "K", None),
                             "gain_d": getattr(run.controller, "D", None)}
    write_summary(summary, summary_path)
    if args.debug_modules:
        with open(args.debug_modules, "w") as f:
            json.dump({"before_bus": modules_before, "at_exit": sorted(sys.modules)}, f)
    print(json.dumps(summary, separators=(",", ":")), flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
