"""The knee solver's elastic-foundation contact (readysim_mj.knee.ef_forces), on a sphere pressed
into a flat sheet by a tendon spring: Hertz-like closed form for the linear two-layer law."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import ModelError, ReadySimError
from readysim_mj.knee.contact_ef import layer_modulus
from readysim_mj.knee.equilibrium import Loads, evaluate_residual, solve_secondary
from readysim_mj.mjcf.package import ModelPackage

R = 0.03  # m: sphere radius of the cap
H = 0.002  # m: each layer's thickness
E, NU = 1e6, 0.45
K_T = 1000.0  # N/m tendon spring
L0 = 0.9  # m: the spring pulls the cap down with ~100 N


def _write_obj(path, v, f) -> None:
    with open(path, "w") as fh:
        fh.writelines(f"v {a:.9f} {b:.9f} {c:.9f}\n" for a, b, c in v)
        fh.writelines(f"f {i + 1} {j + 1} {k + 1}\n" for i, j, k in f)


def _grid(half: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A flat square sheet in z = 0, normals +z (counter-clockwise seen from above)."""
    s = np.linspace(-half, half, n + 1)
    xx, yy = np.meshgrid(s, s, indexing="ij")
    v = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    f = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1
            f += [(a, b, c), (a, c, d)]
    return v, np.array(f)


def _cap(theta_max: float, n_theta: int, n_phi: int) -> tuple[np.ndarray, np.ndarray]:
    """The lower cap of a sphere of radius R centred at (0, 0, R): outward normals (down)."""
    v = [(0.0, 0.0, 0.0)]
    for i in range(1, n_theta + 1):
        th = theta_max * i / n_theta
        for k in range(n_phi):
            ph = 2 * np.pi * k / n_phi
            v.append((R * np.sin(th) * np.cos(ph), R * np.sin(th) * np.sin(ph), R - R * np.cos(th)))
    f = []
    for k in range(n_phi):
        f.append((0, 1 + (k + 1) % n_phi, 1 + k))
    for i in range(1, n_theta):
        r0, r1 = 1 + (i - 1) * n_phi, 1 + i * n_phi
        for k in range(n_phi):
            k1 = (k + 1) % n_phi
            f += [(r0 + k, r0 + k1, r1 + k1), (r0 + k, r1 + k1, r1 + k)]
    v, f = np.array(v), np.array(f)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    if n[:, 2].mean() > 0:  # make them point away from the centre (down at the pole)
        f = f[:, ::-1]
    return v, f


def _spring_rig(base_name: str, base_geom: dict) -> mujoco.MjSpec:
    """A base body (geom ``base_geom``) and a sphere cap of radius R on x/z slides, pulled down
    onto it by the tendon spring; no collision (contype 0)."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.gravity = [0.0, 0.0, 0.0]
    w = spec.worldbody
    w.add_site(name="anchor", pos=[0.0, 0.0, -1.0])
    base = w.add_body(name=base_name, pos=[0, 0, 0])
    base.add_geom(name=f"{base_name}_g", contype=0, conaffinity=0, mass=1.0, **base_geom)
    cap = w.add_body(name="cap", pos=[0, 0, 0])
    cap.add_joint(name="x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], range=[-0.05, 0.05])
    cap.add_joint(name="z", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1], range=[-0.01, 0.05])
    cap.add_geom(name="cap_g", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[R, 0, 0], pos=[0, 0, R],
                 contype=0, conaffinity=0, mass=0.5)
    cap.add_site(name="centre")
    t = spec.add_tendon(name="spring")
    t.wrap_site("centre")
    t.wrap_site("anchor")
    t.stiffness = [K_T, 0.0, 0.0]
    t.springlength = [L0, L0]
    return spec


def _slide_meta(contact: dict) -> dict:
    """Package metadata of the rig: x and z secondary, ``contact`` as meta['contact']."""
    return {
        "coordinates": [
            {"name": n, "joint": n, "motion_type": "translational", "range": r, "default": 0.0,
             "role": "secondary"} for n, r in (("x", [-0.05, 0.05]), ("z", [-0.01, 0.05]))
        ],
        "joints": [{"joint": n, "coordinate": n, "function": None} for n in ("x", "z")],
        "contact": contact,
    }


def _package(tmp_path) -> ModelPackage:
    spec = _spring_rig("plate", {"type": mujoco.mjtGeom.mjGEOM_BOX, "size": [0.02, 0.02, 0.001],
                                 "pos": [0, 0, -0.001]})
    model = spec.compile()
    _write_obj(tmp_path / "plate.obj", *_grid(0.02, 40))
    _write_obj(tmp_path / "cap.obj", *_cap(0.6, 30, 48))
    layer = {"thickness": H, "use_variable_thickness": False, "elastic_modulus": E, "poissons_ratio": NU}
    meta = _slide_meta({
        "meshes": [{"name": "cap_cart", "body": "cap", "mesh_file": str(tmp_path / "cap.obj"), **layer},
                   {"name": "plate_cart", "body": "plate", "mesh_file": str(tmp_path / "plate.obj"),
                    **layer}],
        "pairs": [{"name": "c", "target": "cap_cart", "casting": "plate_cart",
                   "elastic_foundation_formulation": "linear", "min_proximity": 0.0,
                   "max_proximity": 0.01}],
    })
    return ModelPackage(path=None, model=model, spec=spec, meta=meta)


@pytest.fixture(scope="module")
def cap(tmp_path_factory):
    return _package(tmp_path_factory.mktemp("ef"))


def _analytic_depth(force: float) -> float:
    """Linear two-layer law p = K d / (2 H) on a paraboloid: F = (K / 2H) pi R delta^2."""
    k = float(layer_modulus(E, NU))
    return float(np.sqrt(force * 2 * H / (k * np.pi * R)))


def test_sphere_on_sheet_matches_the_closed_form(cap):
    e = solve_secondary(cap, None, init={"x": 0.0005, "z": 0.0}, contact="ef")
    assert e.converged and e.contact_model == "ef", e.reason
    delta = -e.coordinate("z")
    spring = K_T * (1.0 - delta - L0)
    c = e.contacts["c"]
    # in equilibrium the contact carries the spring (exactly, to the solver's tolerance) ...
    assert c.magnitude == pytest.approx(spring, abs=0.2)
    assert c.total[2] < 0  # the cap pushes the sheet (the casting body) down
    # ... and the depth is the closed form's within the meshes' discretisation
    assert delta == pytest.approx(_analytic_depth(spring), rel=0.03)
    assert abs(e.coordinate("x")) < 1e-4
    assert np.all(np.isfinite(c.cop)) and abs(c.cop[0]) < 5e-4 and abs(c.cop[1]) < 5e-4
    a = np.sqrt(2 * R * delta)  # contact radius of the paraboloid
    assert c.area == pytest.approx(np.pi * a * a, rel=0.1)
    assert c.medial + c.lateral == pytest.approx(c.magnitude, rel=0.01)


def test_residual_is_history_free_and_smooth(cap):
    """Hints and candidate sets are speed-ups only: the residual at a pose does not depend on
    the poses visited before, and it is smooth on the micrometre scale."""
    q0 = np.array([0.0003, -0.0009])
    r0 = evaluate_residual(cap, q0, contact="ef")
    for z in (-0.0002, -0.0015, 0.004, -0.0009):
        evaluate_residual(cap, np.array([0.001, z]), contact="ef")
    np.testing.assert_array_equal(evaluate_residual(cap, q0, contact="ef"), r0)
    zs = -0.0009 + np.linspace(-5e-6, 5e-6, 21)
    rz = np.array([evaluate_residual(cap, np.array([0.0003, z]), contact="ef")[1] for z in zs])
    second = np.diff(rz, 2)
    slope = np.diff(rz).mean()
    assert np.max(np.abs(second)) < 0.05 * abs(slope)


def test_frozen_plane_stiffness_matches_finite_differences(cap):
    e = solve_secondary(cap, None, init={"x": 0.0, "z": -0.0005}, contact="ef")
    assert e.jacobian is not None
    x = e.secondary.copy()
    h = 1e-6
    J = np.zeros((2, 2))
    for j in range(2):
        xp = x.copy()
        xp[j] += h
        J[:, j] = (evaluate_residual(cap, xp, contact="ef") - evaluate_residual(cap, x, contact="ef")) / h
    assert e.jacobian[1, 1] == pytest.approx(J[1, 1], rel=0.05)


def test_contact_mode_is_checked(cap):
    with pytest.raises(ModelError, match="contact must be one of"):
        solve_secondary(cap, None, contact="hertz")
    nomesh = ModelPackage(path=None, model=cap.model, spec=cap.spec,
                          meta={k: v for k, v in cap.meta.items() if k != "contact"})
    with pytest.raises(ModelError, match="contact='ef' needs contact pairs"):
        solve_secondary(nomesh, None, contact="ef")
    broken = dict(cap.meta)
    broken["contact"] = {**cap.meta["contact"],
                         "meshes": [dict(m, mesh_file="/nonexistent/cap.obj") for m in cap.meta["contact"]["meshes"]]}
    bad = ModelPackage(path=None, model=cap.model, spec=cap.spec, meta=broken)
    with pytest.raises(ReadySimError, match="cap.obj"):
        solve_secondary(bad, None, contact="ef")
    # "auto" falls back to MuJoCo's contact (none in this model) and says which law it used
    e = solve_secondary(bad, None, Loads(), init={"x": 0.0, "z": 0.02}, contact="auto", max_iter=1)
    assert e.contact_model == "mujoco"
    assert "cap.obj" in e.contact_note  # the fallback says why


# ------------------------------------------------------------------ fast path = full evaluation


def _full(p, T):
    """The pair's elastic foundation at T with no candidate set, hint or cache."""
    from readysim_mj.knee import contact_ef as ef
    from readysim_mj.knee.ef_forces import SIDE_LIMIT

    return ef.ef_contact(p.target, p.casting, T, p.formulation, p.lumped, p.min_proximity,
                         p.max_proximity, index=p.index, side_limit=SIDE_LIMIT)


def _assert_same(res, full) -> None:
    np.testing.assert_array_equal(res.target_tri, full.target_tri)
    scale = max(float(np.max(np.abs(full.pressure))), 1e-300)
    np.testing.assert_allclose(res.pressure, full.pressure, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(res.depth, full.depth, rtol=0, atol=1e-9 * max(full.depth.max(), 1e-300))
    fs = max(float(np.linalg.norm(full.force)), 1e-300)
    np.testing.assert_allclose(res.force, full.force, rtol=0, atol=1e-9 * fs)
    np.testing.assert_allclose(res.moment, full.moment, rtol=0, atol=1e-9 * fs * 0.05)
    np.testing.assert_allclose(res.comp_force, full.comp_force, rtol=0, atol=1e-9 * fs)
    assert res.area == pytest.approx(full.area, rel=1e-12)


def test_fast_path_matches_the_full_evaluation_along_a_path(cap):
    """Candidate sets, their records, hints and the ray cache change no result: at every pose
    of a solver-like path (tiny steps, jumps beyond the probe's validity, returns to earlier
    poses) each pair's result equals a full ef_contact evaluation."""
    from readysim_mj.knee import ef_forces as eff

    m = cap.model
    d = mujoco.MjData(m)
    ec = eff.ef_contacts(m, cap.meta["contact"])
    rng = np.random.default_rng(3)
    path = [(0.0005, -0.0006)]
    for step in range(60):
        x, z = path[-1]
        if step % 9 == 8:  # a jump (the candidate set must be renewed) ...
            x, z = x + rng.choice([-1, 1]) * 0.004, -0.0012 + 0.0008 * rng.random()
        elif step % 13 == 12:  # ... or a return to an earlier pose (a kept probe)
            x, z = path[rng.integers(len(path))]
        elif step % 4 == 3:  # a line search's: tenths of a millimetre
            x, z = x + rng.normal(0, 3e-4), z + rng.normal(0, 1e-4)
        else:  # the Newton steps: tiny
            x, z = x + rng.normal(0, 2e-6), z + rng.normal(0, 2e-6)
        path.append((x, z))
    for x, z in path:
        d.qpos[:] = [x, z]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        q = eff.ef_generalized(ec, m, d)
        (p,) = ec.pairs
        T = eff._relative(d, p.target_body, p.casting_body)
        full = _full(p, T)
        assert full.force.any()
        _assert_same(p.last, full)
        qf = np.zeros(m.nv)
        eff._apply(m, d, p, full.force, full.moment, qf)
        np.testing.assert_allclose(q, qf, rtol=1e-9, atol=1e-12)
    (p,) = ec.pairs
    assert p.cache.queried < 0.5 * len(path) * len(p.casting.faces)  # the cache served rays ...
    assert p.probes < 30  # ... and kept probes were reused (jumps back and forth)


def test_ray_cache_reuses_only_the_kdtree_candidates():
    """A ray cache reuses a casting row's nearest target centre / 16 nearest only while they
    are the KD-tree's, at drifting points (reused), jumped points and far ones."""
    from readysim_mj.knee import contact_ef as ef

    v, f = _cap(0.8, 30, 48)
    tgt = ef.make_ef_mesh(v, f, "cap")
    idx = ef.target_index(tgt)
    rng = np.random.default_rng(0)
    n = 300
    src = ef.make_ef_mesh(*_grid(0.01, 13), "sheet")  # only its triangle count matters
    cache = ef.ray_cache(src, idx)
    rows = np.arange(n)
    reused = [0, 0]
    base = tgt.centres[rng.choice(len(tgt.centres), n)] + rng.normal(0, 3e-4, (n, 3))
    k = ef.RAY_K
    for step in range(16):
        if step == 8:
            base = base + rng.normal(0, 3e-3, (n, 3))  # a jump
        o = base + rng.normal(0, (1e-6, 3e-5, 1e-4)[step % 3], (n, 3))
        if step == 11:
            o[:20] += np.array([0.0, 0.0, 0.03])  # far from the mesh
        same1, samek = ef._reuse(o, rows, cache)
        _, want = idx.tree.query(o, k=k)
        np.testing.assert_array_equal(cache.near[rows[same1], 0], want[same1, 0])
        np.testing.assert_array_equal(np.sort(cache.near[rows[samek]], axis=1),
                                      np.sort(want[samek], axis=1))
        reused[0] += int(same1.sum())
        reused[1] += int(samek.sum())
        # renew half the rows' nearest only and the other half's sets (as ef_contact does)
        a, b = np.flatnonzero(~same1 & (rows % 2 == 0)), np.flatnonzero(~samek & (rows % 2 == 1))
        np.testing.assert_array_equal(ef._query(o[a], rows[a], idx, cache, 2)[:, 0], want[a, 0])
        np.testing.assert_array_equal(ef._query(o[b], rows[b], idx, cache, k + 1)[:, :k], want[b])
    assert min(reused) > 0 and cache.queried > 0


def test_cached_ef_contact_matches_at_random_poses():
    """ef_contact with a ray cache, subset and hint equals the plain call at poses that jump
    (rotations included) and drift."""
    from readysim_mj.knee import contact_ef as ef

    tgt = ef.make_ef_mesh(*_cap(0.6, 30, 48), "cap", thickness=H)
    cst = ef.make_ef_mesh(*_grid(0.02, 40), "sheet", thickness=H)
    idx = ef.target_index(tgt)
    cache = ef.ray_cache(cst, idx)
    rng = np.random.default_rng(1)
    hint = np.full(len(cst.faces), -1, np.int64)
    T = np.eye(4)
    hits = 0
    for step in range(30):
        if step % 5 == 0:
            ang = rng.normal(0, 0.05, 3)
            c, s = np.cos(ang[0]), np.sin(ang[0])
            T = np.eye(4)
            T[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.array(
                [[np.cos(ang[1]), 0, np.sin(ang[1])], [0, 1, 0], [-np.sin(ang[1]), 0, np.cos(ang[1])]])
            T[:3, 3] = [rng.normal(0, 2e-3), rng.normal(0, 2e-3), 0.0008 + 4e-4 * rng.random()]
        else:  # drifts: micrometres to near a millimetre
            T = T.copy()
            T[:3, 3] += rng.normal(0, (3e-6, 1e-4, 6e-4)[step % 3], 3)
        full = ef.ef_contact(tgt, cst, T, "nonlinear", index=idx, side_limit=0.00025)
        fast = ef.ef_contact(tgt, cst, T, "nonlinear", index=idx, side_limit=0.00025,
                             subset=np.arange(len(cst.faces)), hint=hint, cache=cache)
        _assert_same(fast, full)
        hint = fast.target_tri.copy()
        hits += int(np.count_nonzero(full.target_tri >= 0))
    assert hits > 1000
    with pytest.raises(ModelError, match="ray cache"):
        ef.ef_contact(tgt, cst, T, index=idx, side_limit=0.00025, cache=ef.ray_cache(tgt, idx))


def _primitive_package(kind: str) -> ModelPackage:
    """A sphere of radius R pressed by the tendon spring onto a box face (kind 'box') or onto a
    second sphere of radius R (kind 'sphere'): primitive geoms, no contact meshes."""
    geom = ({"type": mujoco.mjtGeom.mjGEOM_BOX, "size": [0.015, 0.012, 0.002], "pos": [0, 0, -0.002]}
            if kind == "box" else
            {"type": mujoco.mjtGeom.mjGEOM_SPHERE, "size": [R, 0, 0], "pos": [0, 0, -R]})
    spec = _spring_rig("base", geom)
    model = spec.compile()
    meta = _slide_meta({"pairs": [{"name": "c", "geoms": ["cap_g", "base_g"],
                                   "normal_stiffness_n_per_m": 2.0e5}]})
    return ModelPackage(path=None, model=model, spec=spec, meta=meta)


@pytest.mark.parametrize("kind", ["box", "sphere"])
def test_primitive_pair_elastic_foundation_matches_its_closed_form(kind):
    from readysim_mj.knee.ef_forces import (
        PRIMITIVE_LAYER_THICKNESS,
        PRIMITIVE_POISSON,
        PRIMITIVE_REFERENCE_DEPTH,
        primitive_layer,
    )

    pkg = _primitive_package(kind)
    pair = pkg.meta["contact"]["pairs"][0]
    r_eff = R if kind == "box" else R / 2
    e_mod = primitive_layer(pkg.model, pair)
    k_over_h = float(layer_modulus(e_mod, PRIMITIVE_POISSON)) / (2 * PRIMITIVE_LAYER_THICKNESS)
    # the layer is chosen so that pi R (K / H) d_ref^2 = K_n d_ref
    assert np.pi * r_eff * k_over_h * PRIMITIVE_REFERENCE_DEPTH == pytest.approx(2.0e5, rel=1e-9)
    # MuJoCo's contact is not what the solver balances here: "auto" keeps it, "ef" replaces it
    e = solve_secondary(pkg, None, init={"x": 0.0003, "z": 0.0}, contact="ef")
    assert e.converged and e.contact_model == "ef", e.reason
    delta = -e.coordinate("z")
    spring = K_T * (1.0 - delta - L0)
    assert e.contacts["c"].magnitude == pytest.approx(spring, abs=0.2)
    assert delta == pytest.approx(np.sqrt(spring / (np.pi * r_eff * k_over_h)), rel=0.03)
    assert abs(e.coordinate("x")) < 1e-4
    # a stiffer layer (meta['contact']['ef_modulus_scale']) presses in less: d ~ (F / K)^(1/2)
    stiff = ModelPackage(path=None, model=pkg.model, spec=pkg.spec,
                         meta={**pkg.meta, "contact": {**pkg.meta["contact"], "ef_modulus_scale": 4.0}})
    e4 = solve_secondary(stiff, None, init={"x": 0.0003, "z": 0.0}, contact="ef")
    assert e4.converged
    spring4 = K_T * (1.0 + e4.coordinate("z") - L0)
    # (the shallower contact, radius ~3 mm, spans few of the icospheres' ~1.1 mm facets)
    assert -e4.coordinate("z") == pytest.approx(np.sqrt(spring4 / (4 * np.pi * r_eff * k_over_h)),
                                                rel=0.03 if kind == "box" else 0.05)


def test_primitive_pair_errors_are_clear():
    from readysim_mj.knee.ef_forces import ef_contacts

    pkg = _primitive_package("box")
    no_k = {"pairs": [{"name": "c", "geoms": ["cap_g", "base_g"]}]}
    with pytest.raises(ModelError, match="normal_stiffness_n_per_m"):
        ef_contacts(pkg.model, no_k, primitives=True)
    with pytest.raises(ModelError, match="not in the model"):
        ef_contacts(pkg.model, {"pairs": [{"name": "c", "geoms": ["cap_g", "nope"],
                                           "normal_stiffness_n_per_m": 1e5}]}, primitives=True)
    with pytest.raises(ModelError, match="ef_modulus_scale"):
        ef_contacts(pkg.model, {**pkg.meta["contact"], "ef_modulus_scale": -1}, primitives=True)
    # without primitives=True (the solver's "auto"), primitive pairs keep MuJoCo's contact
    assert ef_contacts(pkg.model, pkg.meta["contact"]) is None


def test_pipeline_knee_loads_use_the_solvers_contact_law(cap):
    """The run's knee loads at a pose are the elastic foundation's, the law that settled the
    pose, not MuJoCo's convex-hull collision: the same force and centre of pressure as the
    solver's equilibrium reports."""
    from readysim_mj.pipeline.run import knee_loads

    e = solve_secondary(cap, None, init={"x": 0.0005, "z": 0.0}, contact="ef")
    assert e.converged, e.reason
    qpos = cap.coordinate_map().qpos(e.coordinates)
    kn = knee_loads(cap, np.zeros(2), np.vstack([qpos, qpos]), show_progress=False)
    assert kn.contact_names == ("c",) and kn.contact_law == "elastic foundation"
    c = e.contacts["c"]
    np.testing.assert_allclose(kn.contact_force[1, 0], c.total, atol=1e-6 * max(1.0, c.magnitude))
    d = mujoco.MjData(cap.model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(cap.model, d)
    bid = mujoco.mj_name2id(cap.model, mujoco.mjtObj.mjOBJ_BODY, "plate")
    cop_world = d.xpos[bid] + d.xmat[bid].reshape(3, 3) @ c.cop
    np.testing.assert_allclose(kn.contact_cop[0, 0], cop_world, atol=1e-9)
    assert kn.contact_count[0, 0] > 0
    # apart from contact (z raised 5 mm): no force, no centre of pressure
    q2 = qpos.copy()
    q2[cap.coordinate_map().links[1].qpos_adr] += 0.005
    far = knee_loads(cap, np.zeros(1), q2[None], show_progress=False)
    assert np.all(far.contact_force == 0) and np.all(np.isnan(far.contact_cop))


def test_holding_force_uses_the_contact_law_of_the_solve(cap):
    """The generalized force that holds a solved pose is evaluated with the contact law that
    solved it: zero on a free coordinate at its elastic-foundation equilibrium, the whole
    contact force when the other law (no MuJoCo contact on this rig) is asked instead."""
    from readysim_mj.muscles.moment_arms import holding_force

    e = solve_secondary(cap, None, init={"x": 0.0005, "z": 0.0}, contact="ef")
    assert e.converged, e.reason
    same = holding_force(cap, e.coordinates, None, "z", contact="ef")
    other = holding_force(cap, e.coordinates, None, "z", contact="mujoco")
    assert abs(same) <= 0.2  # the solver's force tolerance (0.1 N) with margin
    assert abs(other) == pytest.approx(e.contacts["c"].magnitude, rel=0.02)
