"""Moment arms: tendon excursion and effective (d tau / dF) moment arms
(readysim_mj.muscles.moment_arms)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import ModelError
from readysim_mj.knee.equilibrium import Loads, evaluate_residual, solve_secondary
from readysim_mj.mjcf.package import ModelPackage
from readysim_mj.muscles.moment_arms import (
    effective_moment_arms,
    holding_force,
    tendon_lengths,
    tendon_moment_arms,
    with_roles,
)

K_TX = 3000.0  # N/m: spring of the secondary slide


def _knee_package(coupled: bool = False) -> ModelPackage:
    """A planar 'knee': hinge ``flex`` (about -z), then a secondary slide ``tx`` (x, spring
    K_TX) carrying the 'tibia'; optionally a dependent slide ``ty = 0.02 flex^2`` (a coupled
    coordinate). Two spatial tendons from the world (the 'thigh') to the tibia: ``flexor``
    behind (-x) and ``extensor`` in front (+x), the latter over a wrap cylinder."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.gravity = [0.0, 0.0, 0.0]
    w = spec.worldbody
    w.add_site(name="o_flexor", pos=[-0.04, 0.30, 0.0])
    w.add_site(name="o_extensor", pos=[0.05, 0.30, 0.0])
    w.add_site(name="side", pos=[0.09, 0.0, 0.0])
    wrap = w.add_geom(name="condyle", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.03, 0.05, 0], pos=[0, 0, 0])
    wrap.contype, wrap.conaffinity = 0, 0
    shank = w.add_body(name="shank")
    shank.add_joint(name="flex", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, -1], range=[-1.0, 2.5])
    g = shank.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0], mass=0.5)
    g.contype, g.conaffinity = 0, 0
    tib = shank.add_body(name="tibia")
    j = tib.add_joint(name="tx", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], range=[-0.1, 0.1])
    j.stiffness = [K_TX, 0.0, 0.0]
    if coupled:
        tib.add_joint(name="ty", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0], range=[-0.1, 0.1])
    g = tib.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, -0.05, 0, 0, -0.4, 0], size=[0.02, 0, 0],
                     mass=2.0)
    g.contype, g.conaffinity = 0, 0
    tib.add_site(name="i_flexor", pos=[-0.03, -0.08, 0.0])
    tib.add_site(name="i_extensor", pos=[0.035, -0.07, 0.0])
    t = spec.add_tendon(name="flexor")
    t.wrap_site("o_flexor")
    t.wrap_site("i_flexor")
    t = spec.add_tendon(name="extensor")
    t.wrap_site("o_extensor")
    t.wrap_geom("condyle", "side")
    t.wrap_site("i_extensor")
    model = spec.compile()
    coords = [
        {"name": "flex", "motion_type": "rotational", "range": [-1.0, 2.5], "default": 0.0, "role": "primary"},
        {"name": "tx", "motion_type": "translational", "range": [-0.1, 0.1], "default": 0.0, "role": "secondary"},
    ]
    joints = [{"joint": "flex", "coordinate": "flex", "function": None},
              {"joint": "tx", "coordinate": "tx", "function": None}]
    if coupled:
        joints.append({"joint": "ty", "coordinate": "flex",
                       "function": {"type": "PolynomialFunction", "coefficients": [0.02, 0.0, 0.0]}})
    muscles = [{"name": n, "tendon": n, "actuator": n, "max_isometric_force": 1000.0} for n in ("flexor", "extensor")]
    return ModelPackage(path=None, model=model, spec=spec, meta={"coordinates": coords, "joints": joints,
                                                                 "muscles": muscles})


@pytest.fixture(scope="module")
def knee() -> ModelPackage:
    return _knee_package()


@pytest.fixture(scope="module")
def coupled() -> ModelPackage:
    return _knee_package(coupled=True)


def _fd_moment_arm(pkg, q: np.ndarray, j: int, h: float = 1e-6) -> np.ndarray:
    qp, qm = q.copy(), q.copy()
    qp[j] += h
    qm[j] -= h
    return -(tendon_lengths(pkg, qp) - tendon_lengths(pkg, qm))[0] / (2 * h)


def test_tendon_moment_arms_match_finite_differences_through_coupling(coupled):
    flex = np.radians([0.0, 20.0, 45.0, 70.0, 100.0])
    Q = np.array([[f, 0.004] for f in flex])
    ma = tendon_moment_arms(coupled, Q)
    assert ma.moment_arm.shape == (5, 2, 2)
    assert ma.coordinate_names == ("flex", "tx")
    for i, q in enumerate(Q):
        for j in range(2):
            np.testing.assert_allclose(ma.moment_arm[i, :, j], _fd_moment_arm(coupled, q, j), atol=1e-7)
    # the coupling matters: without the chain rule through ty = 0.02 flex^2 it would differ
    plain = tendon_moment_arms(_knee_package(coupled=False), Q)
    assert np.max(np.abs(plain.moment_arm[:, :, 0] - ma.moment_arm[:, :, 0])) > 1e-3
    # lengths agree with tendon_lengths, and the wrapped extensor really wraps
    np.testing.assert_allclose(ma.length, tendon_lengths(coupled, Q))


def test_tendon_moment_arm_signs_and_lookup(knee):
    ma = tendon_moment_arms(knee, [{"flex": 0.3}], coordinates=["flex"])
    # flex turns the tibia about -z: the posterior (-x) insertion moves up (shortens the flexor)
    assert ma.of("flexor", "flex")[0] > 0.01
    assert ma.of("extensor", "flex")[0] < -0.01
    with pytest.raises(ModelError):
        ma.of("nope", "flex")
    with pytest.raises(ModelError):
        tendon_moment_arms(knee, {"flex": 0.0}, muscles=["missing"])
    with pytest.raises(ModelError):
        tendon_moment_arms(knee, np.zeros((2, 5)))


def test_holding_force_is_the_coordinate_residual(knee):
    loads = Loads(muscle_forces={"flexor": 100.0}, gravity=False)
    e = solve_secondary(knee, {"flex": 0.5}, loads, init={"tx": 0.0}, tol_force=1e-8)
    tau = holding_force(knee, e.coordinates, loads, "flex")
    r = tendon_moment_arms(knee, e.coordinates[None, :], ["flexor"], ["flex"]).moment_arm[0, 0, 0]
    # the holder balances the flexor's torque F r (no other force acts about flex)
    assert tau == pytest.approx(-100.0 * r, rel=1e-6)
    view = with_roles(knee, secondary=("flex",))
    assert [c["role"] for c in view.meta["coordinates"]] == ["secondary", "secondary"]
    assert [c["role"] for c in knee.meta["coordinates"]] == ["primary", "secondary"]  # unchanged


def _linearised(pkg, loads: Loads, flex: float) -> tuple[np.ndarray, np.ndarray]:
    """r_eff = -dL/dq_f + K_fs K_ss^-1 dL/dq_s from finite differences of the residuals."""
    e = solve_secondary(pkg, {"flex": flex}, loads, init={"tx": 0.0}, tol_force=1e-9)
    view = with_roles(pkg, secondary=("flex",))  # residual order: flex, tx
    q = e.coordinates.copy()
    K = np.zeros((2, 2))
    h = 1e-6
    for j in range(2):
        qp, qm = q.copy(), q.copy()
        qp[j] += h
        qm[j] -= h
        K[:, j] = (evaluate_residual(view, qp, loads) - evaluate_residual(view, qm, loads)) / (2 * h)
    dL = -tendon_moment_arms(pkg, q[None, :], ["flexor", "extensor"], ["flex", "tx"]).moment_arm[0]
    r_eff = -dL[:, 0] + K[0, 1] / K[1, 1] * dL[:, 1]
    return r_eff, -dL[:, 0]


@pytest.mark.parametrize("scheme", ["robust", "central", "forward"])
def test_effective_moment_arm_matches_linearisation(knee, scheme):
    loads = Loads(muscle_forces={"flexor": 300.0, "extensor": 200.0}, gravity=False)
    # one-sided schemes err by O(dF) (curvature of tau(F)); central by O(dF^2)
    dF = 2.0 if scheme == "central" else 0.2
    res = effective_moment_arms(knee, [30.0, 60.0], coordinate="flex", base_loads=loads, dF=dF,
                                scheme=scheme, tol_force=1e-9, tol_torque=1e-10)
    for i, a in enumerate((30.0, 60.0)):
        want, tendon = _linearised(knee, loads, np.radians(a))
        np.testing.assert_allclose(res.moment_arm[i], want, atol={"central": 1e-6, "forward": 5e-5}.get(scheme, 1e-4))
        np.testing.assert_allclose(res.tendon_moment_arm[i], tendon, atol=1e-9)
        # the deformation matters here: effective and tendon moment arms differ by > 1 mm
        assert np.max(np.abs(want - tendon)) > 1e-3


def test_effective_equals_tendon_moment_arm_when_held(knee):
    loads = Loads(muscle_forces={"flexor": 300.0}, gravity=False)
    res = effective_moment_arms(knee, 45.0, coordinate="flex", base_loads=loads, hold=("tx",),
                                pose={"tx": 0.01}, scheme="forward")
    assert res.held == ("tx",)
    np.testing.assert_allclose(res.moment_arm, res.tendon_moment_arm, atol=1e-9)
    assert res.tendon_moment_arm[0, 0] > 0.01


def test_effective_moment_arm_bad_input(knee):
    with pytest.raises(ModelError):
        effective_moment_arms(knee, 30.0, coordinate="flex", dF=-1.0)
    with pytest.raises(ModelError):
        effective_moment_arms(knee, 30.0, coordinate="flex", scheme="magic")
    with pytest.raises(ModelError):
        effective_moment_arms(knee, 30.0, coordinate="tx")  # a secondary coordinate
    with pytest.raises(ModelError):
        effective_moment_arms(knee, [30.0, 40.0], coordinate="flex", base_loads=[Loads()])


@pytest.mark.slow
def test_lenhart_effective_moment_arms_sign_and_size(shared_data):
    from readysim_mj.checks.chapter3_checks import lenhart_package

    pkg = lenhart_package(shared_data)
    from readysim_mj.muscles.dynamometer import isometric_torques, protocol_activations

    # the passive-flexion state of chapter 3: protocol muscles at a = 0.05, Hill forces held
    st = isometric_torques(pkg, [45.0], "extension", activations=protocol_activations(pkg, "passive"))
    forces = dict(zip(st.muscle_names, st.muscle_force_n[0], strict=True))
    init = dict(zip(st.secondary_names, st.secondary[0], strict=True))
    res = effective_moment_arms(pkg, [45.0], ["semimem_r", "vaslat_r"], pose={"hip_flex_r": np.radians(60)},
                                base_loads=Loads(muscle_forces=forces, gravity=False), init=init)
    # hamstring flexes, vastus (acting through the patella only) extends: 1 to 8 cm
    assert 0.01 < res.of("semimem_r")[0] < 0.08
    assert -0.08 < res.of("vaslat_r")[0] < -0.01
    assert abs(res.tendon_moment_arm[0, 1]) < 1e-6  # vastus path ends on the patella
