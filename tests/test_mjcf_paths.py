"""Muscle and ligament paths: sites, wrap geoms with quadrants, approximations, OpenSim agreement."""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from readysim_mj.io.osim import PathWrap, read_osim
from readysim_mj.knee.ligaments import blankevoort_force, ligament_forces, tendon_jacobian
from readysim_mj.mjcf import paths
from readysim_mj.mjcf.build import ConvertOptions, build, convert_osim

HAS_OPENSIM = importlib.util.find_spec("opensim") is not None
R = 0.1  # m, distance of both muscle ends from the pin axis
RC = 0.03  # m, wrap cylinder radius

# Pin about z at the ground origin; wrap cylinder (axis z) on ground at the pin axis, quadrant +x.
# Muscle: ground (0, R, 0) -> link (0, -R, 0) rotated by q; ligament: ground (R, 0, 0) -> link (R, -R, 0).
OSIM = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000">
<Model name="pulley">
  <Ground name="ground">
    <WrapObjectSet name="wrapobjectset"><objects>
      <WrapCylinder name="cyl"><xyz_body_rotation>0 0 0</xyz_body_rotation><translation>0 0 0</translation>
        <quadrant>{quadrant}</quadrant><radius>{rc}</radius><length>0.2</length></WrapCylinder>
    </objects></WrapObjectSet>
  </Ground>
  <gravity>0 -9.81 0</gravity>
  <BodySet name="bodyset"><objects>
    <Body name="link"><mass>1</mass><mass_center>0 -0.1 0</mass_center><inertia>0.01 0.01 0.01 0 0 0</inertia></Body>
  </objects></BodySet>
  <JointSet name="jointset"><objects>
    <PinJoint name="pin">
      <socket_parent_frame>/ground</socket_parent_frame>
      <socket_child_frame>/bodyset/link</socket_child_frame>
      <coordinates><Coordinate name="q"><range>-1.2 1.2</range></Coordinate></coordinates>
    </PinJoint>
  </objects></JointSet>
  <ForceSet name="forceset"><objects>
    <Millard2012EquilibriumMuscle name="mus">
      <GeometryPath name="geometrypath">
        <PathPointSet><objects>
          <PathPoint name="P1"><socket_parent_frame>/ground</socket_parent_frame><location>0 {r} 0</location></PathPoint>
          <PathPoint name="P2"><socket_parent_frame>/bodyset/link</socket_parent_frame><location>0 -{r} 0</location></PathPoint>
        </objects></PathPointSet>
        <PathWrapSet><objects><PathWrap name="pw"><wrap_object>cyl</wrap_object><method>hybrid</method>
          <range>-1 -1</range></PathWrap></objects></PathWrapSet>
      </GeometryPath>
      <max_isometric_force>800</max_isometric_force>
      <optimal_fiber_length>0.08</optimal_fiber_length>
      <tendon_slack_length>0.1</tendon_slack_length>
      <pennation_angle_at_optimal>0.1</pennation_angle_at_optimal>
    </Millard2012EquilibriumMuscle>
    {extra}
    <Blankevoort1991Ligament name="lig">
      <GeometryPath name="geometrypath"><PathPointSet><objects>
        <PathPoint name="a"><socket_parent_frame>/ground</socket_parent_frame><location>{r} 0 0</location></PathPoint>
        <PathPoint name="b"><socket_parent_frame>/bodyset/link</socket_parent_frame><location>{r} -{r} 0</location></PathPoint>
      </objects></PathPointSet></GeometryPath>
      <linear_stiffness>5000</linear_stiffness>
      <slack_length>0.09</slack_length>
      <transition_strain>0.06</transition_strain>
      <appliesForce>{lig_on}</appliesForce>
    </Blankevoort1991Ligament>
  </objects></ForceSet>
</Model>
</OpenSimDocument>
"""

# A second muscle: a conditional point active over the whole range (kept), one never active
# (dropped), and a moving point whose location functions are constant (exactly a fixed point).
EXTRA = """
    <Millard2012EquilibriumMuscle name="mov">
      <GeometryPath name="geometrypath"><PathPointSet><objects>
        <PathPoint name="P1"><socket_parent_frame>/ground</socket_parent_frame><location>-0.05 0.1 0</location></PathPoint>
        <ConditionalPathPoint name="P2"><socket_parent_frame>/ground</socket_parent_frame>
          <location>-0.08 0.0 0</location><socket_coordinate>/jointset/pin/q</socket_coordinate>
          <range>-3 3</range></ConditionalPathPoint>
        <ConditionalPathPoint name="P3"><socket_parent_frame>/ground</socket_parent_frame>
          <location>-0.5 0.0 0</location><socket_coordinate>/jointset/pin/q</socket_coordinate>
          <range>2 3</range></ConditionalPathPoint>
        <MovingPathPoint name="P4"><socket_parent_frame>/bodyset/link</socket_parent_frame>
          <socket_x_coordinate>/jointset/pin/q</socket_x_coordinate>
          <socket_y_coordinate>/jointset/pin/q</socket_y_coordinate>
          <x_location><Constant><value>-0.02</value></Constant></x_location>
          <y_location><LinearFunction><coefficients>0 -0.12</coefficients></LinearFunction></y_location>
        </MovingPathPoint>
      </objects></PathPointSet></GeometryPath>
      <max_isometric_force>300</max_isometric_force>
      <optimal_fiber_length>0.05</optimal_fiber_length>
      <tendon_slack_length>0.05</tendon_slack_length>
    </Millard2012EquilibriumMuscle>
"""

# A moving point that really moves (x = 0.05 q) next to a fixed one: the fixed-site error is known.
MOVING = """
    <Millard2012EquilibriumMuscle name="slide">
      <GeometryPath name="geometrypath"><PathPointSet><objects>
        <PathPoint name="P1"><socket_parent_frame>/bodyset/link</socket_parent_frame><location>0 0 0.2</location></PathPoint>
        <MovingPathPoint name="P2"><socket_parent_frame>/bodyset/link</socket_parent_frame>
          <socket_x_coordinate>/jointset/pin/q</socket_x_coordinate>
          <x_location><LinearFunction><coefficients>0.05 0</coefficients></LinearFunction></x_location>
        </MovingPathPoint>
      </objects></PathPointSet></GeometryPath>
      <max_isometric_force>300</max_isometric_force>
      <optimal_fiber_length>0.05</optimal_fiber_length>
      <tendon_slack_length>0.05</tendon_slack_length>
    </Millard2012EquilibriumMuscle>
"""


def _write(tmp_path: Path, quadrant="+x", extra="", lig_on="true") -> Path:
    p = tmp_path / "pulley.osim"
    p.write_text(OSIM.format(quadrant=quadrant, rc=RC, r=R, extra=extra, lig_on=lig_on))
    return p


def _wrapped_length(q: np.ndarray) -> np.ndarray:
    """Both ends at distance R from the axis, angle pi - q apart round the +x side."""
    theta = np.pi - q
    tangent = np.sqrt(R * R - RC * RC)
    cover = 2 * np.arccos(RC / R)
    return np.where(theta > cover, 2 * tangent + RC * (theta - cover), 2 * R * np.sin(theta / 2))


def _lengths(pkg, names, qs):
    m, d = pkg.model, mujoco.MjData(pkg.model)
    cmap = pkg.coordinate_map()
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, n) for n in names]
    out, arms = [], []
    for q in qs:
        d.qpos[:] = cmap.qpos(np.array([q]))
        mujoco.mj_fwdPosition(m, d)
        out.append(d.ten_length[ids].copy())
        arms.append(-(tendon_jacobian(m, d) @ cmap.jacobian(np.array([q])))[ids, 0])
    return np.array(out), np.array(arms)


@pytest.fixture
def pulley(tmp_path):
    return convert_osim(_write(tmp_path), tmp_path / "pkg", ConvertOptions(contact=False, visual_meshes=False))


def test_cylinder_quadrant_wrap_matches_analytic_length(pulley):
    qs = np.linspace(-1.2, 1.2, 25)
    length, arm = _lengths(pulley, ["mus"], qs)
    np.testing.assert_allclose(length[:, 0], _wrapped_length(qs), atol=1e-9)
    # moment arm -dL/dq: +rc while wrapped, R cos(theta/2) once the path leaves the cylinder
    h = 1e-6
    expected = -(_wrapped_length(qs + h) - _wrapped_length(qs - h)) / (2 * h)
    np.testing.assert_allclose(arm[:, 0], expected, atol=1e-6)
    assert np.sum(np.isclose(arm[:, 0], RC)) > 10 and np.sum(arm[:, 0] > RC + 1e-3) > 3
    m = pulley.model
    g = m.geom("wrap_cyl")
    assert g.type == mujoco.mjtGeom.mjGEOM_CYLINDER and g.contype == 0 and g.conaffinity == 0
    assert g.group == paths.WRAP_GROUP and m.body_mass[0] == 0.0
    np.testing.assert_allclose(m.site("wrap_cyl_side").pos, [2 * RC, 0, 0])
    assert m.site_bodyid[m.site("mus-P1").id] == 0 and m.body(int(m.site_bodyid[m.site("mus-P2").id])).name == "link"


def test_quadrant_side_decides_the_way_round(tmp_path):
    pkg = convert_osim(_write(tmp_path, quadrant="-x"), tmp_path / "pkg", ConvertOptions(contact=False))
    qs = np.linspace(-1.2, 1.2, 13)
    length, _ = _lengths(pkg, ["mus"], qs)
    np.testing.assert_allclose(length[:, 0], _wrapped_length(-qs), atol=1e-9)  # mirror image


def test_muscle_actuator_and_metadata(pulley):
    m = pulley.model
    a = m.actuator("mus")
    assert a.trntype == mujoco.mjtTrn.mjTRN_TENDON and m.tendon(a.trnid[0]).name == "mus"
    assert a.dyntype == mujoco.mjtDyn.mjDYN_MUSCLE and a.gaintype == mujoco.mjtGain.mjGAIN_MUSCLE
    assert a.gainprm[2] == pytest.approx(800.0)
    lo, hi = a.lengthrange
    ends = _wrapped_length(np.array([1.2, -1.2]))
    assert lo == pytest.approx(ends[0], abs=2e-3) and hi == pytest.approx(ends[1], abs=2e-3) and lo < hi
    meta = {x["name"]: x for x in pulley.meta["muscles"]}["mus"]
    assert meta["tendon"] == "mus" and meta["actuator"] == "mus"
    assert meta["optimal_fiber_length"] == 0.08 and meta["tendon_slack_length"] == 0.1
    assert meta["path_bodies"] == ["ground", "link"] and meta["approximations"] == []
    assert meta["lengthrange"] == pytest.approx([lo, hi])


def test_ligament_law_and_flags(tmp_path):
    pkg = convert_osim(_write(tmp_path, lig_on="false"), tmp_path / "pkg", ConvertOptions(contact=False))
    m, d = pkg.model, mujoco.MjData(pkg.model)
    cmap = pkg.coordinate_map()
    lig = pkg.meta["ligaments"][0]
    assert lig["tendons"] == ["lig", "lig__lin"] and lig["applies_force"] is False
    assert lig["damping_coefficient"] == pytest.approx(0.003) and lig["bodies"] == ["ground", "link"]
    assert m.tendon_damping[m.tendon("lig").id] == 0.0
    for q in np.linspace(-1.2, 1.2, 9):
        d.qpos[:] = cmap.qpos(np.array([q]))
        mujoco.mj_fwdPosition(m, d)
        b = np.array([R * np.cos(q) + R * np.sin(q), R * np.sin(q) - R * np.cos(q), 0.0])
        exact = np.linalg.norm(b - np.array([R, 0.0, 0.0]))
        assert d.ten_length[m.tendon("lig").id] == pytest.approx(exact, abs=1e-12)
        f = ligament_forces(m, d, ["lig"])[0]
        assert f == pytest.approx(float(blankevoort_force(exact, 0.09, 5000.0)), abs=1e-6)
    items = {r["item"]: r for r in pkg.meta["report"]}
    assert "appliesForce" in items["lig"]["detail"]
    assert "damping dropped" in items["ligaments"]["detail"]


def test_moving_and_conditional_points_reported(tmp_path):
    conv = build(read_osim(_write(tmp_path, extra=EXTRA)), ConvertOptions(contact=False))
    mov = {x["name"]: x for x in conv.meta["muscles"]}["mov"]
    ap = {a["point"]: a for a in mov["approximations"]}
    assert ap["mov-P2"]["choice"] == "kept" and ap["mov-P2"]["length_max_error_m"] < 1e-12
    assert ap["mov-P3"]["choice"] == "dropped" and ap["mov-P3"]["length_max_error_m"] < 1e-12
    assert ap["mov-P4"]["type"] == "MovingPathPoint" and ap["mov-P4"]["position_rms_m"] < 1e-12
    assert mov["sites"] == ["mov-P1", "mov-P2", "mov-P4"]
    assert conv.spec.site("mov-P3") is None
    np.testing.assert_allclose(conv.spec.site("mov-P4").pos, [-0.02, -0.12, 0.0], atol=1e-12)
    kinds = {r["item"]: r["kind"] for r in conv.report}
    assert kinds["mov-P2"] == kinds["mov-P3"] == kinds["mov-P4"] == "approximation"


def test_moving_point_on_dependent_slides_is_exact(tmp_path):
    src = _write(tmp_path, extra=MOVING)
    conv = build(read_osim(src), ConvertOptions(contact=False))
    ap = {x["name"]: x for x in conv.meta["muscles"]}["slide"]["approximations"][0]
    assert ap["choice"] == "dependent slides" and ap["length_max_error_m"] < 1e-12
    kinds = {r["item"]: r["kind"] for r in conv.report}
    assert kinds["slide-P2"] == "exact" and kinds["slide-P2-body"] == "approximation"
    link = {j["joint"]: j for j in conv.meta["joints"]}["slide-P2-x"]
    assert link["coordinate"] == "q" and link["function"]["type"] == "LinearFunction"
    pkg = convert_osim(src, tmp_path / "pkg", ConvertOptions(contact=False))
    m = pkg.model
    assert m.body("slide-P2-body").mass[0] == pytest.approx(paths.SLIDE_BODY_MASS)
    assert m.eq("couple_slide-P2-x").data[1] == pytest.approx(0.05)  # linear: exact quartic fit
    # P1 lies on the pin axis: L = sqrt(0.2^2 + (0.05 q)^2) exactly, dL/dq through the map
    qs = np.linspace(-1.2, 1.2, 9)
    length, arm = _lengths(pkg, ["slide"], qs)
    np.testing.assert_allclose(length[:, 0], np.hypot(0.2, 0.05 * qs), atol=1e-12)
    np.testing.assert_allclose(arm[:, 0], -(0.05**2 * qs) / np.hypot(0.2, 0.05 * qs), atol=1e-9)


# A conditional point on ground active for q <= 0 between a ground point and a link point.
CONDITIONAL = """
    <Millard2012EquilibriumMuscle name="cond">
      <GeometryPath name="geometrypath"><PathPointSet><objects>
        <PathPoint name="P1"><socket_parent_frame>/ground</socket_parent_frame><location>0 0.1 0</location></PathPoint>
        <ConditionalPathPoint name="P2"><socket_parent_frame>/ground</socket_parent_frame>
          <location>0.05 0.0 0</location><socket_coordinate>/jointset/pin/q</socket_coordinate>
          <range>-3 0</range></ConditionalPathPoint>
        <PathPoint name="P3"><socket_parent_frame>/bodyset/link</socket_parent_frame><location>0 -0.1 0</location></PathPoint>
      </objects></PathPointSet></GeometryPath>
      <max_isometric_force>300</max_isometric_force>
      <optimal_fiber_length>0.05</optimal_fiber_length>
      <tendon_slack_length>0.05</tendon_slack_length>
    </Millard2012EquilibriumMuscle>
"""


def test_conditional_point_switches_off_on_dependent_slides(tmp_path):
    pkg = convert_osim(_write(tmp_path, extra=CONDITIONAL), tmp_path / "pkg", ConvertOptions(contact=False))
    ap = {x["name"]: x for x in pkg.meta["muscles"]}["cond"]["approximations"][0]
    assert ap["choice"] == "dependent slides"
    qs = np.array([-1.2, -0.6, -0.1, 0.0, 0.3, 0.7, 1.2])  # away from the switch ramp (0, 0 + w)
    qs = qs[(qs <= 0) | (qs > paths.RAMP_MAX)]
    length, _ = _lengths(pkg, ["cond"], qs)
    a, c = np.array([0.0, 0.1]), np.array([0.05, 0.0])
    b = np.stack([0.1 * np.sin(qs), -0.1 * np.cos(qs)], 1)  # link (0, -0.1) rotated by q
    exact = np.where(qs <= 0, np.linalg.norm(c - a) + np.linalg.norm(b - c, axis=1), np.linalg.norm(b - a, axis=1))
    np.testing.assert_allclose(length[:, 0], exact, atol=1e-9)


def test_ellipsoid_geometric_fallback(monkeypatch):
    from readysim_mj.io.osim import WrapObject

    w = WrapObject("e", "WrapEllipsoid", "b", np.zeros(3), np.zeros(3), "all", True, dimensions=np.array([0.01, 0.012, 0.05]))
    kind, _, rot, r, _ = paths.geometric_wrap_approximation(w)
    assert kind == "cylinder" and r == pytest.approx(0.011) and np.allclose(rot[:, 2], [0, 0, 1])
    w2 = WrapObject("e", "WrapEllipsoid", "b", np.zeros(3), np.zeros(3), "all", True, dimensions=np.array([0.03, 0.02, 0.025]))
    kind, _, _, r, _ = paths.geometric_wrap_approximation(w2)
    assert kind == "sphere" and r == pytest.approx(0.025)


def test_bad_paths_raise_model_errors(tmp_path):
    from readysim_mj.errors import ModelError

    bad = OSIM.replace("<wrap_object>cyl</wrap_object>", "<wrap_object>nope</wrap_object>")
    p = tmp_path / "bad.osim"
    p.write_text(bad.format(quadrant="+x", rc=RC, r=R, extra="", lig_on="true"))
    with pytest.raises(ModelError, match="nope"):
        build(read_osim(p), ConvertOptions(contact=False))


@pytest.mark.opensim
@pytest.mark.skipif(not HAS_OPENSIM, reason="opensim 4.6 is not installed")
def test_pulley_matches_opensim(tmp_path):
    from readysim_mj.peer import opensim_peer as peer

    src = _write(tmp_path)
    pkg = convert_osim(src, tmp_path / "pkg", ConvertOptions(contact=False))
    om = peer.load_opensim_model(src)
    qs = np.linspace(-1.1, 1.1, 15)
    ev = peer.evaluate_poses(om, {"q": qs}, markers=False, moment_arm_method="central_difference")
    length, arm = _lengths(pkg, ["mus", "lig"], qs)
    np.testing.assert_allclose(length[:, 0], ev.muscle_lengths[:, 0], atol=1e-6)
    np.testing.assert_allclose(length[:, 1], ev.ligament_lengths[:, 0], atol=1e-9)
    np.testing.assert_allclose(arm[:, 0], ev.muscle_moment_arms[:, 0, 0], atol=1e-4)


# ----------------------------------------------------------------------------- real models


def _compare(shared_data: Path, rel: str, n: int, cache: Path):
    from readysim_mj.peer import opensim_peer as peer

    src = shared_data / rel
    t0 = time.perf_counter()
    pkg = convert_osim(src, cache / "pkg", ConvertOptions(contact=False, visual_meshes=False, cache_dir=cache))
    seconds = time.perf_counter() - t0
    om = peer.load_opensim_model(src)
    poses = peer.sample_poses(om, n, 3, ranges=paths.sample_ranges(pkg.meta, read_osim(src)))
    ev = peer.evaluate_poses(om, poses, markers=False, moment_arm_method="central_difference")
    m, d = pkg.model, mujoco.MjData(pkg.model)
    cmap = pkg.coordinate_map()
    order = [ev.coordinate_names.index(c) for c in cmap.coordinates]
    mus = list(ev.muscle_names)
    ligs = list(ev.ligament_names)
    tid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, x) for x in mus + ligs]
    cols = [cmap.index(c) for c in ev.moment_arm_coordinates]
    lm, lf, arms = [], [], []
    for k in range(n):
        q = ev.coordinates[k, order]
        d.qpos[:] = cmap.qpos(q)
        mujoco.mj_fwdPosition(m, d)
        lm.append(d.ten_length[tid].copy())
        lf.append(ligament_forces(m, d, ligs) if ligs else np.zeros(0))
        arms.append(-(tendon_jacobian(m, d) @ cmap.jacobian(q))[tid[: len(mus)]][:, cols])
    lm, lf, arms = np.array(lm), np.array(lf), np.array(arms)
    sel = np.broadcast_to(ev.moment_arm_mask, arms.shape) & (np.abs(ev.muscle_moment_arms) > 1e-9)
    out = {
        "seconds": seconds,
        "muscle_length_rms_m": float(np.sqrt(np.mean((lm[:, : len(mus)] - ev.muscle_lengths) ** 2))),
        "muscle_moment_arm_rms_m": float(np.sqrt(np.mean((arms - ev.muscle_moment_arms)[sel] ** 2))),
    }
    if ligs:
        out["ligament_length_rms_m"] = float(np.sqrt(np.mean((lm[:, len(mus) :] - ev.ligament_lengths) ** 2)))
        out["ligament_force_rel_err"] = float(
            np.abs(lf - ev.ligament_forces).sum() / max(np.abs(ev.ligament_forces).sum(), 1e-9)
        )
    return out


@pytest.mark.opensim
@pytest.mark.skipif(not HAS_OPENSIM, reason="opensim 4.6 is not installed")
def test_gait10dof18musc_paths_match_opensim(shared_data, tmp_path):
    r = _compare(shared_data, "opensim_gait10dof18musc/gait10dof18musc.osim", 20, tmp_path)
    # no wrap objects; moving/conditional points on dependent slides
    assert r["muscle_length_rms_m"] < 1e-3
    assert r["muscle_moment_arm_rms_m"] < 2e-3


@pytest.mark.slow
@pytest.mark.opensim
@pytest.mark.skipif(not HAS_OPENSIM, reason="opensim 4.6 is not installed")
def test_lenhart2015_paths_match_opensim(shared_data, tmp_path):
    r = _compare(shared_data, "lenhart2015/lenhart2015.osim", 20, tmp_path)
    print(r)
    # per-muscle geoms fitted on lengths and moment arms, only in the segments OpenSim wraps
    assert r["muscle_length_rms_m"] < 1e-3
    assert r["muscle_moment_arm_rms_m"] < 2e-3
    assert r["ligament_length_rms_m"] < 5e-4
    assert r["ligament_force_rel_err"] < 0.02
    before = {p.name for p in tmp_path.iterdir()}
    again = convert_osim(shared_data / "lenhart2015/lenhart2015.osim", tmp_path / "pkg2",
                         ConvertOptions(contact=False, visual_meshes=False, cache_dir=tmp_path))
    # warm cache: the same fitted paths, and no new cache entries
    assert {p.name for p in tmp_path.iterdir()} - before == {"pkg2"}
    first = (tmp_path / "pkg" / "model.xml").read_text()
    assert (tmp_path / "pkg2" / "model.xml").read_text() == first and again.model.ntendon > 0


# ----------------------------------------------------------------------------- approximated wraps


def test_geom_goes_only_into_the_segments_opensim_wraps():
    pts = [paths._Point(k, "b", np.zeros(3)) for k in (1, 2, 3, 4)]
    pw = PathWrap("ell", "hybrid", np.array([-1, -1]), None)
    wg = paths.WrapGeom("ell", "WrapEllipsoid", "b", "wrap_ell", "", "sphere", np.zeros(3),
                        np.array([1.0, 0, 0, 0]), 0.01, 0.0, "fit", ["m"], segments={"m": [2]})
    seq = paths._path_sequence(paths._Quiet(), "m", pts, [pw], {"ell": wg})
    assert [s if isinstance(s, str) else s.geom for s in seq] == ["m-P1", "m-P2", "wrap_ell", "m-P3", "m-P4"]
    wg.segments = None  # no OpenSim: every segment of the range
    seq = paths._path_sequence(paths._Quiet(), "m", pts, [pw], {"ell": wg})
    assert sum(not isinstance(s, str) for s in seq) == 3
    wg.segments, wg.kind = {"m": [2]}, "none"
    assert paths._path_sequence(paths._Quiet(), "m", pts, [pw], {"ell": wg}) == ["m-P1", "m-P2", "m-P3", "m-P4"]


# Two muscles and a ligament over a WrapEllipsoid on ground (long axis z, near-circular section: nearly a cylinder).
ELLIPSOID = OSIM.replace(
    '<WrapCylinder name="cyl"><xyz_body_rotation>0 0 0</xyz_body_rotation><translation>0 0 0</translation>\n'
    '        <quadrant>{quadrant}</quadrant><radius>{rc}</radius><length>0.2</length></WrapCylinder>',
    '<WrapEllipsoid name="cyl"><xyz_body_rotation>0 0 0</xyz_body_rotation><translation>0 0 0</translation>\n'
    '        <quadrant>all</quadrant><dimensions>0.03 0.031 0.2</dimensions></WrapEllipsoid>',
).replace("{extra}", """
    <Millard2012EquilibriumMuscle name="mus2">
      <GeometryPath name="geometrypath">
        <PathPointSet><objects>
          <PathPoint name="P1"><socket_parent_frame>/ground</socket_parent_frame><location>0.01 0.08 0.01</location></PathPoint>
          <PathPoint name="P2"><socket_parent_frame>/bodyset/link</socket_parent_frame><location>0.0 -0.09 0.01</location></PathPoint>
        </objects></PathPointSet>
        <PathWrapSet><objects><PathWrap name="pw"><wrap_object>cyl</wrap_object><method>hybrid</method>
          <range>-1 -1</range></PathWrap></objects></PathWrapSet>
      </GeometryPath>
      <max_isometric_force>500</max_isometric_force>
      <optimal_fiber_length>0.08</optimal_fiber_length>
      <tendon_slack_length>0.1</tendon_slack_length>
    </Millard2012EquilibriumMuscle>""")


def test_ellipsoid_without_opensim_is_one_shared_geometric_geom(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "_opensim_available", lambda: False)
    p = tmp_path / "ell.osim"
    p.write_text(ELLIPSOID.format(quadrant="all", rc=RC, r=R, lig_on="true"))
    conv = build(read_osim(p), ConvertOptions(contact=False))
    (g,) = conv.meta["wrap_geoms"]
    assert g["geom"] == "wrap_cyl" and g["method"] == "geometric" and g["kind"] == "cylinder"
    assert g["users"] == ["mus", "mus2"] and g["segments"] is None


@pytest.mark.opensim
@pytest.mark.skipif(not HAS_OPENSIM, reason="opensim 4.6 is not installed")
def test_ellipsoid_fitted_per_muscle_on_lengths_and_moment_arms(tmp_path):
    from readysim_mj.peer import opensim_peer as peer

    src = tmp_path / "ell.osim"
    src.write_text(ELLIPSOID.format(quadrant="all", rc=RC, r=R, lig_on="true"))
    opts = ConvertOptions(contact=False, visual_meshes=False, cache_dir=tmp_path / "cache")
    pkg = convert_osim(src, tmp_path / "pkg", opts)
    geoms = {g["geom"]: g for g in pkg.meta["wrap_geoms"]}
    assert set(geoms) == {"wrap_cyl_mus", "wrap_cyl_mus2"}  # one geom per muscle
    for name, g in geoms.items():
        assert g["method"] == "fit" and g["segments"] == {name[len("wrap_cyl_"):]: [1]}
        assert g["rms_error_m"] < 5e-4 and g["moment_arm_rms_error_m"] < 2e-3
    om = peer.load_opensim_model(src)
    qs = np.linspace(-1.1, 1.1, 22)  # not q = 0, where "mus" crosses the axis and OpenSim switches sides
    ev = peer.evaluate_poses(om, {"q": qs}, markers=False, moment_arm_method="central_difference")
    length, arm = _lengths(pkg, ["mus", "mus2"], qs)
    assert np.sqrt(np.mean((length - ev.muscle_lengths) ** 2)) < 5e-4
    assert np.sqrt(np.mean((arm - ev.muscle_moment_arms[:, :, 0]) ** 2)) < 2e-3
    again = convert_osim(src, tmp_path / "pkg2", opts)  # from the cache: same geoms
    assert {g["method"] for g in again.meta["wrap_geoms"]} == {"cached"}
    np.testing.assert_allclose(again.model.geom("wrap_cyl_mus").size, pkg.model.geom("wrap_cyl_mus").size)
