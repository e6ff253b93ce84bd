"""Dynamometer protocol and strength calibration (issue 5 item 4).

Unit tests run on a toy leg built here: a hinge knee with one secondary coordinate (an AP
slide held by a stiff spring), an extensor wrapping anteriorly and a flexor posteriorly over
a 40 mm cylinder at the knee, so the extensor's moment arm is -40 mm at every angle."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import FormatError, MissingFileError, ModelError
from readysim_mj.mjcf.package import ModelPackage
from readysim_mj.muscles import dynamometer as dy
from readysim_mj.muscles import strength as sg

XML = """
<mujoco>
  <compiler angle="radian"/>
  <worldbody>
    <body name="pelvis">
      <joint name="hip_flex_r" type="hinge" axis="0 0 1"/>
      <geom type="sphere" size="0.02" mass="1"/>
      <body name="femur_r">
        <geom type="capsule" fromto="0 0 0 0 -0.4 0" size="0.02" mass="5"/>
        <site name="f_ant" pos="0.04 -0.2 0"/>
        <site name="f_post" pos="-0.04 -0.2 0"/>
        <geom name="knee_cyl" type="cylinder" pos="0 -0.4 0" size="0.04 0.03" contype="0"
              conaffinity="0" mass="0"/>
        <site name="s_ant" pos="0.1 -0.4 0"/>
        <site name="s_post" pos="-0.1 -0.4 0"/>
        <body name="tibia_r" pos="0 -0.4 0">
          <joint name="knee_flex_r" type="hinge" axis="0 0 -1"/>
          <joint name="knee_tx_r" type="slide" axis="1 0 0" stiffness="1000000"/>
          <geom type="capsule" fromto="0 0 0 0 -0.4 0" size="0.02" mass="3"/>
          <site name="t_att" pos="0 -0.12 0"/>
          <body name="talus_r" pos="0 -0.4 0">
            <joint name="ankle_flex_r" type="hinge" axis="0 0 1"/>
            <geom type="sphere" size="0.02" mass="1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <tendon>
    <spatial name="vaslat_r"><site site="f_ant"/><geom geom="knee_cyl" sidesite="s_ant"/>
      <site site="t_att"/></spatial>
    <spatial name="semiten_r"><site site="f_post"/><geom geom="knee_cyl" sidesite="s_post"/>
      <site site="t_att"/></spatial>
  </tendon>
</mujoco>
"""

ANGLES = [10.0, 45.0, 90.0]


def _muscle(name: str, f0: float, lts: float) -> dict:
    return {"name": name, "tendon": name, "max_isometric_force": f0, "optimal_fiber_length": 0.1,
            "tendon_slack_length": lts, "pennation_angle_at_optimal": 0.0,
            "max_contraction_velocity": 10.0, "params": {"ignore_tendon_compliance": True}}


def _toy(secondary: bool = True) -> ModelPackage:
    spec = mujoco.MjSpec.from_string(XML)
    model = spec.compile()
    coords = [
        {"name": "hip_flex_r", "role": "primary", "motion_type": "rotational", "default": 0.0,
         "range": [-1.0, 2.5]},
        {"name": "knee_flex_r", "role": "primary", "motion_type": "rotational", "default": 0.0,
         "range": [-0.2, 2.5]},
        {"name": "knee_tx_r", "role": "secondary" if secondary else "primary",
         "motion_type": "translational", "default": 0.0, "range": [-0.05, 0.05]},
        {"name": "ankle_flex_r", "role": "primary", "motion_type": "rotational", "default": 0.0,
         "range": [-1.0, 1.0]},
    ]
    meta = {"name": f"toy{int(secondary)}", "coordinates": coords,
            "joints": [{"joint": c["name"], "coordinate": c["name"], "function": None} for c in coords],
            "muscles": [_muscle("vaslat_r", 3000.0, 0.25), _muscle("semiten_r", 1500.0, 0.2)]}
    return ModelPackage(path=None, model=model, spec=spec, meta=meta)


@pytest.fixture(scope="module")
def toy() -> ModelPackage:
    return _toy()


# ----------------------------------------------------------------------------- protocol


def test_groups_and_protocol_activations() -> None:
    names = ["gasmed_r", "vasmed_s_r", "vasint_r", "bflh_r", "semiten_r", "soleus_r", "recfem_l"]
    pkg = SimpleNamespace(meta={"coordinates": [{"name": "knee_flex_r"}],
                                "muscles": [{"name": n} for n in names]})
    g = dy.muscle_groups(pkg)
    assert g == {"gasmed_r": "gastrocnemius", "vasmed_s_r": "extensor", "vasint_r": "extensor",
                 "bflh_r": "flexor", "semiten_r": "flexor"}
    ext = dy.protocol_activations(pkg, "extension")
    flx = dy.protocol_activations(pkg, "flexion")
    assert ext["vasmed_s_r"] == 1.0 and ext["bflh_r"] == 0.05 and ext["gasmed_r"] == 0.05
    assert flx["vasmed_s_r"] == 0.05 and flx["semiten_r"] == 1.0 and flx["gasmed_r"] == 0.30
    with pytest.raises(ModelError):
        dy.protocol_activations(pkg, "sideways")


def test_prescribed_torque_is_force_times_excursion(toy: ModelPackage) -> None:
    ext = dy.isometric_torques(toy, ANGLES, "extension")
    flx = dy.isometric_torques(toy, ANGLES, "flexion")
    i = ext.muscle_names.index("vaslat_r")
    # the extensor wraps the 40 mm cylinder: moment arm -40 mm at every angle
    np.testing.assert_allclose(ext.moment_arm_m[:, i], -0.040, atol=5e-4)
    np.testing.assert_allclose(ext.torque_nm, -np.sum(ext.muscle_force_n * ext.moment_arm_m, axis=1))
    np.testing.assert_allclose(flx.torque_nm, np.sum(flx.muscle_force_n * flx.moment_arm_m, axis=1))
    assert np.all(ext.torque_nm > 50) and flx.torque_nm[0] > 20
    assert np.all(ext.tibia_ap_mm == 0) and ext.converged.all()
    # activations: agonist 1.0, antagonist 0.05
    assert ext.activation[i] == 1.0 and flx.activation[i] == 0.05


def test_moment_arm_matches_tendon_length_difference(toy: ModelPackage) -> None:
    res = dy.isometric_torques(toy, [45.0], "extension")
    path = dy.passive_path(toy)
    m, d = toy.model, mujoco.MjData(toy.model)
    cmap = toy.coordinate_map()
    tid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, "semiten_r")

    def length(deg: float) -> float:
        s, _ = path.at(deg)
        q = cmap.as_vector({"hip_flex_r": np.radians(60.0), "knee_flex_r": np.radians(deg),
                            "knee_tx_r": float(s[0])})
        d.qpos[:] = cmap.qpos(q)
        mujoco.mj_fwdPosition(m, d)
        return float(d.ten_length[tid])

    h = 0.05
    fd = -(length(45.0 + h) - length(45.0 - h)) / np.radians(2 * h)
    j = res.muscle_names.index("semiten_r")
    assert res.moment_arm_m[0, j] == pytest.approx(fd, abs=2e-5)
    assert res.mt_length_m[0, j] == pytest.approx(length(45.0), abs=1e-9)


def test_deformable_strap_torque(toy: ModelPackage) -> None:
    pre = dy.isometric_torques(toy, ANGLES, "extension")
    dfm = dy.isometric_torques(toy, ANGLES, "extension", knee="deformable")
    assert dfm.converged.all()
    # the strap's moment (force x arm) is the generalised force on knee flexion
    np.testing.assert_allclose(dfm.torque_nm, dfm.torque_generalized_nm, rtol=1e-4)
    np.testing.assert_allclose(dfm.strap_arm_m, 0.9 * 0.4, atol=1e-3)
    # a stiff AP spring: the deformable knee stays within 1% of the prescribed one
    np.testing.assert_allclose(dfm.torque_nm, pre.torque_nm, rtol=1e-2)
    assert np.all(np.abs(dfm.tibia_ap_mm) > 0.05) and np.all(np.abs(dfm.tibia_ap_mm) < 5)


def test_overrides_and_activations(toy: ModelPackage) -> None:
    base = dy.isometric_torques(toy, ANGLES, "extension")
    strong = dy.isometric_torques(toy, ANGLES, "extension",
                                  hill_overrides={"vaslat_r": {"max_isometric_force": 6000.0}})
    i = base.muscle_names.index("vaslat_r")
    # (the passive path shifts a little with the stronger unit: the AP spring is stiff)
    np.testing.assert_allclose(strong.muscle_force_n[:, i], 2 * base.muscle_force_n[:, i], rtol=1e-3)
    only = dy.isometric_torques(toy, ANGLES, "extension", activations={"semiten_r": 0.0})
    assert only.muscle_names == ("vaslat_r",)
    with pytest.raises(ModelError):
        dy.isometric_torques(toy, ANGLES, "extension", hill_overrides={"nope_r": {}})
    with pytest.raises(ModelError):
        dy.isometric_torques(toy, ANGLES, "up")
    with pytest.raises(ModelError):
        dy.isometric_torques(toy, ANGLES, "flexion", knee="rigid")
    with pytest.raises(ModelError):
        dy.isometric_torques(_toy(secondary=False), ANGLES, "flexion")


# ----------------------------------------------------------------------------- targets


def _anderson(tmp_path: Path) -> Path:
    rows = ["joint,dir,gender,age,c1,c2,c3,c4,c5,c6,b1,k1,b2,k2",
            "1,0,0,0,0.16,1.2,1.1,1,1,1,0,0,-6,-4",
            "1,0,1,0,0.12,1.2,1.1,1,1,1,0,0,-6,-4",
            "1,1,0,0,0.08,0.9,0.5,1,1,1,0,0,6,-4",
            "1,1,1,0,0.06,0.9,0.5,1,1,1,0,0,6,-4"]
    d = tmp_path / "data"
    (d / "isometric_torque").mkdir(parents=True)
    (d / sg.ANDERSON_FILE).write_text("\n".join(rows) + "\n")
    return d


def test_anderson_target_formula(tmp_path: Path) -> None:
    d = _anderson(tmp_path)
    t = sg.target_curves(d, "male", 22, 70.0, 1.8, angles_deg=[0.0, 63.0])
    th = np.radians([0.0, 63.0])
    s = 70.0 * sg.GRAVITY * 1.8
    np.testing.assert_allclose(t.extension_nm, 0.16 * np.cos(1.2 * (th - 1.1)) * s - 6 * np.exp(-4 * th))
    np.testing.assert_allclose(t.flexion_nm, 0.08 * np.cos(0.9 * (th - 0.5)) * s + 6 * np.exp(-4 * th))
    mean = sg.target_curves(d, "mean", 0, 70.0, 1.8, angles_deg=[63.0], include_passive=False)
    assert mean.extension_nm[0] == pytest.approx(0.14 * np.cos(1.2 * (th[1] - 1.1)) * s)
    assert sg.age_group("55-65") == 1 and sg.age_group(70) == 2 and sg.age_group(29.3) == 0
    with pytest.raises(ModelError):
        sg.target_curves(d, "robot", 0, 70.0, 1.8)
    with pytest.raises(ModelError):
        sg.target_curves(d, "male", 0, 70.0, 180.0)  # height in cm
    with pytest.raises(FormatError):  # table has no age group 1
        sg.target_curves(d, "male", 60, 70.0, 1.8)
    with pytest.raises(MissingFileError):
        sg.target_curves(tmp_path / "none", "male", 0, 70.0, 1.8)


def test_read_torque_csv(tmp_path: Path) -> None:
    p = tmp_path / "t.csv"
    p.write_text("# subject 3\nflexion_deg,extension_nm,flexion_nm\n60,190,80\n15,100,\n")
    t = sg.read_torque_csv(p)
    np.testing.assert_array_equal(t.angles_deg, [15.0, 60.0])
    assert t.extension_nm[0] == 100 and np.isnan(t.flexion_nm[0]) and t.flexion_nm[1] == 80
    p.write_text("flexion_deg,extension_nm\n15,100\n45,abc\n")
    with pytest.raises(FormatError, match="line 3.*column 2"):
        sg.read_torque_csv(p)
    p.write_text("angle,torque\n15,100\n45,120\n")
    with pytest.raises(FormatError, match="flexion_deg"):
        sg.read_torque_csv(p)
    p.write_text("flexion_deg,flexion_nm\n15,100\n")
    with pytest.raises(FormatError, match="at least 2"):
        sg.read_torque_csv(p)
    p.write_text("flexion_deg,flexion_nm\n15,100,3\n30,1\n")
    with pytest.raises(FormatError, match="line 2"):
        sg.read_torque_csv(p)
    with pytest.raises(MissingFileError):
        sg.read_torque_csv(tmp_path / "missing.csv")


# ----------------------------------------------------------------------------- calibration


def test_calibration_recovers_known_strength(toy: ModelPackage, tmp_path: Path) -> None:
    true = {"vaslat_r": {"max_isometric_force": 4500.0, "tendon_slack_length": 0.24},
            "semiten_r": {"max_isometric_force": 1200.0, "tendon_slack_length": 0.2}}
    curves = sg.model_curves(toy, ANGLES, hill_overrides=true)
    targets = sg.TargetCurves(np.array(ANGLES), curves["extension"].torque_nm,
                              curves["flexion"].torque_nm, "toy")
    cal = sg.calibrate_strength(toy, targets, reg_nm=0.01)
    assert cal.ext_rms_before_nm > 20
    assert cal.ext_rms_nm < 1.0 and cal.flex_rms_nm < 1.0
    lo, hi = sg.F0_BOUNDS
    assert np.all(cal.f0 >= lo * cal.f0_nominal - 1e-9) and np.all(cal.f0 <= hi * cal.f0_nominal + 1e-9)
    md = sg.calibration_table(cal)
    assert "| RMS |" in md and "vaslat_r" in md
    png = sg.calibration_figure(cal, tmp_path / "fig.png")
    assert png.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ModelError):
        sg.calibrate_strength(toy, targets, bounds={"max_isometric_force": (1.5, 2.0)})


# ----------------------------------------------------------------------------- shared data


def test_anderson_real_table(shared_data: Path) -> None:
    t = sg.target_curves(shared_data, "male", 0, 70.0, 1.75, angles_deg=np.arange(0.0, 121.0, 1.0),
                         include_passive=False)
    # Table 3, knee, male, 18-25: C1 = 0.163, C3 = 1.133 rad (extension); 0.087, 0.522 (flexion)
    assert t.angles_deg[np.argmax(t.extension_nm)] == pytest.approx(np.degrees(1.133), abs=0.6)
    assert t.extension_nm.max() == pytest.approx(0.163 * 70.0 * sg.GRAVITY * 1.75, rel=1e-3)
    assert t.angles_deg[np.argmax(t.flexion_nm)] == pytest.approx(np.degrees(0.522), abs=0.6)


@pytest.mark.slow
def test_default_model_calibration(shared_data: Path) -> None:
    from readysim_mj.mjcf.default_model import load_default

    pkg = load_default()
    t = sg.target_curves(shared_data, "mean", 29.3, 70.29, 1.7691, angles_deg=(15.0, 45.0, 75.0, 105.0))
    cal = sg.calibrate_strength(pkg, t)
    assert cal.flex_rms_nm < cal.flex_rms_before_nm and cal.ext_rms_nm < cal.ext_rms_before_nm
    ext = cal.after["extension"]
    for n in ("vasmed_s_r", "vasint_r"):  # slack over the whole range with Table 3.1's l_ts
        j = ext.muscle_names.index(n)
        assert ext.muscle_force_n[:, j].max() > 100.0


def test_stalled_state_solve_is_continued_in_load_fractions(monkeypatch):
    """A deformable state whose solve stalls (or raises) at the full load is reached by raising
    the muscle and strap forces in fractions, each solve warm-started from the last; a solve
    that converges at once is not repeated; without steps the plain result (or error) stands."""
    import readysim_mj.knee.equilibrium as eq
    from readysim_mj.errors import SolverError

    calls = []

    def fake(view, q, loads, init=None, contact="mujoco"):
        f = loads.muscle_forces["m"] / 100.0
        assert loads.external[0].force[0] / 10.0 == pytest.approx(f)  # the strap scaled alike
        calls.append((round(f, 2), float(np.asarray(init)[0])))
        if f == 1.0 and float(np.asarray(init)[0]) < 0.7:  # full load from far away: stalls
            if mode["raise"]:
                raise SolverError("pulled to a range limit")
            return SimpleNamespace(converged=False, residual_norm=50.0, secondary=np.array([0.1]))
        return SimpleNamespace(converged=True, residual_norm=0.5, secondary=np.array([f]))

    monkeypatch.setattr(eq, "solve_secondary", fake)
    loads = eq.Loads(external=(eq.BodyLoad("tibia_r", force=(10.0, 0.0, 0.0)),), muscle_forces={"m": 100.0})
    for raise_ in (False, True):
        mode = {"raise": raise_}
        calls.clear()
        e = dy._solve_continued(None, np.zeros(3), loads, np.array([0.0]), "mujoco")
        assert e.converged and calls == [(1.0, 0.0), (0.25, 0.0), (0.5, 0.25), (0.75, 0.5), (1.0, 0.75)]
    calls.clear()
    assert dy._solve_continued(None, np.zeros(3), loads, np.array([0.9]), "mujoco").converged
    assert calls == [(1.0, 0.9)]
    mode = {"raise": False}
    assert not dy._solve_continued(None, np.zeros(3), loads, np.array([0.0]), "mujoco", steps=False).converged
    mode = {"raise": True}
    with pytest.raises(SolverError, match="range limit"):
        dy._solve_continued(None, np.zeros(3), loads, np.array([0.0]), "mujoco", steps=False)


def test_unconverged_state_is_retried_from_the_neighbouring_angle(toy: ModelPackage, monkeypatch) -> None:
    """A deformable state that does not converge from the passive pose is tried again from the
    last converged angle's state; the retry's result counts only if it converges, its
    iterations always."""
    real = dy._deformable_point
    calls = []

    def flaky(st, q0, *args, start=None, **kw):
        res = real(st, q0, *args, start=start, **kw)
        ang = round(float(np.degrees(q0[st.i_flex])))
        calls.append((ang, start))
        # 45 deg stalls from the passive pose only; 90 deg from its neighbour too
        if (start is None and ang in (45, 90)) or (start is not None and ang == 90):
            return {**res, "converged": False}
        return res

    monkeypatch.setattr(dy, "_deformable_point", flaky)
    r = dy.isometric_torques(toy, ANGLES, "extension", knee="deformable")
    assert [c[0] for c in calls] == [10, 45, 45, 90, 90]
    assert calls[2][1] is not None and calls[4][1] is not None  # the retries start elsewhere
    assert r.converged.tolist() == [True, True, False]
    assert r.iterations[1] > r.iterations[0] and r.iterations[2] > r.iterations[0]
    # the first angle stalls: after the sweep it is tried from the next converged angle
    calls.clear()

    def first_stalls(st, q0, *args, start=None, **kw):
        res = real(st, q0, *args, start=start, **kw)
        ang = round(float(np.degrees(q0[st.i_flex])))
        calls.append((ang, start))
        return {**res, "converged": False} if (start is None and ang == 10) else res

    monkeypatch.setattr(dy, "_deformable_point", first_stalls)
    r = dy.isometric_torques(toy, ANGLES, "extension", knee="deformable")
    assert [c[0] for c in calls] == [10, 45, 90, 10] and calls[3][1] is not None
    assert r.converged.all()
