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
    after initialisation), as {name: constant}."""
    from m03_plant.demo import HOLD_GAINS, motors_of
    with Slave(fmu_path, logging_on=False) as s:
        s.init()
        names = [v.name for v in s.md.modelVariables if v.causality == "input"]
        out = {}
        for m in motors_of(names):
            kp, kd = HOLD_GAINS[next((k for k in HOLD_GAINS if m.startswith(k)), "knee")]
            out.update({f"{m}.p_des": s.get(f"{m}.q"), f"{m}.kp": kp, f"{m}.kd": kd,
                        f"{m}.enable": 1.0})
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
