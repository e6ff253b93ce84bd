"""Contact geometry: convex patch prisms of open cartilage-like sheets in MuJoCo."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import FormatError, ModelError
from readysim_mj.mjcf.contact import (
    ContactGeometry,
    add_contact_geometry,
    add_contact_pair,
    build_contact_geometry,
    face_components,
)


def _sphere_sheet(radius: float, inward: bool, max_polar: float, n: int = 48):
    """Triangulated spherical cap about -Z (polar angle 0 at the bottom pole), centre at
    the origin. inward=True: normals point to the centre (a bowl's articular side)."""
    th = np.linspace(0.0, max_polar, n // 2 + 1)[1:]
    ph = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    verts = [[0.0, 0.0, -radius]]
    for t in th:
        for p in ph:
            verts.append(
                [
                    radius * np.sin(t) * np.cos(p),
                    radius * np.sin(t) * np.sin(p),
                    -radius * np.cos(t),
                ]
            )
    v = np.asarray(verts)
    faces = []
    for j in range(n):  # fan around the pole
        faces.append([0, 1 + j, 1 + (j + 1) % n])
    for i in range(len(th) - 1):
        a, b = 1 + i * n, 1 + (i + 1) * n
        for j in range(n):
            j1 = (j + 1) % n
            faces.append([a + j, b + j, b + j1])
            faces.append([a + j, b + j1, a + j1])
    f = np.asarray(faces)
    # orient: the fan above has normals pointing to -Z at the pole (outward); flip for inward
    c = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.einsum("ij,ij->i", c, v[f].mean(axis=1)) > 0
    f[~out] = f[~out][:, ::-1]
    if inward:
        f = f[:, ::-1]
    return v, f


R_BOWL, R_BALL = 0.030, 0.020


def _model(gb: ContactGeometry, gs: ContactGeometry, sep: float, pair: bool = True):
    """Bowl (centre at origin, opening up) fixed; ball centred at (0, 0, -sep)."""
    spec = mujoco.MjSpec()
    bowl = spec.worldbody.add_body(name="bowl")
    ball = spec.worldbody.add_body(name="ball", pos=[0.0, 0.0, -sep])
    ball.add_freejoint()
    ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.005, 0, 0], contype=0, conaffinity=0)
    ga = add_contact_geometry(spec, bowl, gb)
    gs_ = add_contact_geometry(spec, ball, gs)
    if pair:
        add_contact_pair(spec, ga, gs_, name="bb")
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


@pytest.fixture(scope="module")
def bowl_ball():
    vb, fb = _sphere_sheet(R_BOWL, inward=True, max_polar=0.9)
    vs, fs = _sphere_sheet(R_BALL, inward=False, max_polar=np.pi - 0.05)
    gb = build_contact_geometry(vb, fb, "bowl", patch_size=0.004, thickness=0.0015)
    gs = build_contact_geometry(vs, fs, "ball", patch_size=0.004, thickness=0.0015)
    return gb, gs


def test_patches_are_thin_convex_prisms(bowl_ball):
    gb, _ = bowl_ball
    assert 20 < len(gb.pieces) < 400
    from scipy.spatial import ConvexHull

    for v, _f in gb.pieces:
        # every vertex lies on the piece's hull (the stored piece is its own hull)
        assert len(np.unique(ConvexHull(v).vertices)) == len(v)
        r = np.linalg.norm(v, axis=1)
        # top on the bowl surface, bottom 1.5 mm outside it (the bowl's inward normal
        # points to the centre, so extrusion goes outwards)
        assert r.min() > R_BOWL - 0.0002 and r.max() < R_BOWL + 0.0015 + 0.0002


@pytest.mark.parametrize("depth", [0.0004, 0.0008, 0.0012])
def test_depth_tracks_analytic_overlap(bowl_ball, depth):
    """Ball of radius r in a bowl of radius R, centres apart by R - r + d along -Z: the
    surfaces overlap by d at the bottom. Reported max depth within 0.15 mm of d."""
    gb, gs = bowl_ball
    model, data = _model(gb, gs, sep=R_BOWL - R_BALL + depth)
    assert data.ncon >= 3
    depths = -np.array([data.contact[i].dist for i in range(data.ncon)])
    assert abs(depths.max() - depth) < 0.00015
    # contact points near the bottom of the bowl, at the analytic contact point
    pos = np.array([data.contact[i].pos for i in range(data.ncon)])
    deepest = pos[np.argmax(depths)]
    assert np.linalg.norm(deepest[:2]) < 0.005
    assert abs(deepest[2] + R_BOWL) < 0.002


@pytest.mark.parametrize("depth", [0.0015, 0.0025, 0.0032])
def test_thick_prisms_track_deep_overlap(depth):
    """4 mm prisms (the default) report overlaps beyond the old 1.5 mm thickness: 1.5 mm prisms
    pass through each other there and the depth (so the force) falls."""
    vb, fb = _sphere_sheet(R_BOWL, inward=True, max_polar=0.9)
    vs, fs = _sphere_sheet(R_BALL, inward=False, max_polar=np.pi - 0.05)
    gb = build_contact_geometry(vb, fb, "bowl", patch_size=0.004)
    gs = build_contact_geometry(vs, fs, "ball", patch_size=0.004)
    assert gb.params["thickness"] == pytest.approx(0.004)
    _, data = _model(gb, gs, sep=R_BOWL - R_BALL + depth)
    depths = -np.array([data.contact[i].dist for i in range(data.ncon)])
    assert abs(depths.max() - depth) < 0.0002


def test_face_piece_maps_every_triangle(bowl_ball):
    gb, _ = bowl_ball
    vb, fb = _sphere_sheet(R_BOWL, inward=True, max_polar=0.9)
    assert gb.face_piece.shape == (len(fb),)
    assert gb.face_piece.min() == 0 and gb.face_piece.max() == len(gb.pieces) - 1
    # the triangles mapped to a piece lie in its convex hull (on or under its outward faces),
    # and not in a far piece's
    for k in (0, len(gb.pieces) // 2, len(gb.pieces) - 1):
        pv, pf = gb.pieces[k]
        nrm = np.cross(pv[pf[:, 1]] - pv[pf[:, 0]], pv[pf[:, 2]] - pv[pf[:, 0]])
        nrm /= np.linalg.norm(nrm, axis=1)[:, None]
        tri_v = vb[np.unique(fb[gb.face_piece == k])]
        side = np.einsum("fj,vfj->vf", nrm, tri_v[:, None, :] - pv[pf[:, 0]][None])
        assert side.max() < 1e-9


def test_separated_surfaces_do_not_touch(bowl_ball):
    gb, gs = bowl_ball
    _, data = _model(gb, gs, sep=R_BOWL - R_BALL - 0.001)  # 1 mm gap
    assert data.ncon == 0


def test_convex_hull_of_open_sheet_overstates(bowl_ball):
    """Why decomposition is needed: the bowl's hull is a solid lid, the ball sits in it."""
    vb, fb = _sphere_sheet(R_BOWL, inward=True, max_polar=0.9)
    hb = build_contact_geometry(vb, fb, "bowlhull", method="hull")
    _, gs = bowl_ball
    _, data = _model(hb, gs, sep=R_BOWL - R_BALL - 0.001)  # really 1 mm apart
    assert data.ncon >= 1
    assert max(-data.contact[i].dist for i in range(data.ncon)) > 0.005


@pytest.mark.parametrize("mode", ["pairs", "filter"])
def test_only_named_pairs_collide(bowl_ball, mode):
    gb, gs = bowl_ball
    spec = mujoco.MjSpec()
    bowl = spec.worldbody.add_body(name="bowl")
    balls = []
    for k in range(2):
        b = spec.worldbody.add_body(name=f"ball{k}", pos=[0.0, 0.0, -(R_BOWL - R_BALL + 0.001)])
        b.add_freejoint()
        b.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.005, 0, 0], contype=0, conaffinity=0)
        balls.append(
            add_contact_geometry(spec, b, ContactGeometry(**{**gs.__dict__, "name": f"ball{k}"}))
        )
    # an ordinary geom (default contype/conaffinity 1) overlapping everything
    box = spec.worldbody.add_body(name="box", pos=[0.0, 0.0, -R_BOWL])
    box.add_freejoint()
    box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.01, 0.01, 0.01])
    ga = add_contact_geometry(spec, bowl, gb)
    add_contact_pair(spec, ga, balls[0], name="named", mode=mode, bit=5)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert data.ncon > 0
    assert model.npair == (len(ga) * len(balls[0]) if mode == "pairs" else 0)
    allowed_a = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ga}
    allowed_b = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in balls[0]}
    for i in range(data.ncon):
        g1, g2 = int(data.contact[i].geom[0]), int(data.contact[i].geom[1])
        assert (g1 in allowed_a and g2 in allowed_b) or (g2 in allowed_a and g1 in allowed_b)


def test_cache_hit_and_key(tmp_path):
    v, f = _sphere_sheet(R_BOWL, inward=True, max_polar=0.6)
    a = build_contact_geometry(v, f, "bowl", cache_dir=tmp_path, patch_size=0.005)
    assert not a.from_cache
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1
    with np.load(files[0], allow_pickle=False) as z:  # plain arrays, no pickle
        assert int(z["n"]) == len(a.pieces)
    b = build_contact_geometry(v, f, "bowl", cache_dir=tmp_path, patch_size=0.005)
    assert b.from_cache and b.key == a.key
    np.testing.assert_array_equal(b.face_piece, a.face_piece)
    assert len(b.pieces) == len(a.pieces)
    for (va, fa), (vb, fb) in zip(a.pieces, b.pieces, strict=True):
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(fa, fb)
    c = build_contact_geometry(v, f, "bowl", cache_dir=tmp_path, patch_size=0.006)
    assert not c.from_cache and c.key != a.key
    v2 = v.copy()
    v2[0, 0] += 1e-6
    assert build_contact_geometry(v2, f, "bowl", patch_size=0.005).key != a.key


def test_deterministic():
    v, f = _sphere_sheet(R_BOWL, inward=True, max_polar=0.6)
    a = build_contact_geometry(v, f, "x")
    b = build_contact_geometry(v, f, "x")
    assert a.key == b.key and len(a.pieces) == len(b.pieces)
    for (va, _), (vb, _) in zip(a.pieces, b.pieces, strict=True):
        np.testing.assert_array_equal(va, vb)


def test_components_are_kept_apart():
    """Two disjoint sheets (like the tibial plateaus): no piece spans both, labels say which."""
    v, f = _sphere_sheet(R_BOWL, inward=True, max_polar=0.4)
    v2 = v + [0.05, 0.0, 0.0]
    vv = np.vstack([v, v2])
    ff = np.vstack([f, f + len(v)])
    assert face_components(ff, len(vv)).max() == 1
    g = build_contact_geometry(vv, ff, "two", patch_size=0.01)
    assert set(g.piece_patch.tolist()) == {0, 1}
    for (pv, _), lab in zip(g.pieces, g.piece_patch, strict=True):
        assert np.all(pv[:, 0] > 0.025) == (lab == 1)
        assert np.all(pv[:, 0] < 0.025) == (lab == 0)


def test_bad_input_raises_project_errors():
    v, f = _sphere_sheet(R_BOWL, inward=True, max_polar=0.4)
    with pytest.raises(FormatError, match="face indices"):
        build_contact_geometry(v, f + len(v), "bad")
    with pytest.raises(FormatError, match="shape"):
        build_contact_geometry(v[:, :2], f, "bad")
    with pytest.raises(FormatError, match="NaN"):
        build_contact_geometry(np.where(v > 0, np.nan, v), f, "bad")
    with pytest.raises(ModelError, match="unknown method"):
        build_contact_geometry(v, f, "bad", method="voxels")
    with pytest.raises(ModelError, match="unknown parameter"):
        build_contact_geometry(v, f, "bad", patchsize=0.004)
    with pytest.raises(ModelError, match="must be > 0"):
        build_contact_geometry(v, f, "bad", thickness=0.0)
    spec = mujoco.MjSpec()
    with pytest.raises(ModelError, match="not in the model"):
        add_contact_pair(spec, ["nope"], ["nada"])


# ------------------------------------------------------------------ lenhart2015


def _knee_pose(flex: float, add: float, s: float) -> tuple[np.ndarray, np.ndarray]:
    """knee_r: R = Rz(-flex) Rx(add); the tibia moved by s along its own Y."""
    from scipy.spatial.transform import Rotation

    r = Rotation.from_euler("ZX", [-flex, add])
    R = r.as_matrix()
    q = r.as_quat()
    return s * R[:, 1], np.array([q[3], q[0], q[1], q[2]])


@pytest.mark.shared_data
def test_lenhart2015_tf_pair(shared_data, tmp_path):
    """Both compartments in contact at the pose where the true overlap (triangle centres of
    the tibial sheet against the femoral sheet's planes) is 0.75 mm in each; reported depth
    within 0.3 mm of it; the second build comes from the cache (collision time is measured by
    `bench knee-equilibrium`, not asserted here)."""
    import trimesh

    geo = shared_data / "lenhart2015" / "Geometry"
    meshes = {}
    for n in ("femur", "tibia"):
        m = trimesh.load(geo / f"lenhart2015-R-{n}-cartilage.stl", process=False)
        m.merge_vertices()
        meshes[n] = (np.asarray(m.vertices), np.asarray(m.faces))
    gf = build_contact_geometry(*meshes["femur"], "femur_cartilage", cache_dir=tmp_path)
    gt = build_contact_geometry(*meshes["tibia"], "tibia_cartilage", cache_dir=tmp_path)
    gf2 = build_contact_geometry(*meshes["femur"], "femur_cartilage", cache_dir=tmp_path)
    assert gf2.from_cache and not gf.from_cache
    assert gf2.key == gf.key and np.array_equal(gf2.face_piece, gf.face_piece)

    # measured with the scratch reference (notes/contact): flex 0, add -0.07 deg, s 0.374 mm
    pos, quat = _knee_pose(0.0, np.radians(-0.07), 0.000374)
    spec = mujoco.MjSpec()
    fem = spec.worldbody.add_body(name="femur_distal_r")
    tib = spec.worldbody.add_body(name="tibia_proximal_r", pos=pos, quat=quat)
    tib.add_freejoint()
    tib.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0], contype=0, conaffinity=0)
    add_contact_pair(
        spec, add_contact_geometry(spec, fem, gf), add_contact_geometry(spec, tib, gt), name="tf"
    )
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "tibia_proximal_r")
    R = data.xmat[tid].reshape(3, 3)
    p = np.array([data.contact[i].pos for i in range(data.ncon)])
    z_tib = (p - data.xpos[tid]) @ R[:, 2]
    d = -np.array([data.contact[i].dist for i in range(data.ncon)])
    for side in (z_tib < 0, z_tib > 0):  # medial (-Z) and lateral (+Z) plateau
        assert side.sum() >= 3
        assert abs(d[side].max() - 0.00075) < 0.0003


def test_hull_sag_zero_on_convex_patches_and_positive_on_concave(bowl_ball):
    """The ball's (convex) patches: hull through the vertices, sag ~0; the bowl's (concave,
    R = 30 mm) 4 mm patches: the hull is a lid of height ~ s^2 / (8 R) over the surface,
    averaged over the patch's vertices (between 0 and the centre's full sag)."""
    gb, gs = bowl_ball
    assert gs.piece_sag is not None and gb.piece_sag is not None
    assert len(gb.piece_sag) == len(gb.pieces)
    assert float(np.max(gs.piece_sag)) < 1e-6
    full = 0.004**2 / (8 * R_BOWL)  # ~67 um at the centre of a 4 mm patch
    mean = float(np.median(gb.piece_sag))
    assert 0.1 * full < mean < 2.0 * full


def test_hull_sag_is_cached(tmp_path):
    v, f = _sphere_sheet(R_BOWL, inward=True, max_polar=0.5)
    g1 = build_contact_geometry(v, f, "bowl", cache_dir=tmp_path)
    g2 = build_contact_geometry(v, f, "bowl", cache_dir=tmp_path)
    assert g2.from_cache
    np.testing.assert_array_equal(g1.piece_sag, g2.piece_sag)
