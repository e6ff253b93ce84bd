"""OpenSim 4.6 peer: loading (JAM models included), pose sampling, pose evaluation."""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from readysim_mj.errors import FormatError, MissingFileError, ModelError, ReadySimError
from readysim_mj.peer import (
    coordinate_table,
    evaluate_poses,
    load_opensim_model,
    opensim_version,
    sample_poses,
    total_mass,
)

pytestmark = pytest.mark.opensim

LENHART = "lenhart2015/lenhart2015.osim"
DM = "grand_challenge_DM/DM.osim"
GAIT2392 = "opensim_gait2392/gait2392_millard2012muscle.osim"
GAIT2392_MARKERS = "opensim_gait2392/gait2392_Scale_MarkerSet.xml"
GAIT10 = "opensim_gait10dof18musc/gait10dof18musc.osim"


@pytest.fixture(scope="module")
def osim():
    return pytest.importorskip("opensim")


def _need(shared_data: Path, rel: str) -> Path:
    p = shared_data / rel
    if not p.is_file():
        pytest.skip(f"{p} is absent")
    return p


@pytest.fixture(scope="module")
def lenhart(osim, shared_data):
    return load_opensim_model(_need(shared_data, LENHART))


@pytest.fixture(scope="module")
def gait2392(osim, shared_data):
    return load_opensim_model(
        _need(shared_data, GAIT2392), marker_set=_need(shared_data, GAIT2392_MARKERS)
    )


# ---------------------------------------------------------------- small models built here


def _tiny_model(osim, path: Path) -> Path:
    """Two pin-jointed links; q2 = 2 q1 by a CoordinateCouplerConstraint; one muscle over j2."""
    m = osim.Model()
    m.setName("tiny")
    b1 = osim.Body("b1", 1.0, osim.Vec3(0), osim.Inertia(0.01))
    b2 = osim.Body("b2", 2.0, osim.Vec3(0), osim.Inertia(0.01))
    j1 = osim.PinJoint(
        "j1", m.getGround(), osim.Vec3(0), osim.Vec3(0), b1, osim.Vec3(0, 0.5, 0), osim.Vec3(0)
    )
    j2 = osim.PinJoint("j2", b1, osim.Vec3(0), osim.Vec3(0), b2, osim.Vec3(0, 0.5, 0), osim.Vec3(0))
    m.addBody(b1)
    m.addBody(b2)
    m.addJoint(j1)
    m.addJoint(j2)
    for j, name in ((j1, "q1"), (j2, "q2")):
        c = j.updCoordinate()
        c.setName(name)
        c.setRangeMin(-1.0)
        c.setRangeMax(1.0)
    mus = osim.Thelen2003Muscle("mus", 100.0, 0.1, 0.2, 0.0)
    mus.addNewPathPoint("o", b1, osim.Vec3(0.05, 0, 0))
    mus.addNewPathPoint("i", b2, osim.Vec3(0.05, -0.3, 0))
    m.addForce(mus)
    cc = osim.CoordinateCouplerConstraint()
    cc.setName("cc")
    names = osim.ArrayStr()
    names.append("q1")
    cc.setIndependentCoordinateNames(names)
    cc.setDependentCoordinateName("q2")
    cc.setFunction(osim.LinearFunction(2.0, 0.0))
    m.addConstraint(cc)
    m.addMarker(osim.Marker("mk", b2, osim.Vec3(0.1, 0.2, 0.3)))
    m.finalizeConnections()
    m.printToXML(str(path))
    return path


def test_missing_opensim_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "opensim", None)  # makes `import opensim` fail
    with pytest.raises(ReadySimError, match=r"pip install opensim==4\.6"):
        opensim_version()
    with pytest.raises(ReadySimError, match="dev"):
        load_opensim_model(tmp_path / "x.osim")


def test_bad_inputs_raise_readysim_errors(osim, tmp_path):
    with pytest.raises(MissingFileError):
        load_opensim_model(tmp_path / "absent.osim")
    bad = tmp_path / "bad.osim"
    bad.write_text("<OpenSimDocument><Model name='x'>")
    with pytest.raises(FormatError):
        load_opensim_model(bad)
    other = tmp_path / "other.osim"
    other.write_text("<OpenSimDocument><Nothing/></OpenSimDocument>")
    with pytest.raises(ModelError, match="Model"):
        load_opensim_model(other)


def test_version(osim):
    assert opensim_version().startswith("4.6")


def test_coupler_dependent_coordinate_and_moment_arm(osim, tmp_path):
    model = load_opensim_model(_tiny_model(osim, tmp_path / "tiny.osim"))
    table = coordinate_table(model)
    assert table.names == ("q1", "q2")
    assert table.dependent.tolist() == [False, True]
    assert table.free.tolist() == [True, False]
    assert table.motion_types == ("rotational", "rotational")
    assert total_mass(model) == pytest.approx(3.0)

    poses = sample_poses(model, 5, seed=3)
    np.testing.assert_allclose(poses["q2"], 2.0 * poses["q1"], atol=1e-8)  # set by OpenSim
    assert np.all(np.abs(poses["q1"]) <= 1.0)

    ev = evaluate_poses(model, poses)
    assert ev.moment_arm_coordinates == ("q1",)
    assert ev.moment_arm_mask.tolist() == [[True]]  # the path spans j2 only, q2 follows q1
    # r = -dL/dq1, with q2 = 2 q1 moving along (OpenSim's coupled moment arm)
    h = 1e-6
    lp = evaluate_poses(model, {"q1": poses["q1"] + h}, moment_arms=False).muscle_lengths[:, 0]
    lm = evaluate_poses(model, {"q1": poses["q1"] - h}, moment_arms=False).muscle_lengths[:, 0]
    np.testing.assert_allclose(ev.muscle_moment_arms[:, 0, 0], -(lp - lm) / (2 * h), atol=1e-6)
    cd = evaluate_poses(model, poses, moment_arm_method="central_difference")
    assert cd.moment_arm_method == "central_difference"
    np.testing.assert_allclose(cd.muscle_moment_arms, ev.muscle_moment_arms, atol=1e-6)
    np.testing.assert_allclose(cd.coordinates, ev.coordinates, atol=1e-12)


def test_jam_contact_elements_are_stripped(osim, tmp_path):
    src = _tiny_model(osim, tmp_path / "tiny.osim")
    root = ET.parse(src).getroot()
    forces = root.find(".//ForceSet/objects")
    model_el = root.find("Model")
    assert forces is not None and model_el is not None
    geoms = ET.SubElement(ET.SubElement(model_el, "ContactGeometrySet"), "objects")
    ET.SubElement(forces, "Smith2018ArticularContactForce", name="tf_contact")
    ET.SubElement(geoms, "Smith2018ContactMesh", name="femur_cartilage")
    jam = tmp_path / "jam.osim"
    ET.ElementTree(root).write(jam)
    with pytest.raises(RuntimeError, match="registered"):  # what OpenSim itself does
        osim.Model(str(jam))
    model = load_opensim_model(jam)
    assert model.getMuscles().getSize() == 1
    assert model.getInputFileName() == str(jam.resolve())


def test_evaluate_rejects_bad_poses(osim, tmp_path):
    model = load_opensim_model(_tiny_model(osim, tmp_path / "tiny.osim"))
    with pytest.raises(ModelError, match="q9"):
        evaluate_poses(model, {"q9": np.zeros(2)})
    with pytest.raises(ReadySimError, match="expected 2"):
        evaluate_poses(model, {"q1": np.zeros(2), "q2": np.zeros(3)})
    with pytest.raises(ReadySimError, match="finite"):
        evaluate_poses(model, {"q1": np.array([np.nan])})
    with pytest.raises(ReadySimError):
        sample_poses(model, -1, seed=0)
    with pytest.raises(ReadySimError, match="moment_arm_method"):
        evaluate_poses(model, {"q1": np.zeros(1)}, moment_arm_method="analytic")


# ---------------------------------------------------------------- shared data


@pytest.mark.shared_data
@pytest.mark.parametrize(
    ("rel", "n_lig", "n_mus", "n_markers", "n_bodies"),
    [(LENHART, 76, 44, 39, 25), (DM, 149, 44, 64, 23)],
)
def test_jam_models_load(osim, shared_data, rel, n_lig, n_mus, n_markers, n_bodies):
    model = load_opensim_model(_need(shared_data, rel))
    ev = evaluate_poses(model, sample_poses(model, 1, seed=0, coordinates=["knee_flex_r"]))
    assert len(ev.ligament_names) == n_lig
    assert len(ev.muscle_names) == n_mus
    assert "default" not in ev.muscle_names  # DM's <defaults> template is not a muscle
    assert len(ev.marker_names) == n_markers
    assert len(ev.body_names) == n_bodies
    table = coordinate_table(model)
    for name in ("knee_flex_r", "knee_add_r", "knee_tx_r", "pf_flex_r"):
        assert name in table.names
    assert 40.0 < total_mass(model) < 120.0
    assert np.all(np.isfinite(ev.ligament_forces)) and np.all(ev.ligament_forces >= 0.0)


@pytest.mark.shared_data
def test_sampled_poses_reproducible_and_in_range(lenhart):
    table = coordinate_table(lenhart)
    a = sample_poses(lenhart, 6, seed=11)
    b = sample_poses(lenhart, 6, seed=11)
    c = sample_poses(lenhart, 6, seed=12)
    assert list(a) == list(table.names)
    for i, name in enumerate(table.names):
        np.testing.assert_array_equal(a[name], b[name])
        assert a[name].shape == (6,)
        lo, hi = table.range[i]
        assert np.all((a[name] >= lo) & (a[name] <= hi))
    assert any(not np.array_equal(a[k], c[k]) for k in a)
    # restricted sampling: only the knee flexion moves, the rest stay at their defaults
    k = sample_poses(
        lenhart, 4, seed=1, coordinates=["knee_flex_r"], ranges={"knee_flex_r": (0.1, 0.2)}
    )
    assert np.all((k["knee_flex_r"] >= 0.1) & (k["knee_flex_r"] <= 0.2))
    assert np.all(k["hip_flex_r"] == table.default[table.index("hip_flex_r")])


@pytest.mark.shared_data
def test_gait2392_marker_is_body_origin_plus_rotated_offset(osim, gait2392):
    ev = evaluate_poses(gait2392, {}, muscles=False, ligaments=False)
    assert ev.n_poses == 0
    table = coordinate_table(gait2392)
    poses = {name: np.array([v, v]) for name, v in zip(table.names, table.default, strict=True)}
    poses["knee_angle_r"] = np.array([0.0, -0.8])
    poses["hip_flexion_r"] = np.array([0.0, 0.4])
    ev = evaluate_poses(gait2392, poses, muscles=False, ligaments=False)
    assert len(ev.marker_names) == 39
    mk = gait2392.getMarkerSet().get(
        "R.Knee.Lat" if "R.Knee.Lat" in ev.marker_names else ev.marker_names[0]
    )
    body = mk.getParentFrame().findBaseFrame().getName()
    loc = np.array([mk.get_location().get(i) for i in range(3)])
    b = ev.body_names.index(body)
    m = ev.marker_names.index(mk.getName())
    for k in range(2):
        expected = ev.body_positions[k, b] + ev.body_rotations[k, b] @ loc
        np.testing.assert_allclose(ev.marker_positions[k, m], expected, atol=1e-12)
    # the quaternion route to R matches OpenSim's own rotation matrix, body by body
    s = osim.State(gait2392.getWorkingState())
    cs = gait2392.getCoordinateSet()
    for name, v in zip(ev.coordinate_names, ev.coordinates[1], strict=True):
        cs.get(name).setValue(s, float(v), False)
    gait2392.realizePosition(s)
    for b, name in enumerate(ev.body_names):
        mat = gait2392.getBodySet().get(name).getTransformInGround(s).R().asMat33()
        r = np.array([[mat.get(i, j) for j in range(3)] for i in range(3)])
        np.testing.assert_allclose(ev.body_rotations[1, b], r, atol=1e-14)


@pytest.mark.shared_data
def test_hamstring_knee_moment_arm_sign(gait2392, lenhart):
    """r = -dL/dq: gait2392 flexes the knee with q < 0, OpenSim-JAM with q > 0."""
    for model, knee, flex, muscle in (
        (gait2392, "knee_angle_r", -0.6, "semimem_r"),
        (lenhart, "knee_flex_r", 0.6, "semimem_r"),
    ):
        table = coordinate_table(model)
        q = {name: np.full(3, v) for name, v in zip(table.names, table.default, strict=True)}
        q[knee] = np.array([0.5 * flex, flex, 1.5 * flex])
        ev = evaluate_poses(model, q, ligaments=False, markers=False)
        i, j = ev.muscle_names.index(muscle), ev.moment_arm_coordinates.index(knee)
        assert ev.moment_arm_mask[i, j]
        r = ev.muscle_moment_arms[:, i, j]
        assert np.all(np.sign(r) == np.sign(flex)), r  # flexing shortens the hamstring
        assert np.all((np.abs(r) > 0.01) & (np.abs(r) < 0.08))
        h = 1e-6
        qp = dict(q, **{knee: q[knee] + h})
        qm = dict(q, **{knee: q[knee] - h})
        i_len = ev.muscle_names.index(muscle)
        lp = evaluate_poses(model, qp, ligaments=False, markers=False, moment_arms=False)
        lm = evaluate_poses(model, qm, ligaments=False, markers=False, moment_arms=False)
        fd = -(lp.muscle_lengths[:, i_len] - lm.muscle_lengths[:, i_len]) / (2 * h)
        np.testing.assert_allclose(r, fd, atol=2e-5)
        # a hip-only muscle does not span the knee
        hip_only = "glmax1_r" if "glmax1_r" in ev.muscle_names else "glut_max1_r"
        assert not ev.moment_arm_mask[ev.muscle_names.index(hip_only), j]


@pytest.mark.shared_data
def test_gait2392_solver_moment_arms_are_minus_dl_dq(gait2392):
    """Without ellipsoid wrapping OpenSim's solver and -dL/dq agree (lenhart2015's do not)."""
    poses = sample_poses(gait2392, 2, seed=4)
    a = evaluate_poses(gait2392, poses, ligaments=False, markers=False)
    b = evaluate_poses(
        gait2392, poses, ligaments=False, markers=False, moment_arm_method="central_difference"
    )
    assert a.moment_arm_mask.sum() > 200
    np.testing.assert_allclose(a.muscle_moment_arms, b.muscle_moment_arms, atol=1e-6)


@pytest.mark.shared_data
def test_ligament_force_is_blankevoort_of_length(lenhart):
    poses = sample_poses(
        lenhart,
        4,
        seed=5,
        coordinates=[
            "knee_flex_r",
            "knee_add_r",
            "knee_rot_r",
            "knee_tx_r",
            "knee_ty_r",
            "knee_tz_r",
        ],
        ranges={
            "knee_flex_r": (0.0, 1.5),
            "knee_add_r": (-0.05, 0.05),
            "knee_rot_r": (-0.1, 0.1),
            "knee_tx_r": (-0.005, 0.005),
            "knee_ty_r": (-0.005, 0.005),
            "knee_tz_r": (-0.005, 0.005),
        },
    )
    ev = evaluate_poses(lenhart, poses, muscles=False, markers=False)
    e = ev.ligament_lengths / ev.ligament_slack_lengths - 1.0
    k, et = ev.ligament_stiffness, ev.ligament_transition_strain
    f = np.where(e <= 0, 0.0, np.where(e < et, 0.5 * k * e**2 / et, k * (e - 0.5 * et)))
    np.testing.assert_allclose(ev.ligament_forces, f, rtol=1e-9, atol=1e-9)
    assert (e > et).any() and (e < 0).any()  # all three branches of the law are exercised
    assert ((e > 0) & (e < et)).any()


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.parametrize("rel", [LENHART, DM, GAIT2392, GAIT10])
def test_200_poses_finite_both_methods(osim, shared_data, rel):
    model = load_opensim_model(_need(shared_data, rel))
    poses = sample_poses(model, 200, seed=0)
    for method in ("solver", "central_difference"):
        ev = evaluate_poses(model, poses, moment_arm_method=method)
        print(f"{rel} ({method}): {ev.elapsed_s / 200 * 1e3:.1f} ms per pose")
        assert np.all(np.isfinite(ev.muscle_lengths)) and np.all(np.isfinite(ev.muscle_moment_arms))
