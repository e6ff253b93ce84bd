"""MuJoCo muscle fit: the vectorised MuJoCo formula against mj_forward, recovery of a
MuJoCo-representable target, package writing, and a quick lenhart2015 fit."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import ModelError
from readysim_mj.muscles import fit as F

_XML = """
<mujoco>
  <compiler angle="radian"/>
  <worldbody>
    <site name="s0" pos="0 0 0"/>
    <body name="b" pos="0 0 0">
      <joint name="slide" type="slide" axis="1 0 0" range="-0.05 0.05"/>
      <geom type="sphere" size="0.01" mass="1"/>
      <site name="s1" pos="0.2 0 0"/>
    </body>
  </worldbody>
  <tendon><spatial name="m"><site site="s0"/><site site="s1"/></spatial></tendon>
  <actuator>
    <muscle name="m" tendon="m" force="500" range="0.6 1.3" lmin="0.45" lmax="1.7" vmax="6"
            fpmax="0.8" fvmax="1.3" lengthrange="0.15 0.25"/>
  </actuator>
</mujoco>
"""


def _model():
    return mujoco.MjModel.from_xml_string(_XML)


def test_formula_matches_mj_forward():
    m = _model()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(200):
        d.qpos[0] = rng.uniform(-0.08, 0.08)
        d.qvel[0] = rng.uniform(-2.0, 2.0)
        d.act[0] = rng.uniform(0, 1)
        mujoco.mj_forward(m, d)
        t = F.mujoco_tension(m.actuator_gainprm[0, :9], m.actuator_lengthrange[0],
                             d.actuator_length[0], d.actuator_velocity[0], d.act[0])
        worst = max(worst, abs(t + d.actuator_force[0]) / 500.0)
    assert worst < 1e-12


def test_passive_is_quadratic_then_linear():
    prm = np.array([0.0, 1.0, 1.0, 200.0, 0.5, 2.0, 1.5, 1.0, 1.2])
    x = np.array([1.0, 1.1, 1.5, 2.0])
    fp = F.mujoco_tension(prm, np.array([0.0, 1.0]), x, 0.0, 0.0)
    np.testing.assert_allclose(fp, [0.0, 0.02, 0.5, 1.5], atol=1e-14)


def test_fit_recovers_representable_target():
    """A Hill-free synthetic target made by MuJoCo's own curve: the fit must recover it."""
    lo = 0.1
    truth = np.array([0.30, 0.09, 800.0, 0.42, 1.65, 9.0, 1.1, 1.35, 40.0])
    L = np.linspace(0.30 + 0.09 * 0.55, 0.30 + 0.09 * 1.55, 41)
    V = np.concatenate([np.zeros(41), np.full(41, -0.25), np.full(41, 0.25)])
    Ls = np.tile(L, 3)
    rows = [(Ls, V, np.full(V.shape, a)) for a in F.ACTIVATIONS]
    Lf, Vf, af = (np.concatenate([r[j] for r in rows]) for j in range(3))
    Ff = F._tension_theta(truth, Lf, Vf, af)

    class HP:  # the few HillParams fields the fit reads
        max_isometric_force = np.array([800.0])
        optimal_fiber_length = np.array([lo])
        tendon_slack_length = np.array([0.30])
        pennation_angle_at_optimal = np.array([0.0])
        max_contraction_velocity = np.array([10.0])
        fiber_damping = np.array([0.1])
        names = ("synthetic",)

    start = truth * np.array([1.02, 1.1, 0.9, 1.1, 0.95, 1.2, 1.3, 1.05, 0.5])
    th, _ = F._fit_one(HP, 0, Lf, Vf, af, Ff, [start])
    err = (F._tension_theta(th, Lf, Vf, af) - Ff) / 800.0
    assert np.sqrt(np.mean(err ** 2)) < 1e-6
    # MuJoCo's curves are invariant to scaling L0 about x = 1; the identifiable combinations
    # (optimal length L_T + L0, widths (1 - lmin) L0 and (lmax - 1) L0, vmax L0, F, fpmax,
    # fvmax, damping) come back
    def ident(t):
        return np.array([t[0] + t[1], (1 - t[3]) * t[1], (t[4] - 1) * t[1], t[5] * t[1], t[2],
                         t[6], t[7], t[8]])

    np.testing.assert_allclose(ident(th), ident(truth), rtol=1e-4)


def test_params_roundtrip_and_prm_layout():
    p = F._params_from_vector(np.array([0.3, 0.1, 900.0, 0.4, 1.7, 8.0, 1.2, 1.4, 3.0]),
                              (0.34, 0.46))
    assert p.L0 == pytest.approx(0.1)
    assert p.LT == pytest.approx(0.3)
    assert p.range == pytest.approx((0.4, 1.6))
    np.testing.assert_allclose(p.prm, [0.4, 1.6, 900.0, 200.0, 0.4, 1.7, 8.0, 1.2, 1.4])


def _tiny_package(tmp_path, xml: str = _XML):
    """A one-muscle package (``xml`` its MJCF) written to tmp_path / 'pkg' and loaded."""
    from readysim_mj.mjcf.package import load_package, write_package

    spec = mujoco.MjSpec.from_string(xml)
    meta = {
        "name": "tiny",
        "coordinates": [{"name": "slide", "role": "primary", "motion_type": "rotational",
                         "range": [-0.05, 0.05], "default": 0.0, "locked": False}],
        "joints": [{"joint": "slide", "coordinate": "slide"}],
        "muscles": [{"name": "m", "tendon": "m", "actuator": "m",
                     "type": "Millard2012EquilibriumMuscle", "max_isometric_force": 500.0,
                     "optimal_fiber_length": 0.08, "tendon_slack_length": 0.12,
                     "pennation_angle_at_optimal": 0.0, "max_contraction_velocity": 10.0,
                     "curves": {}, "params": {"ignore_tendon_compliance": True}}],
    }
    write_package(spec, meta, tmp_path / "pkg", {})
    return load_package(tmp_path / "pkg")


def test_fit_package_writes_params_and_errors(tmp_path):
    from readysim_mj.mjcf.package import load_package

    pkg = _tiny_package(tmp_path)
    res = F.fit_package(pkg.path, quick=True)
    f = res.fit("m")
    assert f.tendon == "rigid"
    assert f.coordinates == ("slide",)
    assert f.matched and f.rms < 0.08 and f.rms < 0.6 * f.rms_before
    assert res.verify_max_err < 1e-12
    new = load_package(pkg.path)
    mf = new.meta["muscles"][0]["mujoco_fit"]
    assert mf["force_rms_norm"] == pytest.approx(f.rms)
    np.testing.assert_allclose(new.model.actuator_gainprm[0, :9], f.params.prm, rtol=1e-12)
    np.testing.assert_allclose(new.model.actuator_biasprm[0, :9], f.params.bias_prm, rtol=1e-12)
    np.testing.assert_allclose(new.model.actuator_lengthrange[0], f.params.lengthrange)
    assert float(np.atleast_1d(new.model.actuator_damping[0])[0]) == pytest.approx(f.params.damping)
    json.dumps(mf)  # plain JSON


def test_unknown_muscle_is_a_model_error(tmp_path):
    pkg = _tiny_package(tmp_path)
    with pytest.raises(ModelError, match="unknown muscle"):
        F.fit_model(pkg, ["nope"])


@pytest.mark.slow
def test_lenhart_quick_fit(shared_data, tmp_path):
    from readysim_mj.mjcf.build import ConvertOptions, convert_osim

    pkg = convert_osim(shared_data / "lenhart2015/lenhart2015.osim", tmp_path / "pkg",
                       ConvertOptions(visual_meshes=False, cache_dir=tmp_path / "cache"))
    names = ["soleus_r", "semimem_r", "vasint_r"]
    res = F.fit_model(pkg, names, quick=True)
    assert res.verify_max_err < 1e-9
    for f in res.fits:
        assert f.coordinates, f.name
        assert f.rms < 0.08, (f.name, f.rms)
        assert f.rms < f.rms_before, f.name
