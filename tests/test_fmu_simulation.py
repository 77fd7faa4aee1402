"""The FMUs simulate the same trajectories in every importer and FMI version, and as the
Python-side CasADi simulation of the same model (m03_plant.simulate, CasADi's own evaluator
instead of the generated C):

- fmpy FMI 2 vs fmpy FMI 3: bit-identical (one glue, one generated core);
- fmpy FMI 2 vs OSP libcosim (FMI 2 via FMI Library, step size in integer nanoseconds):
  <= 1e-12 (its communication points differ from fmpy's by rounding);
- FMU vs m03_plant.simulate with the FMU's scheme and sub-step count: every state within
  1e-9 (absolute, rad or m and per second) over 0.5 s of M03 standing with the motors holding —
  round-off between gcc -O2 code and CasADi's virtual machine, nothing else;
- FMU state get/set and serialize/deserialize (into a fresh instance) reproduce the remaining
  trajectory bit for bit.
"""
from __future__ import annotations

import numpy as np
import pytest

from fmu_harness import OK, Slave, pendulum_fmus, simulate  # noqa: F401  (fixture)

H = 1e-3


def project_fmu(fmu_files, key):
    if key not in fmu_files:
        pytest.skip(f"{key}: model not in the registry yet")
    return fmu_files[key]


def hold_inputs(fmu_path, squat_depth=0.0):
    """Inputs that hold every motor at its start angle with the demo's gains (read from the FMU
    after initialisation) and no feed-forward, as {name: constant} (every MIT input given, so
    the FMU's start values, the hold command, play no part)."""
    from m03_plant.demo import HOLD_GAINS, motors_of
    with Slave(fmu_path, logging_on=False) as s:
        s.init()
        names = [v.name for v in s.md.modelVariables if v.causality == "input"]
        out = {}
        for m in motors_of(names):
            kp, kd = HOLD_GAINS[next((k for k in HOLD_GAINS if m.startswith(k)), "knee")]
            out.update({f"{m}.p_des": s.get(f"{m}.q"), f"{m}.kp": kp, f"{m}.kd": kd,
                        f"{m}.enable": 1.0, f"{m}.v_des": 0.0, f"{m}.tau_ff": 0.0})
    return out


PENDULUM_INPUTS = {"joint.kp": 20.0, "joint.kd": 0.5,
                   "joint.p_des": lambda t: 0.8 * np.sin(6 * t), "joint.tau_ff": 0.3}


def test_fmi2_and_fmi3_identical_test_plant(pendulum_fmus):
    a = simulate(pendulum_fmus[2], PENDULUM_INPUTS, 1.0, H)
    b = simulate(pendulum_fmus[3], PENDULUM_INPUTS, 1.0, H)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert np.ptp(a["joint.q"]) > 0.5   # it moved


@pytest.mark.parametrize("model", ["joint_bench", "m03"])
def test_fmi2_fmi3_and_casadi_simulation_agree(fmu_files, model):
    from m03_plant import models
    from m03_plant.codegen import DEFAULT_SCHEME, DEFAULT_SUBSTEP, state_variable_name
    from m03_plant.simulate import simulate as casadi_simulate
    f2 = project_fmu(fmu_files, f"{model}_fmi2")
    f3 = project_fmu(fmu_files, f"{model}_fmi3")
    inputs = hold_inputs(f2)
    t_end = 0.5
    a = simulate(f2, inputs, t_end, H)
    b = simulate(f3, inputs, t_end, H)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    plant = models.build(model)
    substeps = int(np.ceil(H / DEFAULT_SUBSTEP - 1e-12))
    ref = casadi_simulate(plant, t_end, H, inputs=inputs, method=DEFAULT_SCHEME,
                          substeps=substeps)
    worst = max(np.abs(a[state_variable_name(v.name)] - ref.x(v.name)).max()
                for v in plant.states)
    assert worst < 1e-9, f"FMU vs CasADi simulation: max state difference {worst:.3e}"
    for v in plant.outputs[:10]:
        np.testing.assert_allclose(a[v.name], ref.y(v.name), rtol=1e-9, atol=1e-9)
    # the motors really hold the robot up (a meaningful trajectory, not a trivial one)
    if model == "m03":
        assert abs(a["base.z"][-1] - a["base.z"][0]) < 0.02
        assert a["foot_l.heel.fn"].min() > 0


def test_libcosim_matches_fmpy(pendulum_fmus, fmu_files):
    """OSP libcosim (a second, independent FMI 2 importer) runs the FMU to the same result."""
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave
    log_output_level(CosimLogLevel.ERROR)
    cases = [(pendulum_fmus[2], {"joint.kp": 20.0, "joint.kd": 0.5, "joint.p_des": 1.0},
              ["joint.q", "joint.tau"])]
    if "m03_fmi2" in fmu_files:
        cases.append((fmu_files["m03_fmi2"], hold_inputs(fmu_files["m03_fmi2"]),
                      ["base.z", "knee_l.q_joint", "knee_l.cable.tension_pos"]))
    for path, inputs, outs in cases:
        n = 300
        ref = simulate(path, inputs, n * H, H, outputs=outs)
        ex = CosimExecution.from_step_size(step_size=int(round(H * 1e9)))
        idx = ex.add_local_slave(CosimLocalSlave(fmu_path=str(path), instance_name="plant"))
        vr = {(v.name.decode() if isinstance(v.name, bytes) else v.name): v.reference
              for v in ex.slave_variables(idx)}
        for k, v in inputs.items():
            if k.endswith(".enable") and path != pendulum_fmus[2]:   # an FMI Boolean in M03
                assert ex.boolean_initial_value(idx, vr[k], bool(v > 0.5))
            else:
                assert ex.real_initial_value(idx, vr[k], float(v))
        obs = CosimObserver.create_time_series()
        ex.add_observer(obs)
        for o in outs:
            obs.start_time_series(idx, vr[o], CosimVariableType.REAL)
        assert ex.simulate_until(int(round(n * H * 1e9)))
        for o in outs:
            _, steps, values = obs.time_series_real_samples(idx, vr[o], from_step=n - 9,
                                                            sample_count=10)
            np.testing.assert_allclose(values, ref[o][steps], rtol=1e-12, atol=1e-12,
                                       err_msg=f"{path.name}: {o}")


def _trajectory(slave, n, t0, inputs=PENDULUM_INPUTS):
    names = ["joint.q", "joint.dq", "joint.tau", "state.q.joint"]
    rows = []
    for k in range(n):
        t = t0 + k * H
        slave.set(list(inputs), [f(t) if callable(f) else f for f in inputs.values()])
        assert slave.do_step(t, H) == OK, slave.last_error()
        rows.append(slave.get(names))
    return np.array(rows)


@pytest.mark.parametrize("version", [2, 3])
def test_state_get_set_serialize_round_trip_bit_exact(pendulum_fmus, fmu_files, version):
    with Slave(pendulum_fmus[version], logging_on=False) as s:
        s.init()
        _trajectory(s, 200, 0.0)
        saved = s.get_state()
        blob = s.serialize(saved)
        first = _trajectory(s, 300, 0.2)
        assert s.set_state(saved) == OK
        again = _trajectory(s, 300, 0.2)
        assert np.array_equal(first, again)
        s.free_state(saved)
    with Slave(pendulum_fmus[version], logging_on=False) as fresh:   # another instance
        fresh.init()
        state = fresh.deserialize(blob)
        assert fresh.set_state(state) == OK
        third = _trajectory(fresh, 300, 0.2)
        assert np.array_equal(first, third)
        fresh.free_state(state)


def test_m03_state_restore_bit_exact(fmu_files):
    path = project_fmu(fmu_files, "m03_fmi3")
    inputs = hold_inputs(path)
    with Slave(path, logging_on=False) as s:
        s.init()
        assert s.set(list(inputs), list(inputs.values())) == OK
        names = [v.name for v in s.md.modelVariables if v.name.startswith("state.")]
        for k in range(50):
            assert s.do_step(k * H, H) == OK
        saved = s.get_state()
        blob = s.serialize(saved)

        def run():
            out = []
            for k in range(50, 150):
                assert s.do_step(k * H, H) == OK
                out.append(s.get(names))
            return np.array(out)
        a = run()
        assert s.set_state(s.deserialize(blob)) == OK
        b = run()
        assert np.array_equal(a, b)


@pytest.mark.parametrize("version", [2, 3])
def test_fmpy_high_level_simulate_fmu(pendulum_fmus, version):
    """fmpy's own master (simulate_fmu, its defaults for everything not given) reproduces the
    low-level harness run."""
    from fmpy import simulate_fmu
    start = {"joint.kp": 20.0, "joint.kd": 0.5, "joint.p_des": 1.0}
    r = simulate_fmu(str(pendulum_fmus[version]), stop_time=0.5, step_size=H,
                     output_interval=H, start_values=start, output=["joint.q", "joint.tau"])
    ref = simulate(pendulum_fmus[version], start, 0.5, H, outputs=["joint.q", "joint.tau"])
    np.testing.assert_allclose(r["joint.q"], ref["joint.q"], rtol=0, atol=1e-12)
    assert abs(r["joint.q"][-1] - 1.0) < 0.1     # pulled towards p_des by the MIT law


def test_model_with_effect_states(tmp_path):
    """A plant with effect states (the joint bench with a 1 ms Pade torque delay: two extra
    states, eigenvalues near -6/T = -6e3/s, besides the motor's t_ff filter) builds unchanged
    glue, stays stable at the default sub-step, and matches the CasADi simulation."""
    from m03_plant import models
    from m03_plant.codegen import DEFAULT_SCHEME, DEFAULT_SUBSTEP, state_variable_name
    from m03_plant.effects import EffectSpec
    from m03_plant.fmu_build import build_fmu
    from m03_plant.simulate import simulate as casadi_simulate
    plant = models.build("joint_bench", effects=[EffectSpec("time_delay", "knee", {"T": 1e-3})])
    assert plant.nx == 7
    path = build_fmu(plant, 3, tmp_path)
    inputs = hold_inputs(path)
    inputs["knee.tau_ff"] = 0.5
    a = simulate(path, inputs, 0.3, H)
    ref = casadi_simulate(plant, 0.3, H, inputs=inputs, method=DEFAULT_SCHEME,
                          substeps=int(np.ceil(H / DEFAULT_SUBSTEP - 1e-12)))
    for v in plant.states:
        np.testing.assert_allclose(a[state_variable_name(v.name)], ref.x(v.name), rtol=0,
                                   atol=1e-9, err_msg=v.name)
    delay_states = [v.name for v in plant.states if v.name.startswith("z.")]
    assert len(delay_states) == 2
    peak = max(np.abs(a[state_variable_name(n)]).max() for n in delay_states)
    assert 0.01 < peak < 1e3     # excited, and bounded (an explicit update diverges here)


@pytest.mark.parametrize("version", [2, 3])
def test_substeps_and_variable_communication_steps(pendulum_fmus, version):
    """doStep(h) is ceil(h / solver.substep) equal sub-steps: one 1 ms call with a 0.5 ms
    sub-step is bit-identical to two 0.5 ms calls; irregular steps (as an event-driven CAN
    master makes) are accepted and stay close to the regular run."""
    inputs = {"joint.kp": 20.0, "joint.kd": 0.5, "joint.p_des": 1.0}
    names = ["state.q.joint", "state.dq.joint"]

    def run(steps):
        with Slave(pendulum_fmus[version], logging_on=False) as s:
            s.init(params={"solver.substep": 5e-4, **inputs})
            t, out = 0.0, {}
            for h in steps:
                assert s.do_step(t, h) == OK, s.last_error()
                t += h
                out[round(t, 9)] = s.get(names)
            return out

    one_ms = run([1e-3] * 100)
    half_ms = run([5e-4] * 200)
    assert all(one_ms[t] == half_ms[t] for t in one_ms)
    irregular = run([3e-4, 7e-4] * 100)
    common = [t for t in one_ms if t in irregular]
    assert len(common) == 100
    assert max(abs(one_ms[t][0] - irregular[t][0]) for t in common) < 1e-3


def test_instances_are_independent(pendulum_fmus):
    """Several live instances in one process (FMI 2 and FMI 3 of the same model, and two of
    one binary) stepped interleaved with different inputs give exactly their solo results:
    no shared state in the glue or the generated core."""
    solo_a = simulate(pendulum_fmus[2], {"joint.kp": 20.0, "joint.p_des": 1.0}, 0.2, H,
                      outputs=["joint.q"])["joint.q"]
    solo_b = simulate(pendulum_fmus[3], {"joint.kp": 5.0, "joint.p_des": -1.0}, 0.2, H,
                      outputs=["joint.q"])["joint.q"]
    a, b = Slave(pendulum_fmus[2], "a"), Slave(pendulum_fmus[3], "b")
    c = Slave(pendulum_fmus[3], "c")
    try:
        a.init(params={"joint.kp": 20.0, "joint.p_des": 1.0})
        b.init(params={"joint.kp": 5.0, "joint.p_des": -1.0})
        c.init(params={"joint.kp": 50.0})
        qa, qb = [a.get("joint.q")], [b.get("joint.q")]
        for k in range(200):
            for s in (c, a, b):
                assert s.do_step(k * H, H) == OK
            qa.append(a.get("joint.q"))
            qb.append(b.get("joint.q"))
        assert np.array_equal(qa, solo_a) and np.array_equal(qb, solo_b)
    finally:
        for s in (a, b, c):
            s.close()


def test_parameters_take_effect(fmu_files):
    """A fixed parameter set before initialisation reaches the initial state and the outputs
    (the paper's 3 kg payload: total mass 15.6 -> 18.6 kg, feet carry the extra weight); a
    tunable one changes the dynamics between steps."""
    path = project_fmu(fmu_files, "m03_fmi2")
    inputs = hold_inputs(path)
    with Slave(path, logging_on=False) as plain, Slave(path, logging_on=False) as loaded:
        plain.init()
        loaded.init(params={"payload_mass": 3.0})
        m0, m1 = plain.get("mass.total"), loaded.get("mass.total")
        assert abs(m1 - m0 - 3.0) < 1e-12
        feet = [f"foot_{s}.{p}.fn" for s in "lr" for p in ("heel", "toe")]
        f0, f1 = sum(plain.get(feet)), sum(loaded.get(feet))
        assert abs((f1 - f0) - 3.0 * 9.81) < 0.5, (f0, f1)
        for s in (plain, loaded):
            assert s.set(list(inputs), list(inputs.values())) == OK
        # tunable: weaker motor torque limit mid-run changes the knee motor torque
        for k in range(100):
            assert plain.do_step(k * H, H) == OK
        tau_before = plain.get("knee_l.tau")
        assert plain.set("ak80_peak_torque", 0.5) == OK
        assert abs(plain.get("knee_l.tau")) <= 0.5 + 1e-12 < abs(tau_before)


M03_MOTORS = ("hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r")


@pytest.mark.parametrize("version", [2, 3])
def test_default_experiment_stands(fmu_files, version):
    """The default experiment alone — fmpy's ``simulate_fmu`` with no input and no start value
    given, for the modelDescription's stop time — stands: the motors' inputs start at the hold
    command (p_des at the start pose, hold gains, the load's feed-forward, enabled). The same
    FMU with the motors switched off falls, so the bound is not trivially met."""
    from fmpy import read_model_description, simulate_fmu
    f = project_fmu(fmu_files, f"m03_fmi{version}")
    md = read_model_description(str(f))
    starts = {v.name: v.start for v in md.modelVariables}
    for m in M03_MOTORS:   # the hold setpoints are exposed as the inputs' start values
        assert str(starts[f"{m}.enable"]).lower() == "true"
        assert float(starts[f"{m}.kp"]) > 0 and float(starts[f"{m}.kd"]) > 0
    assert abs(float(starts["knee_l.tau_ff"])) > 0.1     # the knee carries load at the start pose
    out = ["base.z", "base.pitch", "foot_l.heel.fn", "foot_r.toe.fn"]
    r = simulate_fmu(str(f), output=out)
    assert r["time"][-1] == pytest.approx(float(md.defaultExperiment.stopTime))
    z, pitch = r["base.z"], r["base.pitch"]
    assert np.abs(z - z[0]).max() < 1e-3, "base height moved more than 1 mm"
    assert np.abs(pitch - pitch[0]).max() < 1e-3 and np.abs(pitch).max() < 0.02
    assert r["foot_l.heel.fn"].min() > 0 and r["foot_r.toe.fn"].min() > 0
    off = simulate_fmu(str(f), output=["base.z"],
                       start_values={f"{m}.enable": False for m in M03_MOTORS})
    assert off["base.z"].min() < z[0] - 0.1, "with the motors off the robot should fall"


def test_default_experiment_stands_in_libcosim(fmu_files):
    """A second importer (OSP libcosim, FMI 2) with no initial value set: the robot stands."""
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave
    log_output_level(CosimLogLevel.ERROR)
    path = project_fmu(fmu_files, "m03_fmi2")
    ex = CosimExecution.from_step_size(step_size=int(round(H * 1e9)))
    idx = ex.add_local_slave(CosimLocalSlave(fmu_path=str(path), instance_name="plant"))
    vr = {(v.name.decode() if isinstance(v.name, bytes) else v.name): v.reference
          for v in ex.slave_variables(idx)}
    obs = CosimObserver.create_time_series()
    ex.add_observer(obs)
    obs.start_time_series(idx, vr["base.z"], CosimVariableType.REAL)
    n = 1000
    assert ex.simulate_until(int(round(n * H * 1e9)))
    _, _, z = obs.time_series_real_samples(idx, vr["base.z"], from_step=0, sample_count=n)
    z = np.asarray(z)
    assert np.abs(z - z[0]).max() < 1e-3
