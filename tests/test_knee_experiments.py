"""Knee kinematics convention, dynamic-MRI protocol helpers, quadriceps balance, load effect."""

from __future__ import annotations

from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import ModelError
from readysim_mj.knee import experiments as ex
from readysim_mj.knee.kinematics import (
    KNEE_NAMES,
    PF_NAMES,
    check_rigid,
    compose_zxy,
    decompose_zxy,
    knee_coordinates,
    model_knee_coordinates,
    relative,
)

# The converter's realisation of a JAM CustomJoint (three parent-frame slides, then hinges
# about -z, x, y of the moving frame), with a femur that is itself rotated and moved.
_CHAIN = """
<mujoco>
  <worldbody>
    <body name="thigh" pos="0.1 0.9 -0.05" euler="20 -35 60">
      <joint name="hip" axis="0 0 1"/>
      <geom type="sphere" size="0.01" mass="1"/>
      <body name="femur_distal_r" pos="0.01 -0.4 0.02" euler="5 10 -15">
        <geom type="sphere" size="0.01" mass="1"/>
        <body name="tibia_proximal_r">
          <joint name="knee_tx_r" type="slide" axis="1 0 0"/>
          <joint name="knee_ty_r" type="slide" axis="0 1 0"/>
          <joint name="knee_tz_r" type="slide" axis="0 0 1"/>
          <joint name="knee_flex_r" axis="0 0 -1"/>
          <joint name="knee_add_r" axis="1 0 0"/>
          <joint name="knee_rot_r" axis="0 1 0"/>
          <geom type="sphere" size="0.01" mass="1"/>
        </body>
        <body name="patella_r">
          <joint name="pf_tx_r" type="slide" axis="1 0 0"/>
          <joint name="pf_ty_r" type="slide" axis="0 1 0"/>
          <joint name="pf_tz_r" type="slide" axis="0 0 1"/>
          <joint name="pf_flex_r" axis="0 0 -1"/>
          <joint name="pf_rot_r" axis="1 0 0"/>
          <joint name="pf_tilt_r" axis="0 1 0"/>
          <geom type="sphere" size="0.01" mass="1"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _chain_at(values: dict[str, float]):
    m = mujoco.MjModel.from_xml_string(_CHAIN)
    d = mujoco.MjData(m)
    for name, v in values.items():
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]] = v
    mujoco.mj_kinematics(m, d)
    return m, d


def test_compose_decompose_roundtrip():
    rng = np.random.default_rng(1)
    for _ in range(50):
        c = np.concatenate([rng.uniform(-1.2, 1.2, 3), rng.uniform(-0.1, 0.1, 3)])
        np.testing.assert_allclose(decompose_zxy(compose_zxy(c)), c, atol=1e-12)
    batch = np.stack([compose_zxy([0.3, 0.1, -0.2, 0.01, -0.02, 0.03])] * 4)
    assert decompose_zxy(batch).shape == (4, 6)


def test_shared_function_reproduces_the_joint_chain_coordinates():
    """Fed the model's body transforms, knee_coordinates returns the joint coordinates."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        vals = {"hip": float(rng.uniform(-1, 1))}
        for names in (KNEE_NAMES, PF_NAMES):
            vals.update(dict(zip(names, np.concatenate([rng.uniform(-0.9, 0.9, 3),
                                                        rng.uniform(-0.06, 0.06, 3)]), strict=True)))
        m, d = _chain_at(vals)
        got = model_knee_coordinates(m, d)
        for n in KNEE_NAMES + PF_NAMES:
            assert got[n] == pytest.approx(vals[n], abs=1e-10), n


def test_knee_coordinates_is_frame_invariant():
    """A common world motion of all three bodies changes nothing (the MRI scanner frame)."""
    rng = np.random.default_rng(3)
    Tf = compose_zxy([0.4, 0.2, -0.3, 0.1, 0.2, 0.3])
    Tt = Tf @ compose_zxy([0.6, 0.02, -0.05, 0.002, -0.001, 0.003])
    Tp = Tf @ compose_zxy([0.5, 0.03, 0.04, 0.05, -0.01, 0.004])
    a = knee_coordinates(Tf, Tt, Tp)
    W = compose_zxy(np.concatenate([rng.uniform(-2, 2, 3), rng.uniform(-1, 1, 3)]))
    b = knee_coordinates(W @ Tf, W @ Tt, W @ Tp)
    for n in a:
        assert b[n] == pytest.approx(a[n], abs=1e-12)
    assert a["knee_flex_r"] == pytest.approx(0.6)
    assert a["pf_tx_r"] == pytest.approx(0.05)
    np.testing.assert_allclose(relative(Tf, Tt), compose_zxy([0.6, 0.02, -0.05, 0.002, -0.001, 0.003]),
                               atol=1e-12)


def test_check_rigid_rejects_non_rigid():
    T = compose_zxy([0.1, 0.2, 0.3, 0, 0, 0])
    check_rigid(T)
    S = T.copy()
    S[:3, :3] *= 1.01
    with pytest.raises(ModelError, match="not rigid"):
        check_rigid(S, "femur")
    M = T.copy()
    M[:3, 0] *= -1  # a mirror
    with pytest.raises(ModelError, match="det"):
        check_rigid(M)
    with pytest.raises(ModelError, match="4x4"):
        check_rigid(np.eye(3))
    N = T.copy()
    N[0, 0] = np.nan
    with pytest.raises(ModelError, match="non-finite"):
        knee_coordinates(N, T, T)


def test_inertia_force_protocol():
    # flexion 5 deg is t = 0: F = (15 - 3) / 0.35; 45 deg is t = 1: F = (-15 - 3) / 0.35
    np.testing.assert_allclose(ex.inertia_force([5.0, 25.0, 45.0]), [12 / 0.35, -3 / 0.35, -18 / 0.35])
    # the measured flexion overshoots 5..45 deg a little: phase clipped
    np.testing.assert_allclose(ex.inertia_force([0.0, 50.0]), [12 / 0.35, -18 / 0.35])


def test_quad_tone_forces_by_max_isometric_force():
    pkg = SimpleNamespace(meta={"muscles": [{"name": "recfem_r", "max_isometric_force": 100.0},
                                            {"name": "vaslat_r", "max_isometric_force": 300.0},
                                            {"name": "soleus_r", "max_isometric_force": 999.0}]})
    f = ex.quad_tone_forces(pkg, 40.0)
    assert f == pytest.approx({"recfem_r": 10.0, "vaslat_r": 30.0})
    assert ex.quad_tone_forces(pkg, 0.0) == {}


def _fake_balance(monkeypatch, torque_of_force):
    """solve_secondary / knee_torque replaced: the knee torque is a function of the quads total."""
    calls = []

    def solve(pkg, pose, loads, init=None, **kw):
        total = sum(loads.muscle_forces.values())
        calls.append(total)
        return SimpleNamespace(converged=True, iterations=3, total=total)

    monkeypatch.setattr(ex, "solve_secondary", solve)
    monkeypatch.setattr(ex, "knee_torque", lambda pkg, e, loads: torque_of_force(e.total))
    pkg = SimpleNamespace(meta={"muscles": [{"name": n, "max_isometric_force": 1000.0}
                                            for n in ex.QUADRICEPS]})
    return pkg, calls


def test_quad_balance_secant_finds_the_force(monkeypatch):
    # gravity needs 9 N m of extension; arm 4 cm growing slightly with force (nonlinear)
    pkg, calls = _fake_balance(monkeypatch, lambda F: -9.0 + 0.04 * F + 2e-6 * F * F)
    qb = ex.solve_quad_balanced(pkg, {}, ex.Loads(), force0=150.0)
    assert qb.balanced and not qb.clipped
    assert abs(qb.knee_torque) <= 0.05
    assert -9.0 + 0.04 * qb.force + 2e-6 * qb.force**2 == pytest.approx(0.0, abs=0.05)
    assert qb.solves == len(calls) <= 5
    assert len(qb.history) == qb.solves


def test_quad_balance_clips_at_zero_force(monkeypatch):
    # the load extends the knee: it would need a negative quadriceps force
    pkg, calls = _fake_balance(monkeypatch, lambda F: 2.0 + 0.04 * F)
    qb = ex.solve_quad_balanced(pkg, {}, ex.Loads(), force0=100.0)
    assert qb.clipped and qb.balanced
    assert qb.force == 0.0
    assert qb.knee_torque == pytest.approx(2.0)


def _dmri_like(flex, pred, meas):
    names = ("knee_flex_r", "knee_add_r")
    return SimpleNamespace(names=names, flexion_deg=np.asarray(flex, float),
                           predicted=np.stack([np.radians(flex), pred], axis=1),
                           measured=np.stack([np.radians(flex), meas], axis=1))


def test_load_effect_matches_bins():
    from readysim_mj.checks.knee_checks import load_effect

    flex = np.array([6.0, 12.0, 17.0, 22.0])
    P = _dmri_like(flex, np.radians([0.0, 0.0, 0.0, 0.0]), np.radians([1.0, 1.0, 1.0, 1.0]))
    inertia = _dmri_like(flex + 1.0, np.radians([1.0, 2.0, 3.0, 4.0]), np.radians([2.0, 2.0, 2.0, 2.0]))
    eff = load_effect(P, inertia, [1])
    dp, dm = eff["knee_add_r"]
    np.testing.assert_allclose(dp, [1.0, 2.0, 3.0, 4.0])  # deg, bins 5, 10, 15, 20
    np.testing.assert_allclose(dm, [1.0, 1.0, 1.0, 1.0])


def test_measured_dmri_frames(shared_data):
    for cond in ("passive", "inertia"):
        T = ex.measured_transforms(shared_data, cond)
        chk = ex.frame_check(T)
        assert chk["orthonormality_err"] < 1e-4 and chk["last_row_err"] == 0.0
        # the model's own frames: patella origin ~5 cm from the femur's, as pf_tx_r's default
        assert 0.04 < chk["femur_patella_dist_min_m"] < chk["femur_patella_dist_max_m"] < 0.065
        k = ex.measured_dmri(shared_data, cond)
        flex = np.degrees(k["knee_flex_r"])
        assert 0.0 < flex.min() < 12.0 and 38.0 < flex.max() < 55.0  # the protocol's 5..45 deg
        # patella flexes with the knee, a little less
        assert np.corrcoef(flex, np.degrees(k["pf_flex_r"]))[0, 1] > 0.95
        assert np.all(np.abs(np.degrees(k["knee_add_r"])) < 5.0)
        assert np.all(np.abs(k["knee_tx_r"]) < 0.01)


def test_dynamic_mri_rejects_bad_input(shared_data):
    from readysim_mj.errors import ReadySimError

    with pytest.raises(ReadySimError, match="condition"):
        ex.dynamic_mri(None, shared_data, "walking")
    with pytest.raises(ReadySimError, match="not found"):
        ex.measured_transforms(shared_data / "nowhere", "passive")


def _plate_stl(path, n: int = 12, size: float = 0.02) -> str:
    """A flat square grid in the x-z plane (y = 0), triangles wound so normals are +y."""
    import trimesh

    g = np.linspace(-size / 2, size / 2, n)
    X, Z = np.meshgrid(g, g)
    v = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], axis=1)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            f += [[a, c, b], [b, c, d]]
    mesh = trimesh.Trimesh(v, np.array(f), process=False)
    assert mesh.face_normals[0] @ [0, 1, 0] > 0.99
    mesh.export(path)
    return str(path)


def test_contact_gaps_signed_offset(tmp_path):
    plate = _plate_stl(tmp_path / "plate.stl")
    meshes = [{"name": n, "body": b, "mesh_file": plate}
              for n, b in (("fem", "femur_distal_r"), ("pat", "patella_r"), ("tib", "tibia_proximal_r"))]
    pkg = SimpleNamespace(meta={"contact": {"meshes": meshes}})
    T = np.stack([np.eye(4)] * 3)
    T[0, 1, 3] = 0.002  # 2 mm off the femoral plate, along its normal
    T[1, 1, 3] = -0.0005  # 0.5 mm through it
    T[2, 1, 3] = 0.01  # beyond the search distance
    g = ex.contact_gaps(pkg, T, T)
    np.testing.assert_allclose(g[:2, 0], [0.002, -0.0005], atol=1e-9)
    assert np.isnan(g[2, 0])
    with pytest.raises(ModelError, match="contact meshes"):
        ex.contact_gaps(SimpleNamespace(meta={"contact": {"meshes": meshes[:1]}}), T, T)


def test_default_model_tone_reaches_every_vastus_unit_and_pf_force_is_summed():
    from readysim_mj.knee.experiments import passive_flexion, quad_tone_forces
    from readysim_mj.mjcf.default_model import load_default

    pkg = load_default()
    tone = quad_tone_forces(pkg, 100.0)
    assert {"vasmed_s_r", "vasmed_m_r", "vasmed_i_r", "vaslat_s_r", "vaslat_i_r", "recfem_r"} <= set(tone)
    assert sum(tone.values()) == pytest.approx(100.0)
    sw = passive_flexion(pkg, np.array([20.0, 40.0]), quad_tone=100.0)
    assert np.all(np.isfinite(sw.pf_force)) and np.all(sw.pf_force > 0)
    assert np.all(np.isfinite(sw.tf_medial)) and np.all(sw.tf_medial > 0)
