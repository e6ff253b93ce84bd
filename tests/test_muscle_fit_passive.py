"""MuJoCo muscle fit with its own passive curve (biasprm apart from gainprm): the formula
against mj_forward, the meaning of passive onset/width, and the fit on synthetic Hill muscles
against the coupled (MJCF ``<muscle>``) parametrisation of the earlier fit."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import ModelError
from readysim_mj.muscles import fit as F
from readysim_mj.muscles.hill import hill_params

_XML = """
<mujoco>
  <worldbody>
    <site name="s0" pos="0 0 0"/>
    <body name="b">
      <joint name="slide" type="slide" axis="1 0 0"/>
      <geom type="sphere" size="0.01" mass="1"/>
      <site name="s1" pos="0.2 0 0"/>
    </body>
  </worldbody>
  <tendon><spatial name="m"><site site="s0"/><site site="s1"/></spatial></tendon>
  <actuator><muscle name="m" tendon="m" force="500" lengthrange="0.15 0.25"/></actuator>
</mujoco>
"""

_PARAMS = F.MujocoMuscleParams((0.6, 1.3), 700.0, 0.4, 1.7, 7.0, 1.1, 1.35, (0.15, 0.25), 12.0,
                               passive_onset=0.215, passive_width=0.03)


def _model(p: F.MujocoMuscleParams) -> mujoco.MjModel:
    spec = mujoco.MjSpec.from_string(_XML)
    a = spec.actuator("m")
    g = np.array(a.gainprm, float)
    g[:9] = p.prm
    a.gainprm = g
    b = np.array(a.biasprm, float)
    b[:9] = p.bias_prm
    a.biasprm = b
    a.lengthrange = list(p.lengthrange)
    a.damping = [p.damping, 0.0, 0.0]
    return spec.compile()


def test_separate_bias_matches_mj_forward():
    m = _model(_PARAMS)
    assert not np.allclose(m.actuator_biasprm[0, :9], m.actuator_gainprm[0, :9])
    d = mujoco.MjData(m)
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(300):
        d.qpos[0] = rng.uniform(-0.1, 0.12)
        d.qvel[0] = rng.uniform(-1.5, 1.5)
        d.act[0] = rng.uniform(0.0, 1.0)
        mujoco.mj_forward(m, d)
        t = F.mujoco_tension(m.actuator_gainprm[0, :9], m.actuator_lengthrange[0],
                             d.actuator_length[0], d.actuator_velocity[0], d.act[0],
                             _PARAMS.damping, m.actuator_biasprm[0, :9])
        t_mj = -d.actuator_force[0] + _PARAMS.damping * d.actuator_velocity[0]
        worst = max(worst, abs(t - t_mj) / 700.0)
    assert worst < 1e-12


def test_passive_onset_and_width_mean_what_they_say():
    p = _PARAMS
    L = np.array([p.passive_onset - 1e-4, p.passive_onset + 1e-4,
                  p.passive_onset + p.passive_width])
    fp = F.mujoco_tension(p.prm, np.array(p.lengthrange), L, 0.0, 0.0, 0.0, p.bias_prm)
    assert fp[0] == 0.0 and fp[1] > 0.0
    assert fp[2] == pytest.approx(0.5 * p.force * p.fpmax, rel=1e-12)
    # the 11-entry theta of the fit gives the same curve as the stored parameters
    th = np.array([p.LT, p.L0, p.force, p.lmin, p.lmax, p.vmax, p.fpmax, p.fvmax, p.damping,
                   p.passive_onset, p.passive_width])
    Ls = np.linspace(0.12, 0.30, 57)
    V = np.linspace(-0.4, 0.4, 57)
    a = np.linspace(0.0, 1.0, 57)
    np.testing.assert_allclose(
        F._tension_theta(th, Ls, V, a),
        F.mujoco_tension(p.prm, np.array(p.lengthrange), Ls, V, a, p.damping, p.bias_prm),
        rtol=1e-12, atol=1e-9)
    q = F._params_from_vector(th, p.lengthrange)
    np.testing.assert_allclose(q.bias_prm, p.bias_prm, rtol=1e-12)
    # coupled parameters keep biasprm = gainprm (what MJCF <muscle> writes)
    c = F._params_from_vector(th[:9], p.lengthrange)
    np.testing.assert_array_equal(c.bias_prm, c.prm)


def _samples(lts: float, lo: float, n: int = 41):
    L = np.linspace(lts + 0.55 * lo, lts + 1.65 * lo, n)
    fit = F.MuscleSamples("syn", ("q",), np.zeros((n, 1)), L)
    chk = F.MuscleSamples("syn", ("q",), np.zeros((n - 1, 1)), 0.5 * (L[1:] + L[:-1]))
    return fit, chk


def test_free_passive_beats_the_coupled_fit_on_a_rigid_hill_muscle():
    """A rigid-tendon, pennated Millard muscle over 0.55-1.65 l_opt: MuJoCo's coupled curve
    (passive onset at the active peak, width tied to lmax; the earlier fit, zero-speed rows
    weighted like moving ones) stays near 0.048 F0; the free passive curve gets under 0.025."""
    hp = hill_params(["syn"], [1000.0], [0.10], [0.10], pennation_angle_at_optimal=[0.15],
                     rigid_tendon=[True])
    fit, chk = _samples(0.10, 0.10)
    old = F.fit_muscle(hp, fit, chk, tendon="model", passive="coupled", static_weight=1.0)
    new = F.fit_muscle(hp, fit, chk, tendon="model")
    assert old.rms > 0.035
    assert new.rms < 0.025
    assert max(new.rms_by_activation) < 0.03
    assert new.rms_dynamic < 0.025  # the speeds are not given up for it
    assert new.params.passive_onset is not None and new.params.passive_width > 0
    assert new.tendon == "rigid"


def test_free_passive_on_a_compliant_muscle_and_what_is_left():
    """Compliant tendon (l_ts = 3 l_opt): better than coupled, but the rest is the tendon's
    compliance (MuJoCo's force is linear in activation at a given length): the fit to the same
    muscle with a rigid tendon is well below it."""
    hp = hill_params(["syn"], [1000.0], [0.10], [0.30], pennation_angle_at_optimal=[0.15])
    fit, chk = _samples(0.30, 0.10)
    old = F.fit_muscle(hp, fit, chk, tendon="compliant", passive="coupled", static_weight=1.0)
    new = F.fit_muscle(hp, fit, chk, tendon="compliant")
    assert new.tendon == "compliant"
    assert new.rms < old.rms - 0.004
    assert new.rms < 0.03
    assert new.rms_rigid_fit < 0.7 * new.rms


def test_bad_options_are_model_errors():
    hp = hill_params(["syn"], [1000.0], [0.10], [0.10], rigid_tendon=[True])
    fit, _ = _samples(0.10, 0.10, 9)
    with pytest.raises(ModelError, match="passive"):
        F.fit_muscle(hp, fit, passive="loose")  # type: ignore[arg-type]
    with pytest.raises(ModelError, match="static_weight"):
        F.fit_muscle(hp, fit, static_weight=0.0)


def test_package_stores_and_reads_back_the_passive_curve(tmp_path):
    from readysim_mj.mjcf.package import load_package
    from tests.test_muscles_fit import _tiny_package

    _tiny_package(tmp_path, _XML)
    res = F.fit_package(tmp_path / "pkg", quick=True)
    f = res.fit("m")
    assert res.verify_max_err < 1e-12  # mj_forward with the separate biasprm
    new = load_package(tmp_path / "pkg")
    np.testing.assert_allclose(new.model.actuator_gainprm[0, :9], f.params.prm, rtol=1e-12)
    np.testing.assert_allclose(new.model.actuator_biasprm[0, :9], f.params.bias_prm, rtol=1e-12)
    assert new.meta["muscle_fit"]["passive"] == "free"
    back = F._current_params(new, "m")
    assert back.passive_onset == pytest.approx(f.params.passive_onset, rel=1e-9)
    assert back.passive_width == pytest.approx(f.params.passive_width, rel=1e-9)
    # refitting the fitted package: its stored actuator scores what the fit reported
    again = F.fit_model(new, quick=True, verify=False).fit("m")
    assert again.rms_before == pytest.approx(f.rms, rel=1e-6)
