"""Rerun recordings: a small MjSpec model recorded to tmp_path and read back (headless)."""

from __future__ import annotations

import struct

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import MissingFileError, ModelError, ReadySimError
from readysim_mj.mjcf.package import load_package, write_package
from readysim_mj.viz import (
    ContactFrames,
    GRFFrames,
    RecordFrames,
    compute_kinematics,
    entity,
    read_recording,
    record,
    transforms,
    verify_rrd,
)


def _cube_stl(h: float = 0.02) -> bytes:
    v = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)], float)
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
             (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    out = bytearray(b"\0" * 80 + struct.pack("<I", len(faces)))
    for f in faces:
        out += struct.pack("<3f", 0, 0, 0) + b"".join(struct.pack("<3f", *v[i]) for i in f) + b"\0\0"
    return bytes(out)


@pytest.fixture(scope="module")
def package(tmp_path_factory):
    """Two-link leg: hinge thigh, hinge shank, a muscle wrapping a cylinder, a ligament, markers."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.add_mesh(name="cube", file="cube.stl")
    thigh = spec.worldbody.add_body(name="thigh", pos=[0, 1.0, 0])
    thigh.add_joint(name="hip", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
    thigh.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.03, 0.2, 0], pos=[0, -0.2, 0], density=1000)
    thigh.add_geom(name="vis_thigh_0", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="cube", pos=[0.01, -0.1, 0],
                   quat=[0.9238795, 0, 0.3826834, 0], contype=0, conaffinity=0, group=1, density=0)
    thigh.add_site(name="marker_T1", pos=[0.05, -0.1, 0])
    thigh.add_site(name="mus_o", pos=[0.04, -0.05, 0])
    thigh.add_site(name="lig_o", pos=[0.0, -0.38, 0.01])
    shank = thigh.add_body(name="shank", pos=[0, -0.4, 0])
    shank.add_joint(name="knee", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
    shank.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.03, 0.2, 0], pos=[0, -0.2, 0], density=1000)
    shank.add_geom(name="vis_shank_0", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="cube", pos=[0, -0.2, 0],
                   contype=0, conaffinity=0, group=1, density=0)
    shank.add_site(name="marker_S1", pos=[0.05, -0.2, 0])
    shank.add_site(name="mus_i", pos=[0.04, -0.08, 0])
    shank.add_site(name="lig_i", pos=[0.0, -0.02, 0.01])
    wrap = thigh.add_geom(name="wrap_knee", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.035, 0.05, 0],
                          pos=[0, -0.4, 0], contype=0, conaffinity=0, group=3, density=0)
    del wrap
    mus = spec.add_tendon(name="vasti")
    mus.wrap_site("mus_o")
    mus.wrap_geom("wrap_knee", "")
    mus.wrap_site("mus_i")
    lig = spec.add_tendon(name="acl")
    lig.wrap_site("lig_o")
    lig.wrap_site("lig_i")
    meta = {
        "name": "leg",
        "markers": [{"name": "T1", "site": "marker_T1", "body": "thigh"},
                    {"name": "S1", "site": "marker_S1", "body": "shank"}],
        "muscles": [{"name": "vasti", "tendon": "vasti"}],
        "ligaments": [{"name": "acl", "tendons": ["acl"], "slack_length": 0.03}],
        "visual_meshes": [{"geom": "vis_thigh_0", "body": "thigh", "file": "cube.vtp", "mesh": "cube.stl"},
                          {"geom": "vis_shank_0", "body": "shank", "file": "cube.vtp", "mesh": "cube.stl"}],
    }
    out = write_package(spec, meta, tmp_path_factory.mktemp("pkg") / "leg", meshes={"cube.stl": _cube_stl()})
    return load_package(out)


N = 12


def _frames(pkg, **kw) -> RecordFrames:
    t = np.arange(N) * 0.01
    qpos = np.stack([0.3 * np.sin(np.linspace(0, 3, N)), np.linspace(-0.2, -1.8, N)], axis=1)
    return RecordFrames(time=t, qpos=qpos, **kw)


def _full(pkg) -> tuple[RecordFrames, np.ndarray]:
    base = _frames(pkg)
    kin = compute_kinematics(pkg.model, base.qpos)
    exp = np.stack([kin.site_xpos[:, pkg.model.site("marker_T1").id],
                    kin.site_xpos[:, pkg.model.site("marker_S1").id]], axis=1) + 0.005
    exp[3, 1] = np.nan  # S1 missing in frame 3
    rng = np.random.default_rng(0)
    pts = tuple(rng.normal(size=(k, 3)) * 0.01 for k in [0, 1, 2, 3] * (N // 4))
    contact = ContactFrames("tf_r", force=np.tile([0, 1500.0, 0], (N, 1)), cop=np.tile([0, 0.6, 0], (N, 1)),
                            points=pts)
    grf = GRFFrames("plate1", force=np.tile([0, 700.0, 0], (N, 1)), cop=np.zeros((N, 3)))
    frames = RecordFrames(
        time=base.time, qpos=base.qpos, markers=("T1", "S1"), marker_xyz=exp,
        muscles=("vasti",), activations=np.linspace(0, 1, N)[:, None], muscle_forces=np.linspace(0, 900, N)[:, None],
        ligaments=("acl",), ligament_forces=np.linspace(-1, 50, N)[:, None],
        contacts=(contact,), grf=(grf,), reserves=("hip",), reserve_values=np.zeros((N, 1)),
    )
    return frames, exp


def test_record_read_back_entities_and_transforms(package, tmp_path):
    frames, exp = _full(package)
    measured = {"tf_r": (np.array([0.0, 0.05]), np.array([2.0, 2.1]))}
    path = record(package, frames, tmp_path / "leg.rrd", measured=measured)
    ok, out = verify_rrd(path)
    assert ok, out
    got = read_recording(path)
    want = [
        "/world", "/world/bodies/thigh", "/world/bodies/shank", "/world/bodies/thigh/vis_thigh_0",
        "/world/markers/model/T1", "/world/markers/experimental/S1", "/world/markers/error/S1",
        "/world/muscles/vasti", "/world/ligaments/acl", "/world/contact/tf_r/points",
        "/world/contact/tf_r/force", "/world/contact/tf_r/cop", "/world/grf/plate1",
        "/plots/joint_angles/hip", "/plots/joint_angles/knee", "/plots/muscle_forces/vasti",
        "/plots/ligament_forces/acl", "/plots/contact_bw/tf_r/model", "/plots/contact_bw/tf_r/measured",
        "/plots/marker_rmse_mm", "/plots/reserves/hip",
    ]
    assert [w for w in want if w not in got] == []
    # Y-up view coordinates on /world
    assert "ViewCoordinates:xyz" in got["/world"].static
    # transforms equal MuJoCo's body poses (float32)
    m = package.model
    d = mujoco.MjData(m)
    for name in ("thigh", "shank"):
        t, tr, qu = transforms(got[entity("world", "bodies", name)])
        np.testing.assert_allclose(t, frames.time, atol=1e-9)
        b = m.body(name).id
        for f in range(N):
            d.qpos[:] = frames.qpos[f]
            mujoco.mj_kinematics(m, d)
            np.testing.assert_allclose(tr[f], d.xpos[b], atol=2e-7)
            q = d.xquat[b][[1, 2, 3, 0]]
            assert abs(abs(np.dot(qu[f], q)) - 1.0) < 1e-6
    # the mesh is in the body frame: geom pose baked in, vertices match MuJoCo's geom placement
    mesh = got["/world/bodies/thigh/vis_thigh_0"].static
    verts = np.array(mesh["Mesh3D:vertex_positions"], float)
    g = m.geom("vis_thigh_0").id
    R = d.geom_xmat[g].reshape(3, 3)
    Rb = d.xmat[m.body("thigh").id].reshape(3, 3)
    world = (verts @ Rb.T) + d.xpos[m.body("thigh").id]
    mv = m.mesh_vert[m.mesh_vertadr[0]: m.mesh_vertadr[0] + m.mesh_vertnum[0]] @ R.T + d.geom_xpos[g]
    np.testing.assert_allclose(world, mv, atol=1e-6)
    faces = np.array(mesh["Mesh3D:triangle_indices"], int).reshape(-1, 3)
    np.testing.assert_array_equal(faces, m.mesh_face[m.mesh_faceadr[0]: m.mesh_faceadr[0] + m.mesh_facenum[0]])
    # the 3D views carry the default marker / strip styles (entities log none of their own)
    assert "Points3D:colors" not in got["/world/markers/model/T1"].static
    # marker S1 missing in frame 3: no experimental point and no error segment then
    te, pe = got["/world/markers/experimental/S1"].temporal["Points3D:positions"]
    assert [len(p) for p in pe].count(0) + (N - len(pe)) == 1
    tseg, seg = got["/world/markers/error/S1"].temporal["LineStrips3D:strips"]
    assert 0.03 not in np.round(tseg[[len(s) > 0 for s in seg]], 6)
    # contact points: per-frame counts kept
    _, cp = got["/world/contact/tf_r/points"].temporal["Points3D:positions"]
    assert [len(p) for p in cp] == [0, 1, 2, 3] * (N // 4)
    # contact force in body weights
    _, bw = got["/plots/contact_bw/tf_r/model"].temporal["Scalars:scalars"]
    mass_g = float(np.sum(m.body_mass) * 9.81)
    assert bw[0][0] == pytest.approx(1500.0 / mass_g, rel=1e-6)
    # joint angles in degrees
    _, knee = got["/plots/joint_angles/knee"].temporal["Scalars:scalars"]
    np.testing.assert_allclose([k[0] for k in knee], np.rad2deg(frames.qpos[:, 1]), rtol=1e-9)


def test_muscle_path_follows_wrap_points(package, tmp_path):
    frames = _frames(package, muscles=("vasti",), activations=np.linspace(0, 1, N)[:, None])
    got = read_recording(record(package, frames, tmp_path / "m.rrd"))
    t, strips = got["/world/muscles/vasti"].temporal["LineStrips3D:strips"]
    m = package.model
    d = mujoco.MjData(m)
    counts = []
    for f in range(N):
        d.qpos[:] = frames.qpos[f]
        mujoco.mj_forward(m, d)
        tid = m.tendon("vasti").id
        a, k = d.ten_wrapadr[tid], d.ten_wrapnum[tid]
        want = d.wrap_xpos.reshape(-1, 3)[a : a + k]
        np.testing.assert_allclose(np.array(strips[f][0], float), want, atol=2e-7)
        counts.append(k)
    assert set(counts) == {2, 4}  # the wrap is active in some frames only
    # colour follows activation: blue at 0, red at 1
    _, colors = got["/world/muscles/vasti"].temporal["LineStrips3D:colors"]
    c0, c1 = colors[0][0], colors[-1][0]
    assert (c0 >> 8) & 0xFF > (c0 >> 24) and (c1 >> 24) > (c1 >> 8) & 0xFF
    # no forces given: no force plots; ligament still drawn
    assert "/plots/muscle_forces/vasti" not in got
    assert "/world/ligaments/acl" in got


def test_coordinates_by_name_and_bad_input(package, tmp_path):
    with pytest.raises(ReadySimError, match="marker_xyz"):
        RecordFrames(time=np.zeros(3), qpos=np.zeros((3, 2)), markers=("a",), marker_xyz=np.zeros((3, 2, 3)))
    with pytest.raises(ReadySimError, match="qpos"):
        RecordFrames(time=np.zeros(3))
    with pytest.raises(ModelError, match="nq"):
        record(package, RecordFrames(time=np.zeros(3), qpos=np.zeros((3, 5))), tmp_path / "x.rrd")
    with pytest.raises(MissingFileError):
        read_recording(tmp_path / "absent.rrd")


def test_direct_arrow_columns_equal_rerun_columns():
    """The columns record() builds from numpy carry rerun's own descriptors, types and values."""
    import importlib

    import rerun as rr

    rec_mod = importlib.import_module("readysim_mj.viz.record")
    times = np.arange(3) / 10.0
    sink = rec_mod._Sink(None, times)
    xyz = np.array([[0.1, 0.2, 0.3], [np.nan, 0.0, 0.0], [1.0, -2.0, 3.5]])
    ok = np.isfinite(xyz).all(axis=1)
    sink.columns("/p", "Points3D", ok.astype(np.int32), positions=xyz[ok])
    quat = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.6, 0.0, 0.8], [0.6, 0.0, 0.0, 0.8]])
    sink.columns("/b", "Transform3D", None, translation=np.full((3, 3), 1.5), quaternion=quat)
    sink.columns("/s", "Scalars", None, scalars=np.array([1.0, 2.0, 3.0]))
    ours = {f.name: (f, a) for f, a in sink.pending}
    theirs = [("/p", c) for c in rr.Points3D.columns(positions=xyz[ok]).partition(ok.astype(np.int32))]
    theirs += [("/b", c) for c in rr.Transform3D.columns(translation=np.full((3, 3), 1.5, np.float32),
                                                          quaternion=quat.astype(np.float32))]
    theirs += [("/s", c) for c in rr.Scalars.columns(scalars=np.array([1.0, 2.0, 3.0]))]
    assert len(ours) == len(theirs) == 4
    for ent, col in theirs:
        d = col.component_descriptor()
        field, arr = ours[f"{ent}:{d.component}"]
        assert arr.equals(col.as_arrow_array())
        md = field.metadata
        assert md[b"rerun:entity_path"] == ent.encode()
        assert md[b"rerun:component"] == d.component.encode()
        assert md[b"rerun:archetype"] == d.archetype.encode()
        assert md[b"rerun:component_type"] == d.component_type.encode()
    sink.log_static("/p", "Points3D", colors=rec_mod._rgb_u32((10, 20, 30)), radii=np.array([0.5], np.float32))
    colors = next(a for f, a in sink.static if f.name == "/p:Points3D:colors")
    want = next(b for b in rr.Points3D.from_fields(colors=[(10, 20, 30)], radii=[0.5]).as_component_batches()
                if b.component_descriptor().component == "Points3D:colors")
    assert colors.values.equals(want.as_arrow_array())
