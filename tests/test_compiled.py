"""The Cython-compiled modules (can_emulator.compiled): the build is what runs, a build serves
only the exact source it was made from, a module that cannot be built runs interpreted with a
warning, and a co-simulation gives byte-identical logs compiled and interpreted — on a bus with
loss, latency jitter and corruption too (the typed fault paths of the bus model).
"""
from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from can_emulator import compiled

WIRINGS = Path(__file__).resolve().parents[1] / "can_emulator" / "wirings"


@pytest.mark.parametrize("name", sorted(compiled.MODULES))
def test_each_listed_module_runs_its_build(name):
    module = importlib.import_module(f"can_emulator.{name}")
    assert Path(module.__file__).name == compiled.build_name(name)
    assert compiled.status()[name] == module.__file__


def test_the_per_frame_classes_are_extension_types():
    """No instance dict, attributes typed in C (what makes the compiled build fast)."""
    from can_emulator import bus_model, bus_stats
    info = bus_model.FrameInfo(0x123, 0, b"", 47, 1_000_000, bytes(16))
    stats = bus_stats.BusStats(1_000_000)
    for obj in (info, stats, bus_stats.Series()):
        assert not hasattr(obj, "__dict__"), type(obj)
    with pytest.raises(TypeError):
        info.eof_ns = "late"
    with pytest.raises(TypeError):
        stats.frames = "many"
    stats.frame_done(0x123, False, 0x123, 47, 47_000, 5_000)
    assert (stats.frames, stats.busy_ns, stats.per_id[(False, 0x123)].latency.n) == (1, 47_000, 1)


def test_the_mit_codec_computes_compiled_what_it_computes_interpreted():
    """MitCodec (declared in ak_protocol.pxd: C double constants, C methods) against the same
    source interpreted: commands decoded and replies packed for float and integer range bounds,
    numpy and integer inputs, values far outside the range (the low bits wrap, on both sides
    of the compiled build's C-integer limit), the largest
    finite float, an IntEnum error, both temperature encodings, and the errors for what it
    refuses (non-finite values, a bad length or motor ID)."""
    out = _in_both_modes('''
import random
import numpy as np
from can_emulator import ak_protocol as ak
import os
assert ak.__file__.endswith(".so") == (os.environ.get("M03_INTERPRETED") != "1")
codecs = [ak.MitCodec(ak.mit_ranges("AK80-9")), ak.MitCodec(ak.mit_ranges("AK80-9-DFKI-V2")),
          ak.MitCodec(ak.MitRanges("ints", -12, 13, -45, 45, 0, 500, 0, 5, -18, 18))]
rng = random.Random(7)
for c in codecs:
    for _ in range(300):
        data = bytes(rng.randrange(256) for _ in range(8))
        show(lambda: c.command_fields(data))
    show(lambda: c.command_fields(bytearray(8)))
    show(lambda: c.command_fields(memoryview(bytes(range(8)))))
    show(lambda: c.command_fields(b"\\x01" * 7))
    values = [rng.uniform(-100, 100) for _ in range(200)] + [1e6, -1e17, 3e18, -9.3e18, 1e300,
              1.7976931348623157e308, np.float64(0.25), 7, -0.0]
    # positions whose scaled field is about +-2^63, either side of where the compiled build
    # wraps in C integers (inside) or in Python's (outside)
    values += [y * c.p_span / 65535 + c.p_min for y in (9.19e18, 9.21e18, 9.3e18, -9.19e18,
                                                          -9.21e18, -9.3e18)]
    for x in values:
        show(lambda: c.reply(3, x, -x / 3, x / 7, 31.6, ak.MitError.OVER_CURRENT))
        show(lambda: c.reply(np.int64(5), 0.5, x, 1.0, x, 0, 8, "offset40"))
        show(lambda: c.reply(7, x, 0.0, -x, 25.0, 0, 6))
    for bad in (float("nan"), float("inf"), "1.5"):
        show(lambda: c.reply(1, bad, 0.0, 0.0))
    show(lambda: c.reply(256, 0.0, 0.0, 0.0))
    show(lambda: c.reply(1, 0.0, 0.0, 0.0, length=7))
    show(lambda: c.reply(1, 0.0, 0.0, 0.0, temperature=float("nan")))
    # the temperature byte (compiled: rint and a saturation on the double) at the halves, the
    # saturation's edges and beyond, in each encoding, also a name equal to but not the same
    # string as a known one, and an unknown one, alternated on the one codec
    for temp in (24.5, 25.5, -0.5, 0.5, 2.5, -2.5, 254.5, 255.5, 215.5, -40.5, 1e300, -1e300,
                 0.49999999999999994, np.float64(26.5), 30):
        for enc in ("raw", "offset40", "".join(["r", "aw"]), "bogus"):
            show(lambda: c.reply(2, 0.1, 0.2, 0.3, temp, 0, 8, enc))
''')
    assert out["compiled"] == out["interpreted"]
    lines = out["compiled"].splitlines()
    assert len(lines) == 3 * (303 + 3 * 215 + 6 + 60) and sum("Error" in ln for ln in lines) > 12


def test_a_full_reservoir_keeps_the_same_sample_compiled_and_interpreted():
    """Series' reservoir past its cap (algorithm L: C doubles and libm compiled, Python's
    floats and math interpreted): the same values kept, in the same slots, for caps of 1, 7
    and 500 and values in and out of order."""
    out = _in_both_modes('''
import random
from can_emulator import bus_stats
rng = random.Random(5)
for cap in (1, 7, 500):
    s = bus_stats.Series(cap=cap)
    for v in range(60_000):
        s.add(v if v % 3 else rng.randrange(-10**12, 10**12))
    print(cap, s.n, s._next, list(s.sample))
''')
    assert out["compiled"] == out["interpreted"]
    assert len(out["compiled"].splitlines()) == 3


def test_the_motor_nodes_classes_are_extension_types():
    """AkNode, its counters, the array-backed plant, its input vector and the in-process host
    are extension types of the build with C-typed attributes, and the bus model's in-process
    member holds its receiver typed (what makes their calls to each other C calls)."""
    import numpy as np

    from can_emulator import ak_node, bus_model
    assert compiled.status()["ak_node"].endswith(".so")
    model = bus_model.BusModel(bus_model.BusConfig("t", clock="lockstep"))
    plant = ak_node.ArrayPlant()
    plant.bind_outputs(np.zeros(3), (0, 1.0, 0.0), (1, 1.0, 0.0), (2, 1.0, 0.0))
    node = ak_node.AkNode(ak_node.AkNodeConfig(), plant)
    host = ak_node.AkNodeHost(node, model)
    member = model.add_local_member("motor", host)
    for obj in (node, node.stats, plant, ak_node.PlantInputs(np.zeros(2)), host):
        assert not hasattr(obj, "__dict__"), type(obj)
    for obj, attr, bad in ((node.stats, "received", "many"), (plant, "kp", "stiff"),
                           (node, "temperature", "hot"), (host, "node", plant),
                           (member, "receiver", print)):
        with pytest.raises(TypeError):
            setattr(obj, attr, bad)
    assert member.receiver is host


def test_the_sensor_nodes_readers_and_group_are_extension_types():
    """A sensor frame's path compiled: the readers, the nodes and their group without an
    instance dict, their attributes typed in C (the port a LocalPort, the group's model a
    BusModel: what makes the calls between them C calls)."""
    import numpy as np

    from can_emulator import bus_model
    from can_emulator import sensor_nodes as sn
    out = sn.PlantOutput(np.zeros(3), 1, 2.0, 0.5)
    model = bus_model.BusModel(bus_model.BusConfig(channel="t", clock="lockstep"))
    enc, imu = sn.JointEncoderNode("knee_l", out), sn.ImuNode(sn.ImuOutputs(out, out, out, out))
    group = sn.SensorGroup(model, 0.002, 0.0)
    for obj in (out, imu.read, enc, imu, group):
        assert not hasattr(obj, "__dict__"), type(obj)
    with pytest.raises(TypeError):
        enc.counter = "one"
    with pytest.raises(TypeError):
        enc.attach(None, None, object())          # a LocalPort (or None)
    with pytest.raises(TypeError):
        group.model = object()
    with pytest.raises(TypeError):
        out.gain = "two"


def test_the_client_codecs_compute_compiled_what_they_compute_interpreted():
    """The controller's per-frame codecs (MitPacker, MitReplyDecoder, SensorDecoder: extension
    types compiled, ak_protocol.pxd / sensor_protocol.pxd) against the same source interpreted:
    commands packed from floats, ints, numpy numbers, signed zeros, subnormals, values far outside
    the ranges, text; replies and sensor frames decoded from bytes, bytearray, memoryview and
    lists, good and bad CRCs, every length; and the errors for what they refuse (a non-finite
    value named, a bad length, an unknown temperature encoding)."""
    out = _in_both_modes('''
import random
import numpy as np
from can_emulator import ak_protocol as ak, sensor_protocol as sp
import os
compiled = os.environ.get("M03_INTERPRETED") != "1"
assert ak.__file__.endswith(".so") == sp.__file__.endswith(".so") == compiled
r0 = ak.mit_ranges("AK80-9")
for obj in (ak.MitPacker(r0), ak.MitReplyDecoder(r0, "raw"), sp.SensorDecoder(0x110)):
    assert hasattr(obj, "__dict__") != compiled, obj
rng = random.Random(11)
ranges = [ak.mit_ranges("AK80-9"), ak.mit_ranges("AK80-9-V3"),
          ak.MitRanges("ints", -12, 13, -45, 45, 0, 500, 0, 5, -18, 18)]
odd = [0.0, -0.0, 5e-324, -5e-324, 1e300, -1e300, 3, -7, np.float32(0.3), np.float64(-2.5),
       np.int64(4), True, "1.5", None, float("nan"), float("inf"), -float("inf")]
for r in ranges:
    pack = ak.mit_command_packer(r)
    for _ in range(400):
        cmd = [rng.uniform(-1.3, 1.3) * hi
               for hi in (r.p_max, r.v_max, r.kp_max, r.kd_max, r.t_max)]
        if rng.random() < 0.5:
            cmd[rng.randrange(5)] = rng.choice(odd)
        show(lambda: pack(*cmd))
    for enc in ("raw", "offset40", "bogus"):
        decode = ak.mit_reply_decoder(r, enc)
        for _ in range(200):
            data = bytes(rng.randrange(256) for _ in range(rng.choice((0, 5, 6, 7, 8, 8, 9))))
            kind = rng.choice((bytes, bytearray, memoryview, list))
            show(lambda: decode(kind(data)))
for cid in (*sp.ENCODER_IDS.values(), sp.IMU_ORIENTATION_ID, sp.IMU_ACCEL_ID, 0x300):
    decode = sp.sensor_decoder(cid)
    for _ in range(300):
        n = rng.choice((0, 3, 4, 4, 5, 6, 6, 8))
        body = bytes(rng.randrange(256) for _ in range(max(n - 1, 0)))
        crc = sp.crc8_sae_j1850(cid.to_bytes(2, "little") + body)
        data = body + bytes((crc if rng.random() < 0.7 else rng.randrange(256),)) if n else b""
        kind = rng.choice((bytes, bytearray, memoryview, list))
        show(lambda: decode(kind(data)))
''')
    assert out["compiled"] == out["interpreted"]
    lines = out["compiled"].splitlines()
    assert sum("Error" in ln for ln in lines) > 300 and sum("True)" in ln for ln in lines) > 200
    assert "ValueError p_des must be a finite number, got nan" in lines
    assert "ValueError unknown temperature encoding 'bogus'; known: raw, offset40" in lines


def test_the_compiled_codecs_take_what_the_interpreted_ones_take():
    """The codecs, compiled as written (annotations type nothing): a bytearray (python-can's
    Message.data), numpy numbers and an IntEnum are taken as Python takes them."""
    import numpy as np
    from can_emulator import ak_protocol as ak
    from can_emulator import sensor_protocol as sp
    assert all(compiled.status()[n].endswith(".so") for n in ("ak_protocol", "sensor_protocol"))
    cmd = ak.pack_mit_command(1.0, 0.5, 10.0, 1.0, 0.2)
    assert vars(ak.unpack_mit_command(bytearray(cmd))) == vars(ak.unpack_mit_command(cmd))
    reply = ak.pack_mit_reply(np.int64(3), np.float64(0.1), 0.2, 0.3, temperature=np.int64(30),
                              error=ak.MitError.OVER_CURRENT)
    assert reply == ak.pack_mit_reply(3, 0.1, 0.2, 0.3, temperature=30, error=int(
        ak.MitError.OVER_CURRENT))
    knee = sp.ENCODER_IDS["knee_l"]
    frame = sp.pack_encoder(knee, 0.3, 7)
    assert sp.pack_encoder(np.int64(knee), np.float32(0.3).item(), np.int64(7)) == frame
    assert sp.unpack_sensor(knee, bytearray(frame)) == sp.unpack_sensor(knee, frame)


def test_a_build_serves_only_the_sources_it_was_made_from(tmp_path, monkeypatch):
    built = compiled.find_build("bus_model")
    assert built is not None and built.name == compiled.build_name("bus_model")
    # a copy of the package's sources: the module, its .pxd, the C it calls directly
    files = ["bus_model.py", *compiled.MODULES["bus_model"]]
    assert {"bus_model.pxd", "native/m03_frame.c", "bus_stats.pxd"} <= set(files)
    for rel in files:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes((compiled.HERE / rel).read_bytes())
    monkeypatch.setattr(compiled, "HERE", tmp_path)
    monkeypatch.setattr(compiled, "source", lambda name: tmp_path / f"{name}.py")
    assert compiled.build_name("bus_model") == built.name       # the same sources, the same name
    names = {built.name}
    for rel in files:                                            # any one of them edited
        with open(tmp_path / rel, "ab") as f:
            f.write(b"\n")
        names.add(compiled.build_name("bus_model"))
    assert len(names) == 1 + len(files)
    monkeypatch.setattr(compiled, "NATIVE_DIR", tmp_path / "native")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert compiled.find_build("bus_model") is None              # the old build is not served


def test_without_a_build_the_module_runs_interpreted_and_says_why(monkeypatch):
    import can_emulator.bus_stats  # noqa: F401  (compiled, as bus_model's build needs it)
    monkeypatch.setattr(compiled, "find_build", lambda name: None)

    def cannot(name, cc=None):
        raise compiled.CompiledBuildError("no C compiler (stand-in)")
    monkeypatch.setattr(compiled, "build", cannot)
    with pytest.warns(RuntimeWarning, match=r"can_emulator\.bus_model runs interpreted .*"
                                            r"no C compiler \(stand-in\)"):
        assert compiled._FINDER.find_spec("can_emulator.bus_model") is None
    monkeypatch.undo()
    monkeypatch.setenv(compiled.ENV_INTERPRETED, "1")
    assert compiled._FINDER.find_spec("can_emulator.bus_model") is None
    monkeypatch.delenv(compiled.ENV_INTERPRETED)
    spec = compiled._FINDER.find_spec("can_emulator.bus_model")
    assert spec is not None and Path(spec.origin) == compiled.find_build("bus_model")
    assert compiled._FINDER.find_spec("can_emulator.cosim") is None   # not listed


@pytest.mark.parametrize("faults", [None, "{ loss = 0.03, corrupt = 0.01, jitter = 2e-5 }"],
                         ids=["clean", "lossy"])
def test_compiled_and_interpreted_runs_give_identical_logs(fmu_files, tmp_path, faults):
    wiring = WIRINGS / "m03.toml"
    if faults:
        src = wiring.read_text()
        text = src.replace("seed = 0", f"seed = 5\nfaults = {faults}", 1)
        assert text != src
        # and a motor fault (the node's fault path; the controller stops safely on it)
        text += '\n[[fault]]\nat = 0.45\nmotor = "knee_l"\nmotor_fault = "over_current"\n'
        wiring = tmp_path / "faulty.toml"
        wiring.write_text(text)
    runs = {}
    for mode in ("compiled", "interpreted"):
        out = tmp_path / mode
        env = dict(os.environ)
        env.pop(compiled.ENV_INTERPRETED, None)
        if mode == "interpreted":
            env[compiled.ENV_INTERPRETED] = "1"
        r = subprocess.run([sys.executable, "-m", "m03_plant.cli", "cosim", "--wiring",
                            str(wiring), "--fmu", str(fmu_files["m03_fmi3"]), "--duration", "0.6",
                            "--no-progress", "--no-figures", "--out", str(out)],
                           capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        summary = json.loads((out / "summary.json").read_text())
        runs[mode] = (out, summary)
    (a, sa), (b, sb) = runs["compiled"], runs["interpreted"]
    for name in ("bus_model", "sensor_nodes", "ak_node", "fmu_stepper"):
        assert sa["compiled"][name].endswith(".so")
        assert sb["compiled"][name] == "interpreted"
    for name in ("can.log", "signals.npy", "controller.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    stats = _without_pids(json.loads((a / "bus_stats.json").read_text()))
    assert stats == _without_pids(json.loads((b / "bus_stats.json").read_text()))
    if faults:
        assert stats["lost"] > 0 and stats["corrupted"] > 0


def _without_pids(obj):
    """The bus statistics without the member processes' ids (which differ from run to run)."""
    if isinstance(obj, dict):
        out = {k: _without_pids(v) for k, v in obj.items() if k != "pid"}
        pid = f":{obj.get('pid')}"
        if isinstance(out.get("name"), str) and out["name"].endswith(pid):
            out["name"] = out["name"][:-len(pid)]   # (a python-can member's default name)
        return out
    if isinstance(obj, list):
        return [_without_pids(v) for v in obj]
    return obj


# every script's show(*label, fn): what fn() returns (its repr) or raises, after the labels
_SHOW = """
def show(*args):
    *label, fn = args
    try:
        print(*label, repr(fn()))
    except Exception as exc:
        print(*label, type(exc).__name__, exc)
"""


def _in_both_modes(script: str) -> dict[str, str]:
    """What ``script`` prints run compiled and interpreted (each in a fresh process; it fails
    unless the mode is the one asked for), with :data:`_SHOW`'s ``show`` defined."""
    check = ("from can_emulator import compiled as _c, bus_model as _bm\n"
             "assert (_bm.__file__.endswith('.so')) == ({mode!r} == 'compiled'), _c.status()\n"
             + _SHOW)
    out = {}
    for mode in ("compiled", "interpreted"):
        env = dict(os.environ)
        env.pop(compiled.ENV_INTERPRETED, None)
        if mode == "interpreted":
            env[compiled.ENV_INTERPRETED] = "1"
        r = subprocess.run([sys.executable, "-c", check.format(mode=mode) + script],
                           capture_output=True, text=True, env=env, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
        out[mode] = r.stdout
    return out


_TRY = '''
from can_emulator.bus_model import BusConfig, BusModel
'''


def test_arguments_are_taken_as_they_are_interpreted():
    """Annotations are not C types compiled: a float ID is refused (not cut to an int), a numpy
    integer ID is an integer (range-checked), a bytearray is data (not a TypeError), a
    receive-own flag is a bool, in both modes."""
    out = _in_both_modes(_TRY + '''
model = BusModel(BusConfig("vcan0", clock="lockstep"))
a = model.add_local_member("a", lambda *f: None)
import numpy as np
for ident, data in ((16.5, b"\\x01"), (16.0, b"\\x01"), (0x10, bytearray(b"\\x02")),
                    (True, b"\\x03"), (0x7FF, memoryview(b"\\x04")), (np.int64(0x11), b"\\x05"),
                    (np.uint16(0x800), b"")):
    show(f"send {ident!r} {type(data).__name__}",
         lambda: (model.local_send_frame(a, ident, data), a.rejected))
print("queued", [(p.info.can_id, p.info.data) for p in a.queue])
show("recv_own", lambda: model.add_local_member("b", print, recv_own="no").info()[
    "receive_own_messages"])
''')
    assert out["compiled"] == out["interpreted"]
    lines = out["compiled"].splitlines()
    assert lines[0] == "send 16.5 bytes (False, 'frame rejected: arbitration ID 16.5 is not an int')"
    assert lines[1].startswith("send 16.0 bytes (False, 'frame rejected: arbitration ID 16.0 ")
    assert lines[2:6] == ["send 16 bytearray (True, None)", "send True bytes (True, None)",
                          "send 2047 memoryview (True, None)", "send np.int64(17) bytes (True, None)"]
    assert lines[6].startswith("send np.uint16(2048) bytes (False, 'frame rejected: arbitration "
                               "ID 2048 out")
    assert lines[7] == ("queued [(16, b'\\x02'), (1, b'\\x03'), (2047, b'\\x04'), "
                        "(17, b'\\x05')]")
    assert lines[8] == "recv_own True"


def test_the_sensor_packers_take_readings_as_they_are_interpreted():
    """The sensor packers' readings are C doubles compiled (sensor_protocol.pxd): a number of
    any kind (numpy float32 and ints, bool, Fraction, Decimal, -0.0, out of range) gives the
    same frame in both modes, text, None or a list the same TypeError, NaN and infinities the
    same error as round's."""
    out = _in_both_modes('''
import decimal, fractions, os
import numpy as np
from can_emulator import sensor_protocol as sp
assert sp.__file__.endswith(".so") != bool(os.environ.get("M03_INTERPRETED")), sp.__file__
for x in (np.float32(-9.4085), np.float64(0.3), 3, True, np.int64(-2), fractions.Fraction(1, 3),
          decimal.Decimal("0.25"), -0.0, 1e300, float("nan"), float("inf"), "0.5", None, [1.0]):
    for name, pack in (("encoder", lambda: sp.pack_encoder(0x110, x, 1)),
                       ("accel", lambda: sp.pack_imu_accel(x, 0.5, 2)),
                       ("orientation", lambda: sp.pack_imu_orientation(0.5, x, 3))):
        try:
            got = pack()
        except Exception as exc:
            got = f"{type(exc).__name__}: {exc}"
        print(repr(x), name, got)
''')
    assert out["compiled"] == out["interpreted"]
    assert "'0.5' encoder TypeError: must be real number, not str" in out["compiled"]
    assert "inf accel OverflowError: cannot convert float infinity to integer" in out["compiled"]


def test_times_past_the_bus_range_are_refused_in_both_modes():
    """Bus times are int64 ns: a fault time or a call_at past that range is a ValueError naming
    it when the bus is set up (compiled it was an OverflowError in the middle of the run,
    interpreted virtual time ran past NO_DEADLINE)."""
    out = _in_both_modes(_TRY + '''
for faults in ({"babble": {"id": 0x7FF, "start": 1e10}}, {"babble": {"id": 1, "period": 1e10}},
               {"latency": 1e10}, {"jitter": float("nan")}, {"latency": float("inf")}):
    show(faults, lambda: BusModel(BusConfig("vcan0", clock="lockstep", faults=faults)).vnow)
model = BusModel(BusConfig("vcan0", clock="lockstep"))
model.add_local_member("a", lambda *f: None)
show("call_at", lambda: model.call_at(1 << 64, print))
show("call_at", lambda: model.call_at(-(1 << 64), print))
model.call_at(10**18, lambda t: print("called at", t))
model._run_due(10)
''')
    assert out["compiled"] == out["interpreted"]
    lines = out["compiled"].splitlines()
    assert [line.split(" ValueError ")[1] for line in lines[:7]] == [
        "babble start 10000000000.0: seconds in [0, 1e+09]",
        "babble period 10000000000.0: seconds in [0, 1e+09]",
        "fault latency=10000000000.0: seconds in [0, 1e+09]",
        "fault jitter=nan: seconds in [0, 1e+09]",
        "fault latency=inf: seconds in [0, 1e+09]",
        "call_at(18446744073709551616): bus times are integer ns of magnitude below 2^63 - 1",
        "call_at(-18446744073709551616): bus times are integer ns of magnitude below 2^63 - 1"]
    assert lines[7:] == [f"called at {10**18}"]


def test_a_build_is_named_after_how_it_is_compiled_too(monkeypatch):
    """Other Cython directives or C flags make another build: one made with the old ones is not
    served."""
    names = {compiled.build_name("bus_model")}
    monkeypatch.setattr(compiled, "DIRECTIVES", {**compiled.DIRECTIVES, "cdivision": True})
    names.add(compiled.build_name("bus_model"))
    monkeypatch.setattr(compiled, "CFLAGS", [*compiled.CFLAGS, "-O3"])
    names.add(compiled.build_name("bus_model"))
    assert len(names) == 3


def test_the_bus_model_runs_interpreted_when_the_bus_stats_it_cimports_does(tmp_path):
    """bus_model's build checks bus_stats' extension types on import: with bus_stats interpreted
    (its build missing and impossible) bus_model runs interpreted too, with a warning naming
    why, and the bus works."""
    script = '''
import warnings
from can_emulator import compiled
real_find = compiled.find_build
compiled.find_build = lambda name: None if name == "bus_stats" else real_find(name)
def cannot(name, cc=None):
    raise compiled.CompiledBuildError("no C compiler (stand-in)")
compiled.build = cannot
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    from can_emulator.bus_model import BusConfig, BusModel
print(compiled.status())
for w in caught:
    print(w.message)
model = BusModel(BusConfig("vcan0", clock="lockstep"))
a = model.add_local_member("a", lambda *f: None)
print(model.local_send_frame(a, 1, b""))
'''
    env = dict(os.environ)
    env.pop(compiled.ENV_INTERPRETED, None)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.splitlines()
    assert lines[0] == "{'bus_model': 'interpreted', 'bus_stats': 'interpreted'}"
    assert "can_emulator.bus_stats runs interpreted (slower, same results): no C compiler" in lines[1]
    assert lines[2] == ("can_emulator.bus_model runs interpreted (slower, same results): its "
                        "build needs can_emulator.bus_stats compiled, which runs interpreted")
    assert lines[3:] == ["True"]


def test_a_none_member_is_a_type_error_not_a_crash():
    """local_send_frame's member is typed compiled: None was read and written as one (the
    process crashed); both modes say what is wrong."""
    out = _in_both_modes(_TRY + '''
model = BusModel(BusConfig("vcan0", clock="lockstep"))
show("none", lambda: model.local_send_frame(None, 1, b""))
''')
    assert out["compiled"] == out["interpreted"] == (
        "none TypeError local_send_frame: the member is None, not a LocalMember\n")


def test_members_and_the_bus_take_weak_references_in_both_modes():
    out = _in_both_modes(_TRY + '''
import weakref
model = BusModel(BusConfig("vcan0", clock="lockstep"))
a = model.add_local_member("a", lambda *f: None)
show("weakrefs", lambda: (weakref.ref(model)() is model, weakref.ref(a)() is a))
''')
    assert out["compiled"] == out["interpreted"] == "weakrefs (True, True)\n"


def test_a_new_build_keeps_the_newest_builds_of_other_sources(tmp_path):
    """A checkout switching between branches keeps their builds (KEEP_BUILDS per module, the
    newest); older ones and nothing of another module go."""
    suffix = compiled.SUFFIX
    paths = []
    for i in range(compiled.KEEP_BUILDS + 3):
        p = tmp_path / f"bus_model.{i:016x}{suffix}"
        p.write_bytes(b"")
        os.utime(p, (1000 + i, 1000 + i))
        paths.append(p)
    other = tmp_path / f"bus_stats.{0:016x}{suffix}"
    other.write_bytes(b"")
    compiled.prune(tmp_path, "bus_model", keep=paths[0])      # the oldest is the new one here
    left = sorted(p.name for p in tmp_path.iterdir())
    newest = [p.name for p in paths[-compiled.KEEP_BUILDS:]]
    assert left == sorted([paths[0].name, *newest, other.name])


def test_python_m_runs_a_compiled_modules_source():
    """`python -m can_emulator.bus_server` (the bus server's documented command) runs its code
    as __main__ with the module compiled: runpy gets the source's code from the build's loader
    (an extension module has none; it failed with 'No code object available')."""
    assert "bus_server" in compiled.MODULES
    env = dict(os.environ)
    env.pop(compiled.ENV_INTERPRETED, None)
    r = subprocess.run([sys.executable, "-m", "can_emulator.bus_server", "--help"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0 and r.stdout.startswith("usage: m03 can-bus"), r.stderr[-800:]


def test_the_codecs_run_without_cython():
    """The controller's codecs are standard library only: interpreted (no build, no Cython
    installed) they import and pack and unpack frames without the cython module."""
    script = '''
import importlib.abc, sys
class NoCython(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("cython", "Cython"):
            raise ImportError(f"no {name} here")
sys.meta_path.insert(0, NoCython())
from can_emulator import ak_protocol, sensor_protocol as sp
frame = sp.pack_encoder(0x110, 0.5, 7)
assert sp.unpack_sensor(0x110, frame).crc_ok
assert sp.unpack_sensor(0x121, sp.pack_imu_accel(1.5, -9.81, 7)).values["ax"] == 1.5
assert not any(m.split(".")[0] in ("cython", "Cython") for m in sys.modules)
print("ok")
'''
    env = dict(os.environ, **{compiled.ENV_INTERPRETED: "1"})
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 0 and r.stdout == "ok\n", r.stderr[-2000:]


def test_the_fmu_stepper_steps_records_latches_and_fails_alike_in_both_modes(fmu_files):
    """FmuStepper (the master's step event, fmu_stepper.pxd: the native FMI calls made in C)
    against an FmuPort stepped through its own calls: the same rows (time, outputs, inputs) in
    the chunk, flushed when full, the next step scheduled and after the last ``last_step``; the
    latch writes the command vector; a failing doStep, getter and setter are the FmuPort's
    errors naming the call and the time — compiled and interpreted alike."""
    out = _in_both_modes(f'''
import numpy as np
from can_emulator.ak_node import PlantInputs
from can_emulator.bus_model import BusConfig, BusModel
from can_emulator.fmu_port import FmuError, FmuPort
from can_emulator.fmu_stepper import FmuStepper
from can_emulator.wiring import WIRINGS_DIR, load_wiring
fmu = {str(fmu_files["m03_fmi3"])!r}
bound = load_wiring(WIRINGS_DIR / "m03.toml").bind(fmu_path=fmu)
inputs = [(vb.name, vb.vr, vb.type) for mb in bound.motors for vb in mb.command.values()]
outputs = list(bound.record_vars)

def stepper(outputs, h=1e-3, n_steps=6):
    port = FmuPort(fmu, inputs, outputs, step=1e-3, stop_time=1.0)
    row = np.zeros(1 + len(outputs) + len(inputs))
    y, u = row[1:1 + len(outputs)], row[1 + len(outputs):]
    chunk = np.zeros((4, len(row)))
    model = BusModel(BusConfig("stepper"))
    st = FmuStepper(n_steps, h, round(h * 1e9), 1)
    flushed = []
    st.attach(port, model, PlantInputs(u), row, y, chunk, fmu_inputs=lambda: u,
              flush=lambda: (flushed.append(chunk[:st.row].copy()), setattr(st, "row", 0)),
              last_step=lambda t_ns: print("last step at", t_ns))
    return st, port, u, model, flushed

def show(fn):
    try:
        fn()
    except FmuError as exc:
        print(type(exc).__name__, str(exc).split(";")[0])

st, port, u, model, flushed = stepper(outputs)
ref = FmuPort(fmu, inputs, outputs, step=1e-3, stop_time=1.0)
u[:] = [0.5 if typ == "Boolean" else 0.01 * (j + 1) for j, (_n, _vr, typ) in enumerate(inputs)]
ref.set_inputs(u)
st.latch()                 # (as the master does before the first step)
print("latched", st.commands.changed)
st.commands.changed = True
want = []
for k in range(1, 7):
    st.step(k * 1_000_000)
    want.append(np.concatenate([[k * 1e-3], ref.step_read(1e-3, np.zeros(len(outputs))), u]))
    print(k, st.k, st.row, port.time == ref.time, len(model.events), st.commands.changed)
rows = np.concatenate(flushed + [st.chunk[:st.row]])
print("rows as FmuPort's", rows.tobytes() == np.array(want).tobytes(), len(flushed))
u[0] = float("nan")
show(st.latch)
st, port, u, model, flushed = stepper(outputs + [("bogus", 10**6, "Float64")])
show(lambda: st.step(1_000_000))
print("time after the failed getter", port.time, st.k)
st, port, u, model, flushed = stepper(outputs, h=1e6)        # (the FMU refuses it)
show(lambda: st.step(10**15))
print("time after the failed doStep", port.time, st.k)
try:
    FmuStepper(1, 1e-3, 1_000_000, 1).attach(port, model, PlantInputs(u), np.zeros(3), None,
                                            np.zeros((2, 3), np.float32), fmu_inputs=None,
                                            flush=None, last_step=None)
except ValueError as exc:
    print(exc)
st, port, u, model, flushed = stepper(outputs)
st.flush = lambda: None                  # a flush that leaves the chunk full: no row past it
try:
    for k in range(1, 7):
        st.step(k * 1_000_000)
except RuntimeError as exc:
    print(exc, st.k)
ro = np.zeros((4, len(st.rowbuf)))
ro.flags.writeable = False
try:
    FmuStepper(1, 1e-3, 1_000_000, 1).attach(port, model, PlantInputs(u), st.rowbuf, st.y, ro,
                                            fmu_inputs=None, flush=None, last_step=None)
except ValueError as exc:
    print(exc)
''')
    assert out["compiled"] == out["interpreted"]
    lines = out["compiled"].splitlines()
    # a latch clears ``changed``; a step latches the vector when a command changed it; each
    # step schedules the next one, the last calls last_step instead
    assert lines[:8] == ["latched False", "1 1 1 True 1 False", "2 2 2 True 2 False", "3 3 3 True 3 False",
                         "4 4 0 True 4 False", "5 5 1 True 5 False", "last step at 6000000",
                         "6 6 2 True 5 False"], lines
    assert lines[8] == "rows as FmuPort's True 1"
    assert lines[9].startswith("FmuError m03_fmi3.fmu: fmi3SetFloat64 at t = 0.006000 s returned "
                               "Error"), lines[9]
    assert lines[10:] == [
        "FmuError m03_fmi3.fmu: fmi3GetFloat64 at t = 0.001000 s returned Error",
        "time after the failed getter 0.001 0",
        "FmuError m03_fmi3.fmu: doStep of 1e+06 s at t = 0.000000 s returned Error",
        "time after the failed doStep 0.0 0",
        "FmuStepper: the row buffer must be a contiguous float64 vector and the chunk writable "
        "C-ordered rows of it (got float64 (3,) and float32 (2, 3), writable True)",
        "FmuStepper.record: row 4 is outside the chunk's 4 rows (its last flush did not empty "
        "it) 5",
        lines[-1]], lines[10:]
    assert lines[-1].startswith("FmuStepper: the row buffer") and lines[-1].endswith(
        "writable False)"), lines[-1]
