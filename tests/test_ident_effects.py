"""The loop on logs with an undeclared effect: it must name the effect and remove most of the
error the effect causes; with no extra effect it must add nothing.

"Substantially" is measured against the oracle: the true model (truth effect, true parameters)
evaluated by the same machinery on the same held-out data leaves noise, quantisation and filter
distortion — the floor no model can go below. The final model must remove at least
``EXPLAINED = 70 %`` of the baseline's excess over that floor on the most disturbed signal (a
different effect that merely correlates removes much less: e.g. viscous friction for Coulomb
friction ~20 %), and the held-out RMS must fall by at least 25 %. The truth magnitudes are set so
that the effect's error is comparable to or larger than the floor — as a rig's effects are. Every
log carries an AK drive's measured noise (synth.AK_NOISE: 2e-4 rad, 0.07 rad/s, 0.025 N*m) before
the MIT quantisation, and torque spikes; with that floor four magnitudes were raised so that the
effect still stands out of it (before noise: SP time_delay T 0.01 s, position_ripple a 0.05/0.02,
Stribeck fs 0.25, DP torque_offset 0.08 N*m, bench cable_stiffness_nonlinearity c 2e4), and the
bench's 4 ms time delay is no longer found (xfail, README "Residual loop").
The sweep over every effect and several joints is `slow`; the default run covers each hook kind
(generalised force, actuator with internal states, transmission with internal states) and the
negative case.
"""
from __future__ import annotations

import pytest

from ident_cases import excess_explained, run_case

EXPLAINED = 0.70
MIN_CUT = 0.25

# (plant, effect, where, truth parameters, acceptable places: equivalent sites give the same term)
FAST = [
    ("simple_pendulum", "coulomb_friction", "joint1", {"fc": 0.15}, {"joint1"}),
    ("simple_pendulum", "time_delay", "joint1", {"T": 0.02}, {"joint1"}),
    ("joint_bench", "cable_hysteresis", "knee", {"f_h": 40.0, "sigma": 3e5}, {"knee"}),
]
SLOW = [
    ("simple_pendulum", "viscous_friction", "joint1", {"b": 0.05}, {"joint1"}),
    ("simple_pendulum", "torque_offset", "joint1", {"tau0": 0.06}, {"joint1"}),
    ("simple_pendulum", "torque_constant_saturation", "joint1", {"tau_sat": 1.2}, {"joint1"}),
    ("simple_pendulum", "load_dependent_friction", "joint1", {"mu": 0.1}, {"joint1"}),
    ("simple_pendulum", "position_ripple", "joint1", {"n": 4.0, "a_sin": 0.1, "a_cos": 0.04}, {"joint1"}),
    ("simple_pendulum", "stribeck_friction", "joint1", {"fc": 0.05, "fs": 0.4, "vs": 0.6}, {"joint1"}),
    ("double_pendulum", "coulomb_friction", "joint2", {"fc": 0.1}, {"joint2"}),
    ("double_pendulum", "torque_offset", "joint1", {"tau0": 0.2}, {"joint1"}),
    # +100 % (was +50 %): the chosen window of the double pendulum (0.03-0.04 s, its faster motion)
    # leaves a higher floor; at +50 % the final model reached the oracle but cut the held-out RMS
    # by only 10 % (0.098 -> 0.088 N*m)
    ("double_pendulum", "inertia_error", "link2", {"rel": 1.0}, {"link2", "joint2"}),
    ("joint_bench", "backlash", "knee", {"gap": 3e-4}, {"knee"}),
    ("joint_bench", "cable_stiffness_nonlinearity", "knee", {"c": 5e4}, {"knee"}),
    ("joint_bench", "coulomb_friction", "knee.motor", {"fc": 0.3}, {"knee.motor"}),
    pytest.param("joint_bench", "time_delay", "knee", {"T": 0.004}, {"knee"}, id="joint_bench-time_delay-knee",
                 marks=pytest.mark.xfail(
        strict=True, reason="a limit of the case: with the bench's 0.08 s override the 4 ms delay leaves 7.59 "
        "rad/s^2 held-out RMS on the motor row against the oracle's 6.44 and no candidate pays; with the automatic "
        "window (0.098 s) it is found (7.32 -> 5.80, oracle 5.81) but the cut is 21 % < MIN_CUT, and the truth "
        "model's own cut is 20.7 %; 5 ms and more make the kp 40 position loop oscillate (README, residual loop)")),
]


def _check(rep, effect, places, truth):
    steps = rep["steps"]
    assert steps, f"nothing added; candidates: {rep['candidates']}"
    first = steps[0]
    final_effects = {e for e, _ in rep["final"]["effects"]}
    assert effect in final_effects, f"expected {effect}, got {[s['effect'] for s in steps]}"
    assert first["effect"] == effect or (effect == "stribeck_friction" and first["effect"] == "coulomb_friction"), \
        f"first step {first['effect']}, expected {effect}"
    assert first["where"] in places
    sig, frac = excess_explained(rep)
    cut = 1 - rep["final"]["holdout_rms"][sig] / rep["baseline"]["holdout_rms"][sig]
    assert frac >= EXPLAINED, f"{sig}: only {frac:.0%} of the excess error explained"
    assert cut >= MIN_CUT, f"{sig}: held-out RMS cut only {cut:.0%}"
    return sig, frac, cut


@pytest.mark.parametrize("plant,effect,where,truth,places", FAST, ids=[f"{c[0]}-{c[1]}" for c in FAST])
def test_names_the_undeclared_effect(tmp_path, plant, effect, where, truth, places):
    # the default run stops after the first effect on the joint bench (28 candidates a round);
    # the sweep and the negative case run the loop until nothing pays
    rep = run_case(tmp_path, plant, [(effect, where, truth)], max_steps=1 if plant == "joint_bench" else None)
    _check(rep, effect, places, truth)
    # the identified parameters of the added effect are close to the truth
    fin = rep["final"]["parameters"]
    for k, v in truth.items():
        name = f"{where}.{effect}.{k}"
        if name in fin and effect != "cable_hysteresis":  # its two parameters trade off (see report)
            assert fin[name]["value"] == pytest.approx(v, rel=0.35), name


@pytest.mark.slow
@pytest.mark.parametrize("plant,effect,where,truth,places", SLOW, ids=[c.id or "" if hasattr(c, "marks") else f"{c[0]}-{c[1]}-{c[2]}" for c in SLOW])
def test_names_the_undeclared_effect_sweep(tmp_path, plant, effect, where, truth, places):
    rep = run_case(tmp_path, plant, [(effect, where, truth)])
    _check(rep, effect, places, truth)


def test_no_extra_effect_adds_nothing(tmp_path):
    rep = run_case(tmp_path, "simple_pendulum", [])
    assert rep["steps"] == [], f"added {rep['steps']} to data without any extra effect"
    assert rep["final"]["holdout_rms"] == rep["baseline"]["holdout_rms"]
    # every library effect was scored, and none paid
    assert set(rep["effects_tested"]) >= {"coulomb_friction", "viscous_friction", "stribeck_friction",
                                          "time_delay", "torque_offset", "position_ripple"}
    assert all(c["score"] > -10 for c in rep["candidates"] if "score" in c)


@pytest.mark.slow
def test_no_extra_effect_joint_bench(tmp_path):
    rep = run_case(tmp_path, "joint_bench", [])
    assert rep["steps"] == []


def test_long_log_adds_nothing_spurious(tmp_path):
    # a long, densely sampled log (15 s at 1 kHz: 4x the samples of the fast case): the small misfit
    # left by the identified hysteresis law is strongly autocorrelated, so it carries few
    # independent observations; counted sample by sample (the loop before the autocorrelation-based
    # n_eff and the held-out consistency rule) it made torque_offset "pay" after cable_hysteresis
    # here, and three spurious effects on the 60 s benchmark log
    rep = run_case(tmp_path, "joint_bench", [("cable_hysteresis", "knee", {"f_h": 40.0, "sigma": 3e5})],
                   t_end=15.0, dt=1e-3)
    assert [(s["effect"], s["where"]) for s in rep["steps"]] == [("cable_hysteresis", "knee")], \
        f"added {[(s['effect'], s['where'], round(s['score'], 1)) for s in rep['steps']]}"
    sig, frac = excess_explained(rep)
    assert frac >= EXPLAINED, f"{sig}: only {frac:.0%} of the excess error explained"
    # the paying step improved the held-out cost consistently, not on one stretch
    assert rep["steps"][0]["block_wins"] >= 0.75
