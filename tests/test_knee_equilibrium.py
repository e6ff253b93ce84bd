"""Quasi-static equilibrium of secondary coordinates (readysim_mj.knee.equilibrium)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import ModelError, SolverError
from readysim_mj.knee.equilibrium import (
    BodyLoad,
    Loads,
    evaluate_residual,
    settle_by_simulation,
    solve_secondary,
)
from readysim_mj.knee.kinematics import compose_zxy, decompose_zxy, relative
from readysim_mj.mjcf.package import ModelPackage

R_BALL = 0.05
ANCHOR = (0.03, 0.0, -1.0)
K_TENDON = 2000.0  # N/m
L0 = 0.5  # m: the tendon is stretched, so it pulls the ball down into the plane
K_CONTACT = 1e5  # solref -stiffness
IMP = 0.9
MASS = 1.0



def _spring_package(spec):
    """Close a test model: the spring tendon centre-anchor, compiled, with x/z secondary coordinates."""
    t = spec.add_tendon(name="spring")
    t.wrap_site("centre")
    t.wrap_site("anchor")
    t.stiffness = [K_TENDON, 0.0, 0.0]
    t.springlength = [L0, L0]
    model = spec.compile()
    meta = {
        "coordinates": [
            {"name": n, "joint": n, "motion_type": "translational", "range": [-0.5, 0.5], "default": 0.0,
             "role": "secondary"}
            for n in ("x", "z")
        ],
        "joints": [{"joint": n, "coordinate": n, "function": None} for n in ("x", "z")],
    }
    return ModelPackage(path=None, model=model, spec=spec, meta=meta)


def _ball_package() -> ModelPackage:
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.gravity = [0.0, 0.0, 0.0]
    w = spec.worldbody
    w.add_site(name="anchor", pos=list(ANCHOR))
    plane = w.add_geom(name="plane", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1])
    plane.contype, plane.conaffinity = 0, 0
    b = w.add_body(name="ball", pos=[0, 0, 0])
    b.add_joint(name="x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], range=[-0.5, 0.5])
    b.add_joint(name="z", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1], range=[-0.5, 0.5])
    g = b.add_geom(name="ball", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[R_BALL, 0, 0], mass=MASS)
    g.contype, g.conaffinity = 0, 0
    b.add_site(name="centre")
    p = spec.add_pair(geomname1="plane", geomname2="ball", condim=1)
    p.solref = [-K_CONTACT, -10.0]
    p.solimp = [IMP, IMP, 0.001, 0.5, 2.0]
    return _spring_package(spec)


def _analytic() -> tuple[float, float]:
    """x = anchor x; z from k_t (L - L0) = c d, L = z + 1, d = R - z.

    MuJoCo's soft contact at rest: f = k' imp^2 d / ((1 - imp) A), with k' = K / dmax^2 for
    solref = (-K, -B) (XML reference, solref) and A = 1 / m: c = K m / (1 - imp) for dmin = dmax.
    """
    c = _contact_rate()
    # k_t (z + 1 - L0) = c (R - z)
    z = (c * R_BALL - K_TENDON * (1.0 - L0)) / (K_TENDON + c)
    return ANCHOR[0], z


def _contact_rate() -> float:
    return K_CONTACT / (1.0 - IMP) * MASS


@pytest.fixture(scope="module")
def ball() -> ModelPackage:
    return _ball_package()


def test_ball_equilibrium_matches_analytic(ball):
    e = solve_secondary(ball, {}, Loads(), init={"x": -0.02, "z": 0.06})
    assert e.converged, e.reason
    x, z = _analytic()
    assert e.coordinate("x") == pytest.approx(x, abs=1e-6)
    assert e.coordinate("z") == pytest.approx(z, abs=1e-7)
    assert np.all(np.abs(e.residual) < 1.0)  # 1 N on a 1e6 N/m contact: 1 um
    assert e.iterations < 30


def test_ball_fd_and_auto_jacobian_agree(ball):
    a = solve_secondary(ball, {}, Loads(), init={"x": 0.0, "z": 0.05}, jacobian="auto", tol_force=1e-5)
    b = solve_secondary(ball, {}, Loads(), init={"x": 0.0, "z": 0.05}, jacobian="fd", tol_force=1e-5)
    assert a.converged and b.converged
    np.testing.assert_allclose(a.secondary, b.secondary, atol=1e-7)


def test_ball_external_load_shifts_equilibrium(ball):
    # 100 N down on the ball: overlap grows by 100 / (k_t + c)
    e0 = solve_secondary(ball, {}, Loads(), init={"x": 0.03, "z": 0.04})
    e1 = solve_secondary(ball, {}, Loads(external=(BodyLoad("ball", force=(0, 0, -100.0)),)), init=e0)
    c = _contact_rate()
    assert e1.converged
    assert e0.coordinate("z") - e1.coordinate("z") == pytest.approx(100.0 / (K_TENDON + c), rel=1e-4)
    # without the load, the residual is minus the load
    r = evaluate_residual(ball, e1.coordinates, Loads())
    assert r[1] == pytest.approx(-100.0, rel=1e-6)  # the force needed to hold it there


def test_ball_bad_initial_guess_converges_or_says_so(ball):
    e = solve_secondary(ball, {}, Loads(), init={"x": 0.5, "z": 0.5}, max_iter=200)
    if e.converged:
        assert e.coordinate("z") == pytest.approx(_analytic()[1], abs=1e-6)
    else:
        assert e.reason and e.residual_norm > 1


def test_nonconvergence_is_flagged(ball):
    e = solve_secondary(ball, {}, Loads(), init={"x": 0.2, "z": 0.3}, max_iter=1)
    assert not e.converged
    assert "iterations" in e.reason or "stalled" in e.reason


def test_pulling_apart_raises(ball):
    with pytest.raises(SolverError, match="pull"):
        solve_secondary(ball, {}, Loads(external=(BodyLoad("ball", force=(0, 0, 1e6)),)),
                        init={"x": 0.03, "z": 0.04}, max_iter=200)


def test_bad_inputs_raise_model_error(ball):
    with pytest.raises(ModelError):
        solve_secondary(ball, {"nope": 1.0}, Loads())
    with pytest.raises(ModelError):
        solve_secondary(ball, {}, Loads(external=(BodyLoad("nobody"),)))
    with pytest.raises(ModelError):
        solve_secondary(ball, {}, Loads(), init=np.zeros(5))


def test_simulation_reaches_same_state(ball):
    sim = settle_by_simulation(ball, {}, Loads(), init={"x": 0.0, "z": 0.045}, damping_translation=200.0,
                               max_time=5.0, tol_force=1e-2)
    assert sim.converged
    x, z = _analytic()
    assert sim.secondary[1] == pytest.approx(z, abs=1e-6)
    assert sim.secondary[0] == pytest.approx(x, abs=1e-4)


def test_contact_report(ball):
    e = solve_secondary(ball, {}, Loads(), init={"x": 0.03, "z": 0.04})
    # no contact meshes in meta: no contact entries; ligaments: none
    assert e.contacts == {}
    assert e.ligament_force.shape == (0,)


def test_zxy_roundtrip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        c = np.concatenate([rng.uniform(-1.2, 1.2, 3) * [1, 0.5, 0.5], rng.uniform(-0.05, 0.05, 3)])
        np.testing.assert_allclose(decompose_zxy(compose_zxy(c)), c, atol=1e-12)
    A, B = compose_zxy([0.3, 0.1, -0.2, 0.01, 0.02, 0.0]), compose_zxy([0.5, 0, 0, 0, 0, 0.01])
    np.testing.assert_allclose(relative(A, A @ B), B, atol=1e-12)


@pytest.mark.slow
def test_lenhart_knee_convention_and_passive_flexion(shared_data, tmp_path):
    from readysim_mj.knee.experiments import passive_flexion
    from readysim_mj.knee.kinematics import KNEE_NAMES, PF_NAMES, body_transform, knee_coordinates
    from readysim_mj.mjcf.build import ConvertOptions, convert_osim

    pkg = convert_osim(shared_data / "lenhart2015" / "lenhart2015.osim", tmp_path / "pkg",
                       ConvertOptions(visual_meshes=False, cache_dir=tmp_path / "cache"))
    # the decomposition of MuJoCo's body poses gives back the coordinates
    cmap = pkg.coordinate_map()
    q = {"knee_flex_r": 0.7, "knee_add_r": 0.05, "knee_rot_r": -0.1, "knee_tx_r": 0.003, "knee_ty_r": -0.002,
         "knee_tz_r": 0.001, "pf_flex_r": 0.4, "pf_rot_r": 0.03, "pf_tilt_r": -0.05, "pf_tx_r": 0.05,
         "pf_ty_r": -0.01, "pf_tz_r": 0.004}
    d = mujoco.MjData(pkg.model)
    d.qpos[:] = cmap.qpos(q)
    mujoco.mj_kinematics(pkg.model, d)
    k = knee_coordinates(*(body_transform(pkg.model, d, b) for b in ("femur_distal_r", "tibia_proximal_r",
                                                                      "patella_r")))
    for n in KNEE_NAMES + PF_NAMES:
        assert k[n] == pytest.approx(q[n], abs=1e-9), n
    sw = passive_flexion(pkg, [0.0, 5.0, 10.0])
    assert np.all(np.isfinite(sw.secondary))
    assert np.all(sw.tf_force > 0)
    # a frame may stall where a contact normal jumps between two faces of a convex piece
    # (a discontinuity of the contact force); each such frame must say so
    assert sw.converged.sum() >= 2
    assert all(r for r in sw.reasons)
    assert all(c == r.startswith("converged") for c, r in zip(sw.converged, sw.reasons, strict=True))
    # the patella tracks in the trochlea and the tibia stays within a few mm of the femur
    assert np.all(sw.pf_force > 0)
    i = sw.secondary_names.index("knee_ty_r")
    assert np.all(np.abs(sw.secondary[:, i]) < 0.01)


# ----------------------------------------------------------------------------- pair culling


def _boxes_package() -> ModelPackage:
    """A slider carrying 3 small boxes over a row of 40 boxes, every box pair an explicit pair
    (most far apart), held down on them by a tendon spring."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
    w = spec.worldbody
    w.add_site(name="anchor", pos=[0.0, 0.0, -1.0])
    floor = []
    for i in range(40):
        g = w.add_geom(name=f"f{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.004, 0.004, 0.004],
                       pos=[-0.16 + 0.008 * i, 0.0, -0.004])
        g.contype, g.conaffinity = 0, 0
        floor.append(g.name)
    b = w.add_body(name="slider", pos=[0, 0, 0])
    b.add_joint(name="x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], range=[-0.5, 0.5])
    b.add_joint(name="z", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1], range=[-0.5, 0.5])
    top = []
    for i, x in enumerate((-0.006, 0.0, 0.006)):
        g = b.add_geom(name=f"t{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.003, 0.003, 0.002],
                       pos=[x, 0.0, 0.002], mass=0.1)
        g.contype, g.conaffinity = 0, 0
        top.append(g.name)
    b.add_site(name="centre")
    for ga in floor:
        for gb in top:
            p = spec.add_pair(geomname1=ga, geomname2=gb, condim=1)
            p.solref = [-2e4, -10.0]
            p.solimp = [0.5, 0.95, 0.002, 0.5, 2.0]
            p.margin = 0.0005
    return _spring_package(spec)


def test_culling_keeps_the_residual_exact():
    from readysim_mj.knee.equilibrium import CULL_DISTANCE

    pkg = _boxes_package()
    full = mujoco.MjData(pkg.model)
    cmap = pkg.coordinate_map()
    loads = Loads(external=(BodyLoad("slider", force=(3.0, 0.0, 0.0)),))
    # positions sliding along the row: contacts appear and vanish, the culled set must follow
    for x in np.linspace(-0.05, 0.05, 23):
        for z in (-0.0003, 0.0002, 0.003):
            q = np.array([x, z])
            r = evaluate_residual(pkg, q, loads)
            full.qpos[:] = cmap.qpos(q)
            mujoco.mj_inverse(pkg.model, full)
            from readysim_mj.knee.equilibrium import load_forces

            ref = cmap.jacobian(q).T @ (full.qfrc_inverse - load_forces(pkg.model, full, loads))
            np.testing.assert_allclose(r, ref, rtol=1e-9, atol=1e-9)
    e = solve_secondary(pkg, {}, loads, init={"x": 0.0, "z": 0.0})
    assert e.converged, e.reason
    assert 0 < e.active_pairs < pkg.model.npair  # far pairs culled
    assert e.tol_force == 0.1 and e.tol_torque == 0.01
    assert np.all(np.abs(e.residual) <= 0.1)
    assert CULL_DISTANCE > 0


def test_stated_tolerances_and_jacobian(ball):
    e = solve_secondary(ball, {}, Loads(), init={"x": 0.0, "z": 0.05}, tol_force=0.5)
    assert e.converged and e.tol_force == 0.5
    assert e.residual_norm <= 1.0
    assert e.jacobian is not None and e.jacobian.shape == (2, 2)
    # the z-z entry is the contact + tendon stiffness (N/m)
    assert e.jacobian[1, 1] == pytest.approx(K_TENDON + _contact_rate(), rel=0.05)
    with pytest.raises(ModelError):
        solve_secondary(ball, {}, Loads(), tol_force=0.0)


def test_model_view_and_load_forces(ball):
    from readysim_mj.knee.equilibrium import load_forces, model_view

    view = model_view(ball.model, ball.coordinate_map(), ("z", "x"))
    e = solve_secondary(view, {}, Loads(), init={"x": 0.0, "z": 0.05})
    assert e.secondary_names == ("z", "x")
    x, z = _analytic()
    assert e.coordinate("z") == pytest.approx(z, abs=1e-6)
    d = mujoco.MjData(ball.model)
    mujoco.mj_kinematics(ball.model, d)
    mujoco.mj_comPos(ball.model, d)
    f = load_forces(ball.model, d, Loads(external=(BodyLoad("ball", force=(0.0, 0.0, -7.0)),)))
    np.testing.assert_allclose(f, [0.0, -7.0], atol=1e-12)
    with pytest.raises(ModelError):
        model_view(ball.model, ball.coordinate_map(), ("nope",))


def test_default_model_settle_is_the_shared_solver():
    from readysim_mj.mjcf import default_model as dm
    from readysim_mj.mjcf.package import load_package

    pkg = load_package(dm.default_package_path())
    cmap = pkg.coordinate_map()
    q0 = cmap.defaults.copy()
    q0[cmap.index("knee_flex_r")] = dm.REFERENCE_KNEE_FLEX
    res = dm.settle(pkg.model, cmap, q0, dm.standard_load())
    assert res.converged and res.residual < 1e-2
    # the same point through solve_secondary on a view of the model
    from readysim_mj.knee.equilibrium import model_view

    e = solve_secondary(model_view(pkg.model, cmap, dm.SECONDARY), res.q, dm._loads(dm.standard_load()),
                        tol_force=1e-2, tol_torque=1e-2)
    assert e.converged and e.iterations == 0
    sec = [cmap.index(n) for n in dm.SECONDARY]
    d = mujoco.MjData(pkg.model)
    r = dm._residual(pkg.model, d, cmap, res.q, np.array(sec), dm.standard_load())
    np.testing.assert_allclose(r, e.residual, atol=1e-9)
    assert np.max(np.abs(r)) == pytest.approx(res.residual)


def test_slot_model_keeps_the_residual_exact(monkeypatch):
    """With fewer pair slots than pairs the solver evaluates on a slot model holding only the
    near pairs (50 slots for 120 pairs); residuals equal the full model's."""
    from readysim_mj.knee import equilibrium as eq

    monkeypatch.setattr(eq, "SLOT_PAIRS", 50)
    eq._CACHE.clear()
    pkg = _boxes_package()
    full = mujoco.MjData(pkg.model)
    cmap = pkg.coordinate_map()
    loads = Loads(external=(BodyLoad("slider", force=(3.0, 0.0, 0.0)),))
    for x in np.linspace(-0.05, 0.05, 17):
        for z in (-0.0003, 0.0002, 0.003):
            q = np.array([x, z])
            r = evaluate_residual(pkg, q, loads)
            full.qpos[:] = cmap.qpos(q)
            mujoco.mj_inverse(pkg.model, full)
            ref = cmap.jacobian(q).T @ (full.qfrc_inverse - eq.load_forces(pkg.model, full, loads))
            np.testing.assert_allclose(r, ref, rtol=1e-9, atol=1e-9)
    ctx = next(iter(eq._CACHE.values()))
    assert ctx.model.npair == 50 and ctx.model_full.npair == pkg.model.npair == 120
    e = solve_secondary(pkg, {}, loads, init={"x": 0.0, "z": 0.0})
    assert e.converged, e.reason
    assert 0 < e.active_pairs < 50
    eq._CACHE.clear()


def test_slot_overflow_shrinks_the_budget_or_raises(monkeypatch):
    """More near pairs than slots: the nearest fill the slots and the validity budget drops
    below the first one left out; more pairs *in contact* than slots is an error."""
    from readysim_mj.errors import SolverError
    from readysim_mj.knee import equilibrium as eq

    monkeypatch.setattr(eq, "SLOT_PAIRS", 50)
    eq._CACHE.clear()
    pkg = _boxes_package()
    ctx = eq._context(pkg)
    cull = ctx.cull
    assert cull is not None and cull.full is not None
    n = pkg.model.npair
    cull.pdist = cull.margin0 + np.linspace(0.0001, 0.0012, n)  # 120 pairs within 1.2 mm
    eq._set_active(cull, ctx.model, 0.001)
    assert cull.n_active == 50
    rel = cull.pdist - cull.margin0
    assert np.all(rel[:50] <= cull.budget) and np.all(rel[50:] > cull.budget)
    np.testing.assert_array_equal(ctx.model.pair_geom1, pkg.model.pair_geom1[:50])
    np.testing.assert_allclose(ctx.model.pair_margin, pkg.model.pair_margin[:50])
    cull.pdist = cull.margin0 - 0.0001 * np.ones(n)  # all touching
    with pytest.raises(SolverError):
        eq._set_active(cull, ctx.model, 0.001)
    eq._CACHE.clear()


def test_default_model_contacts_use_the_geoms_form():
    """The built-in default model's pairs name primitive geoms ("geoms"), not meshes."""
    from readysim_mj.mjcf.default_model import load_default

    pkg = load_default()
    e = solve_secondary(pkg, {"knee_flex_r": 0.5}, max_iter=5)
    names = {p["name"] for p in pkg.meta["contact"]["pairs"]}
    assert set(e.contacts) == names
    assert e.contacts["tf_medial"].body == "tibia_proximal_r"
    assert e.contacts["pf_medial"].body == "patella_r"
    loaded = [c for c in e.contacts.values() if c.magnitude > 0]
    assert loaded and all(c.n_contacts >= 1 and np.all(np.isfinite(c.cop)) for c in loaded)


def test_balance_by_muscles_not_crossing_the_coordinate_raises():
    from readysim_mj.knee.equilibrium import MuscleBalance
    from readysim_mj.mjcf.default_model import load_default

    pkg = load_default()
    with pytest.raises(ModelError, match="do not cross"):
        evaluate_residual(pkg, {}, Loads(balance=MuscleBalance("ankle_flex_r", ("glmax1_r",))))
    # a muscle that crosses it still balances
    r = evaluate_residual(pkg, {}, Loads(balance=MuscleBalance("ankle_flex_r", ("soleus_r",))))
    assert np.all(np.isfinite(r))
