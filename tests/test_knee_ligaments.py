"""Blankevoort ligaments as MuJoCo tendon pairs: MuJoCo's own forces against the formula."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import ModelError
from readysim_mj.knee.ligaments import (
    LINEAR_SUFFIX,
    GeomWrap,
    add_blankevoort_ligament,
    blankevoort_force,
    ligament_forces,
    ligament_lengths,
    ligament_params,
    ligament_strain,
    ligament_tendon_ids,
    pair_coefficients,
    set_slack_length,
    slack_variant,
    tendon_jacobian,
    tendon_spring_forces,
)

# world site at (-X0, Y0, 0); moving site at (q, 0, 0) on a slide body along x:
# L(q) = sqrt((X0 + q)^2 + Y0^2), so J = dL/dq = (X0 + q) / L is not 1.
X0, Y0 = 0.04, 0.01


def _base_spec() -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.option.gravity = [0.0, 0.0, 0.0]
    body = spec.worldbody.add_body(name="tibia")
    body.add_joint(name="slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1.0, 0.0, 0.0])
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.005, 0, 0], mass=0.1)
    body.add_site(name="insertion", pos=[0.0, 0.0, 0.0])
    spec.worldbody.add_site(name="origin", pos=[-X0, Y0, 0.0])
    return spec


def _q_for_strain(strain: np.ndarray, l0: float) -> np.ndarray:
    length = l0 * (1.0 + np.asarray(strain))
    return np.sqrt(length**2 - Y0**2) - X0


def _sweep(model, data, q):
    for qi in q:
        data.qpos[0] = qi
        mujoco.mj_forward(model, data)
        yield


L0 = float(np.hypot(X0, Y0))  # slack at q = 0
K, ET = 2500.0, 0.06
STRAINS = np.concatenate(
    [np.linspace(-0.05, 0.2, 101), [0.0, 1e-6, ET - 1e-9, ET, ET + 1e-9, 0.03, 0.1]]
)


@pytest.fixture(scope="module")
def single():
    spec = _base_spec()
    names = add_blankevoort_ligament(spec, "ACL", ["origin", "insertion"], L0, K, ET)
    model = spec.compile()
    return names, model, mujoco.MjData(model)


def test_created_pair_and_compiled_coefficients(single):
    names, model, _ = single
    assert names == ["ACL", "ACL" + LINEAR_SUFFIX]
    b, l1 = pair_coefficients(L0, K, ET)
    assert model.ntendon == 2
    np.testing.assert_array_equal(model.tendon_stiffness, [0.0, 0.0])
    np.testing.assert_array_equal(model.tendon_stiffnesspoly, [[b, 0.0], [-b, 0.0]])
    np.testing.assert_array_equal(model.tendon_lengthspring, [[0.0, L0], [0.0, l1]])
    p = ligament_params(model, "ACL")
    assert p.slack_length == L0
    assert p.transition_strain == pytest.approx(ET, rel=1e-12)
    assert p.linear_stiffness == pytest.approx(K, rel=1e-12)


def test_generalized_spring_force_is_minus_jt_f(single):
    """(a) qfrc_spring from MuJoCo equals -J^T F_blankevoort over slack, toe and linear."""
    _, model, data = single
    q = _q_for_strain(STRAINS, L0)
    n_tension = 0
    for qi, e in zip(q, STRAINS, strict=True):
        data.qpos[0] = qi
        mujoco.mj_forward(model, data)
        length = ligament_lengths(model, data, ["ACL"])[0]
        assert ligament_strain(length, L0) == pytest.approx(e, abs=1e-12)
        f_ref = blankevoort_force(length, L0, K, ET)
        jac = tendon_jacobian(model, data)
        assert jac.shape == (2, 1)
        np.testing.assert_array_equal(jac[0], jac[1])
        assert jac[0, 0] == pytest.approx((X0 + qi) / length, rel=1e-12)
        expected = -jac[0] * f_ref
        if f_ref == 0.0:
            assert data.qfrc_spring[0] == 0.0
        else:
            n_tension += 1
            np.testing.assert_allclose(data.qfrc_spring, expected, rtol=1e-9, atol=0)
        # the spring is the only passive force here
        np.testing.assert_array_equal(data.qfrc_passive, data.qfrc_spring)
    assert n_tension > 50


def test_ligament_forces_read_back_equal_formula(single):
    """(b) ligament_forces() equals blankevoort_force() (1e-9 rel) and is exactly 0 when slack."""
    _, model, data = single
    q = _q_for_strain(STRAINS, L0)
    got, lengths = [], []
    for _ in _sweep(model, data, q):
        got.append(ligament_forces(model, data, ["ACL"])[0])
        lengths.append(data.ten_length[0])
    got = np.array(got)
    ref = blankevoort_force(np.array(lengths), L0, K, ET)
    slack = STRAINS <= 0.0
    np.testing.assert_array_equal(got[slack], 0.0)
    np.testing.assert_allclose(got[~slack], ref[~slack], rtol=1e-9, atol=0)
    assert np.all(got[~slack] > 0)
    # the two tendons separately: quadratic from L0 and "repulsive" quadratic from L1
    data.qpos[0] = _q_for_strain(0.15, L0)
    mujoco.mj_forward(model, data)
    b, l1 = pair_coefficients(L0, K, ET)
    length = data.ten_length[0]
    np.testing.assert_allclose(
        tendon_spring_forces(model, data, ["ACL", "ACL" + LINEAR_SUFFIX]),
        [b * (length - L0) ** 2, -b * (length - l1) ** 2],
        rtol=1e-12,
    )


def test_many_bundles_in_one_model():
    """(b) several bundles with different parameters, some slack, some in toe or linear."""
    spec = _base_spec()
    rng = np.random.default_rng(7)
    n = 12
    l0 = L0 * rng.uniform(0.9, 1.15, n)
    k = rng.uniform(100.0, 5000.0, n)
    et = rng.uniform(0.02, 0.1, n)
    names = [f"lig{i}" for i in range(n)]
    for i in range(n):
        add_blankevoort_ligament(spec, names[i], ["origin", "insertion"], l0[i], k[i], et[i])
    model = spec.compile()
    data = mujoco.MjData(model)
    ids = ligament_tendon_ids(model, names)
    np.testing.assert_array_equal(ids, np.arange(2 * n).reshape(n, 2))
    seen = set()
    for qi in np.linspace(-0.002, 0.01, 25):
        data.qpos[0] = qi
        mujoco.mj_forward(model, data)
        lengths = ligament_lengths(model, data, names)
        got = ligament_forces(model, data, names)
        ref = blankevoort_force(lengths, l0, k, et)
        e = ligament_strain(lengths, l0)
        seen |= set(np.where(e <= 0, 0, np.where(e <= et, 1, 2)).tolist())
        np.testing.assert_array_equal(got[e <= 0], 0.0)
        np.testing.assert_allclose(got[e > 0], ref[e > 0], rtol=1e-9, atol=0)
        np.testing.assert_array_equal(ligament_forces(model, data, ids), got)
        jac = tendon_jacobian(model, data)[0::2]
        np.testing.assert_allclose(data.qfrc_spring, -jac.T @ ref, rtol=1e-9, atol=1e-12)
    assert seen == {0, 1, 2}
    # quasi-static use: mj_inverse at zero velocity/acceleration balances the ligament force
    data.qvel[:] = 0.0
    data.qacc[:] = 0.0
    mujoco.mj_inverse(model, data)
    jac = tendon_jacobian(model, data)[0::2]
    f = ligament_forces(model, data, names)
    assert np.any(f > 0)
    np.testing.assert_allclose(data.qfrc_inverse, jac.T @ f, rtol=1e-9, atol=1e-12)


def test_continuity_at_zero_and_transition():
    """(c) the formula and MuJoCo's force are continuous (C1) at e = 0 and e = e_t."""
    for e0 in (0.0, ET):
        h = 1e-7
        f = blankevoort_force(L0 * (1 + np.array([e0 - h, e0, e0 + h])), L0, K, ET)
        assert abs(f[2] - f[0]) < 2 * K * h
        slope_left = (f[1] - f[0]) / h
        slope_right = (f[2] - f[1]) / h
        assert slope_left == pytest.approx(slope_right, abs=K * 1e-5)
    # value at the transition and slope in the linear region
    assert blankevoort_force(L0 * (1 + ET), L0, K, ET) == pytest.approx(K * ET / 2)
    f = blankevoort_force(L0 * (1 + np.array([0.1, 0.2])), L0, K, ET)
    assert (f[1] - f[0]) / 0.1 == pytest.approx(K)
    # MuJoCo's force across both kinks
    spec = _base_spec()
    add_blankevoort_ligament(spec, "MCL", ["origin", "insertion"], L0, K, ET)
    model = spec.compile()
    data = mujoco.MjData(model)
    for e0 in (0.0, ET):
        vals = []
        for _ in _sweep(model, data, _q_for_strain(np.array([e0 - 1e-7, e0 + 1e-7]), L0)):
            vals.append(ligament_forces(model, data, ["MCL"])[0])
        # no jump: the change over 2e-7 strain is bounded by the largest slope, k
        assert abs(vals[1] - vals[0]) <= 1.001 * K * 2e-7


def test_wrapping_cylinder_path():
    """(d) a path over a cylinder wrap geom with a side site: MuJoCo == formula."""
    spec = mujoco.MjSpec()
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.worldbody.add_site(name="o", pos=[-0.03, 0.0, 0.0])
    spec.worldbody.add_geom(
        name="condyle",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.008, 0.02, 0],
        pos=[0.0, 0.0, 0.0],
        quat=[1, 0, 0, 0],
        contype=0,
        conaffinity=0,
    )  # cylinder axis along z
    spec.worldbody.add_site(name="side", pos=[0.0, -0.02, 0.0])
    body = spec.worldbody.add_body(name="b")
    body.add_joint(name="slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1.0, 0.0, 0.0])
    body.add_joint(name="lift", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0.0, 1.0, 0.0])
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.002, 0, 0], mass=0.1, contype=0, conaffinity=0
    )
    body.add_site(name="i", pos=[0.03, 0.0, 0.0])
    path = ["o", GeomWrap("condyle", "side"), "i"]
    straight = 0.06
    # arc-wrapped length at q = 0: 2 tangents + arc over the cylinder
    r, d = 0.008, 0.03
    wrapped = 2 * np.sqrt(d * d - r * r) + r * (np.pi - 2 * np.arccos(r / d))
    l0 = wrapped * 1.01
    names = add_blankevoort_ligament(spec, "PCL", path, l0, 800.0, 0.05)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert data.ten_length[0] == pytest.approx(wrapped, rel=1e-9)
    assert data.ten_length[0] > straight
    n_tension = 0
    for qx in np.linspace(-0.002, 0.012, 30):
        for qy in (0.0, -0.003):
            data.qpos[:] = [qx, qy]
            mujoco.mj_forward(model, data)
            np.testing.assert_array_equal(data.ten_length[0], data.ten_length[1])
            length = data.ten_length[0]
            ref = blankevoort_force(length, l0, 800.0, 0.05)
            got = ligament_forces(model, data, ["PCL"])[0]
            jac = tendon_jacobian(model, data)[0]
            if ref == 0.0:
                assert got == 0.0
                np.testing.assert_array_equal(data.qfrc_spring, 0.0)
            else:
                n_tension += 1
                assert got == pytest.approx(ref, rel=1e-9)
                np.testing.assert_allclose(data.qfrc_spring, -jac * ref, rtol=1e-9, atol=1e-12)
    assert n_tension > 20
    assert names == ["PCL", "PCL" + LINEAR_SUFFIX]


@pytest.mark.parametrize(
    ("l0", "k", "et", "match"),
    [
        (0.03, -1.0, 0.06, "linear_stiffness"),
        (0.0, 100.0, 0.06, "slack_length"),
        (-0.02, 100.0, 0.06, "slack_length"),
        (float("nan"), 100.0, 0.06, "slack_length"),
        (0.03, float("inf"), 0.06, "linear_stiffness"),
        (0.03, 100.0, 0.0, "transition_strain"),
        (0.03, 100.0, -0.01, "transition_strain"),
        ("abc", 100.0, 0.06, "numbers"),
    ],
)
def test_bad_parameters_raise_model_error(l0, k, et, match):
    """(e) bad parameters raise ModelError, naming the ligament and the parameter."""
    spec = _base_spec()
    with pytest.raises(ModelError, match=match) as info:
        add_blankevoort_ligament(spec, "ALL", ["origin", "insertion"], l0, k, et)
    assert "ALL" in str(info.value)
    assert spec.tendon("ALL") is None


def test_bad_paths_raise_model_error():
    spec = _base_spec()
    spec.worldbody.add_geom(name="box", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.01] * 3)
    spec.worldbody.add_geom(name="cyl", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.01, 0.01, 0])
    cases = [
        (["origin"], "at least 2 sites"),
        (["origin", "nowhere"], "'nowhere' not found"),
        ([GeomWrap("cyl"), "origin", "insertion"], "start and end with a site"),
        (["origin", GeomWrap("cyl"), GeomWrap("cyl"), "insertion"], "adjacent"),
        (["origin", GeomWrap("box"), "insertion"], "sphere or a cylinder"),
        (["origin", GeomWrap("nope"), "insertion"], "'nope' not found"),
        (["origin", GeomWrap("cyl", "noside"), "insertion"], "side site 'noside'"),
        (["origin", 3, "insertion"], "neither a site name"),
    ]
    for path, match in cases:
        with pytest.raises(ModelError, match=match):
            add_blankevoort_ligament(spec, "X", path, 0.03, 100.0)
    add_blankevoort_ligament(spec, "X", ["origin", "insertion"], 0.03, 100.0)
    with pytest.raises(ModelError, match="already exists"):
        add_blankevoort_ligament(spec, "X", ["origin", "insertion"], 0.03, 100.0)
    model = spec.compile()
    data = mujoco.MjData(model)
    with pytest.raises(ModelError, match="not found in the model"):
        ligament_forces(model, data, ["Y"])
    with pytest.raises(ModelError, match="list of ligament names"):
        ligament_forces(model, data, "X")
    with pytest.raises(ModelError, match="shape"):
        ligament_forces(model, data, np.array([0, 1]))
    with pytest.raises(ModelError, match="tendon ids"):
        ligament_forces(model, data, np.array([[0, 7]]))


def test_reference_formula_vectorised_and_errors():
    e = np.array([-0.1, 0.0, 0.03, 0.06, 0.1])
    f = blankevoort_force(0.02 * (1 + e), 0.02, 1000.0, 0.06)
    np.testing.assert_allclose(f, [0.0, 0.0, 1000 * 0.03**2 / 0.12, 30.0, 70.0], rtol=1e-12)
    # broadcasting over bundles
    f2 = blankevoort_force([[0.0212], [0.03]], [0.02, 0.025], [1000.0, 500.0], [0.06, 0.03])
    assert f2.shape == (2, 2)
    with pytest.raises(ModelError):
        blankevoort_force(0.03, 0.02, 100.0, velocity=0.1, damping=-1.0)
    with pytest.raises(ModelError):
        ligament_strain(0.03, 0.0)


def test_damping_reference_and_mujoco_approximation():
    """OpenSim damping: only in tension and lengthening, phased in by a quintic step."""
    l0, k, et, c = 0.02, 1000.0, 0.06, 5.0
    e = np.array([-0.01, 0.0025, 0.005, 0.02, 0.02, 0.02])
    v = np.array([0.1, 0.1, 0.1, 0.1, -0.1, 0.0])
    f = blankevoort_force(l0 * (1 + e), l0, k, et, velocity=v, damping=c)
    spring = blankevoort_force(l0 * (1 + e), l0, k, et)
    u = np.clip(e / 0.01, 0, 1)
    step = 10 * u**3 - 15 * u**4 + 6 * u**5
    np.testing.assert_allclose(
        f - spring, [0, c * 5 * step[1], c * 5 * step[2], c * 5, 0, 0], rtol=1e-12, atol=1e-12
    )
    # MuJoCo: linear tendon damping c / L0 on the first tendon, read back through qfrc_damper
    spec = _base_spec()
    add_blankevoort_ligament(spec, "ACL", ["origin", "insertion"], L0, K, ET, damping=c)
    model = spec.compile()
    data = mujoco.MjData(model)
    assert ligament_params(model, "ACL").damping == pytest.approx(c, rel=1e-12)
    data.qpos[0] = _q_for_strain(0.08, L0)
    data.qvel[0] = 0.05
    mujoco.mj_forward(model, data)
    jac = tendon_jacobian(model, data)[0]
    total = ligament_forces(model, data, ["ACL"], include_damping=True)[0]
    spring_only = ligament_forces(model, data, ["ACL"])[0]
    np.testing.assert_allclose(data.qfrc_damper, -jac * (total - spring_only), rtol=1e-9)
    rate = data.ten_velocity[0] / L0
    assert total - spring_only == pytest.approx(c * rate, rel=1e-9)
    ref = blankevoort_force(data.ten_length[0], L0, K, ET, velocity=data.ten_velocity[0], damping=c)
    assert total == pytest.approx(ref, rel=1e-9)  # same where e > 0.01 and lengthening


def test_disabled_springs_read_zero(single):
    _, model, _ = single
    m = copy.copy(model)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SPRING
    d = mujoco.MjData(m)
    d.qpos[0] = _q_for_strain(0.1, L0)
    mujoco.mj_forward(m, d)
    np.testing.assert_array_equal(d.qfrc_spring, 0.0)
    np.testing.assert_array_equal(ligament_forces(m, d, ["ACL"]), 0.0)


def test_matches_opensim_blankevoort1991ligament():
    """The reference formula (spring + damping) equals OpenSim 4.6's Blankevoort1991Ligament."""
    osim = pytest.importorskip("opensim")
    model = osim.Model()
    body = osim.Body("b", 1.0, osim.Vec3(0), osim.Inertia(0.01))
    model.addBody(body)
    joint = osim.SliderJoint("j", model.getGround(), body)
    model.addJoint(joint)
    lig = osim.Blankevoort1991Ligament()
    lig.setName("lig")
    lig.set_linear_stiffness(1000.0)
    lig.set_slack_length(0.05)
    lig.set_transition_strain(0.06)
    lig.set_damping_coefficient(3.0)
    lig.updGeometryPath().appendNewPathPoint("p0", model.getGround(), osim.Vec3(-0.05, 0.0, 0))
    lig.updGeometryPath().appendNewPathPoint("p1", body, osim.Vec3(0, 0, 0))
    model.addForce(lig)
    state = model.initSystem()
    coord = joint.getCoordinate()
    for e in (-0.02, 0.0, 0.002, 0.005, 0.03, 0.06, 0.15):
        for u in (0.0, 0.2, -0.2):
            coord.setValue(state, 0.05 * e)
            coord.setSpeedValue(state, u)
            model.realizeVelocity(state)
            ref = blankevoort_force(
                lig.getLength(state),
                0.05,
                1000.0,
                0.06,
                velocity=lig.getLengtheningSpeed(state),
                damping=3.0,
            )
            assert float(ref) == pytest.approx(lig.getTotalForce(state), rel=1e-12, abs=1e-12)


def test_set_slack_length_moves_the_law_and_keeps_stiffness():
    """A new slack length gives the pair the law at that slack length: the same linear
    stiffness and transition strain, the damping still c / L0, the metadata updated."""
    spec = _base_spec()
    add_blankevoort_ligament(spec, "LCL", ["origin", "insertion"], L0, K, ET, damping=3.0)
    meta = {"name": "LCL", "tendons": ["LCL", "LCL" + LINEAR_SUFFIX], "slack_length": L0,
            "linear_stiffness": K, "transition_strain": ET}
    l0 = 0.9 * L0
    set_slack_length(spec, meta, l0)
    assert meta["slack_length"] == l0
    model = spec.compile()
    p = ligament_params(model, "LCL")
    assert p.slack_length == pytest.approx(l0, rel=1e-12)
    assert p.linear_stiffness == pytest.approx(K, rel=1e-12)
    assert p.transition_strain == pytest.approx(ET, rel=1e-12)
    assert p.damping == pytest.approx(3.0, rel=1e-12)
    data = mujoco.MjData(model)
    q = _q_for_strain(np.array([0.02, 0.2]), L0)  # strains 2 and 20 % of the old slack length
    for _ in _sweep(model, data, q):
        length = data.ten_length[0]
        assert ligament_forces(model, data, ["LCL"])[0] == pytest.approx(
            float(blankevoort_force(length, l0, K, ET)), rel=1e-9)
    with pytest.raises(ModelError, match="slack_length"):
        set_slack_length(spec, meta, -1.0)


def test_slack_variant_saves_loads_and_reuses(tmp_path):
    """slack_variant on the committed default package: only the chosen bundles change, the
    package on disk says so, a second call with the same record reuses it, another rebuilds."""
    from readysim_mj.mjcf import default_model as dm
    from readysim_mj.mjcf.package import load_package, read_meta

    pkg = load_package(dm.default_package_path())
    names = [lg["name"] for lg in pkg.meta["ligaments"]]
    assert len(names) >= 2
    chosen = names[:2]
    out = tmp_path / "tight"
    v = slack_variant(pkg, chosen, 0.9, out)
    assert v.path == out and (out / "model.xml").is_file()
    rec = read_meta(out)["ligament_slack"]
    assert rec["factor"] == 0.9 and rec["ligaments"] == sorted(chosen)
    for lg, lv in zip(pkg.meta["ligaments"], v.meta["ligaments"], strict=True):
        a, b = ligament_params(pkg.model, lg["name"]), ligament_params(v.model, lg["name"])
        f = 0.9 if lg["name"] in chosen else 1.0
        assert b.slack_length == pytest.approx(f * a.slack_length, rel=1e-12), lg["name"]
        assert lv["slack_length"] == pytest.approx(f * lg["slack_length"], rel=1e-12)
        assert b.linear_stiffness == pytest.approx(a.linear_stiffness, rel=1e-9)
    # nothing else moved: bodies, joints, muscles' tendons
    np.testing.assert_allclose(v.model.body_pos, pkg.model.body_pos, atol=1e-12)
    np.testing.assert_array_equal(v.model.jnt_range, pkg.model.jnt_range)
    assert v.model.ntendon == pkg.model.ntendon and v.model.nu == pkg.model.nu
    stamp = (out / "model.xml").stat().st_mtime_ns
    again = slack_variant(pkg, list(reversed(chosen)), 0.9, out)
    assert (out / "model.xml").stat().st_mtime_ns == stamp
    assert ligament_params(again.model, chosen[0]).slack_length == pytest.approx(
        0.9 * ligament_params(pkg.model, chosen[0]).slack_length, rel=1e-12)
    other = slack_variant(pkg, chosen, 0.8, out)
    assert read_meta(out)["ligament_slack"]["factor"] == 0.8
    assert ligament_params(other.model, chosen[0]).slack_length == pytest.approx(
        0.8 * ligament_params(pkg.model, chosen[0]).slack_length, rel=1e-12)
    with pytest.raises(ModelError, match="unknown bundles"):
        slack_variant(pkg, ["no_such_bundle"], 0.9, tmp_path / "x")
    with pytest.raises(ModelError, match="positive"):
        slack_variant(pkg, chosen, 0.0, tmp_path / "y")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
