"""Elastic-foundation cartilage contact as generalized forces, for the quasi-static solver.

MuJoCo's soft contact on the convex prisms of a converted knee reproduces the elastic
foundation's force (``knee calibrate``) but not its smoothness: one contact per pair of
4 mm pieces, whose depth and normal jump as pieces enter or the deepest feature switches
faces, makes the contact force rough on a ~10 um scale, far coarser than the solver's
0.1 N / 0.01 N m tolerances (at ~1e6 N/m, 0.1 N is 0.1 um). The elastic foundation
itself (:mod:`readysim_mj.knee.contact_ef`: one ray per casting triangle, ~8.6k on
lenhart2015's tibial cartilage) is continuous in the pose: each triangle's force keeps
its own normal and grows from zero pressure at zero depth, so a triangle entering contact
adds no jump, and the depth is piecewise linear over the target's triangles (kinks of
~1/1000 of the stiffness each). The solver therefore balances the elastic-foundation
forces themselves on a contact-free copy of the model (``contact="ef"``, the default where
every contact pair names two contact meshes whose files can be read); MuJoCo's calibrated
soft contact remains the model's contact for forward simulation and viewing.

Per pair, the casting mesh's triangles that can touch are kept from a probe (every
triangle whose centre is within ``max_proximity`` + ``PROBE_DISTANCE`` of the target); a
probe serves while no casting centre has moved more than ``PROBE_DISTANCE / 2`` relative to
the target since it was made (the largest displacement, exactly: at a vertex of the
centres' convex hull). The PROBE_RECORDS latest probes are kept, so a solver's line search
that returns to a region it left finds its probe again. Each ray first tests the target
triangle it hit last time (a single Moller-Trumbore test) and searches only when that
misses; the search reuses the ray's nearest target centres from the pair's
:class:`~readysim_mj.knee.contact_ef.RayCache` while they are certain to be unchanged (the
ray moved less than half the gap to the next centre), so that at a solver's small steps
no KD-tree query is made. None of this changes a result: each evaluation equals a full
``ef_contact`` of the pair (no candidate set, hint or cache; ``side_limit=SIDE_LIMIT``).

The contact stiffness for the Newton step is formed with the hit planes frozen: each
contacting triangle's depth along its ray to the plane of its hit triangle, a closed form
in the relative pose, differenced over the secondary coordinates (no ray casting).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from readysim_mj.errors import ModelError, ReadySimError
from readysim_mj.knee import contact_ef as ef
from readysim_mj.knee.kinematics import relative, side_loads

PROBE_DISTANCE = 0.004  # m: beyond max_proximity, kept in a probe's candidate set
SIDE_LIMIT = 0.00025  # m: rays from farther outside the target's tangent plane are not cast
BAND_SLACK = 0.0005  # m: allowance of the probe-time planes (see _band)
PROBE_RECORDS = 4  # probes kept: a solver's line search returns to poses it probed before
_STIFF_STEP = 1e-7  # coordinate units (m, rad): frozen-plane finite differences

__all__ = ["EFPair", "EFContacts", "ef_contacts", "ef_generalized", "ef_stiffness", "PROBE_DISTANCE",
           "primitive_layer", "primitive_surface", "modulus_scale"]


@dataclass
class EFPair:
    """One cartilage pair: target and casting meshes (body frames) and the solver's state."""

    name: str
    target: ef.EFMesh
    casting: ef.EFMesh
    index: ef.TriangleIndex
    target_body: int
    casting_body: int
    casting_body_name: str
    formulation: str
    lumped: bool
    min_proximity: float
    max_proximity: float
    reach: float  # m: largest distance of a casting centre from its body origin
    hint: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    near: np.ndarray | None = None
    near_tri: np.ndarray | None = None  # target triangle nearest each candidate at the probe
    near_pose: np.ndarray | None = None
    last: ef.EFResult | None = None
    probes: int = 0
    cache: ef.RayCache | None = None  # nearest target centres per casting triangle
    records: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    # the PROBE_RECORDS latest probes (near, near_tri, pose), most recently used first
    extreme: np.ndarray | None = None  # casting centres on their convex hull (all: no hull)


@dataclass
class EFContacts:
    pairs: list[EFPair]


def _body(model, name: str, pair: str) -> int:
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, str(name))
    if bid < 0:
        raise ModelError(f"contact pair {pair!r}: body {name!r} is not in the model")
    return int(bid)


_MESHES: dict[str, tuple[ef.EFMesh, ef.TriangleIndex]] = {}


def _mesh(mesh_meta: Mapping[str, Any]) -> tuple[ef.EFMesh, ef.TriangleIndex]:
    """The EFMesh and its ray-casting index of a contact-mesh entry (cached per process by
    the entry's content: files, scale, pose, layer properties)."""
    import json

    key = json.dumps({k: v for k, v in mesh_meta.items() if k not in ("geoms", "face_piece",
                                                                   "piece_component", "piece_sag")},
                     sort_keys=True, default=str)
    hit = _MESHES.get(key)
    if hit is None:
        m = ef.load_ef_mesh(dict(mesh_meta))
        hit = (m, ef.target_index(m))
        if len(_MESHES) > 16:
            _MESHES.clear()
        _MESHES[key] = hit
    return hit


# ------------------------------------------------------------ primitive-geom pairs

PRIMITIVE_LAYER_THICKNESS = 0.002  # m per layer (two layers in series: 4 mm of cartilage)
PRIMITIVE_POISSON = 0.45
PRIMITIVE_REFERENCE_DEPTH = 0.001  # m: the overlap at which the layer matches the pair's stiffness
PRIMITIVE_SPACING = 0.00075  # m: edge length of the box-face grid
PRIMITIVE_SPHERE_SUBDIVISIONS = 5  # icosphere: 20480 triangles (edge ~0.8 mm at r = 22 mm)
_PRIMS: dict[tuple, tuple[ef.EFMesh, ef.TriangleIndex]] = {}


def _geom_radius(model, gid: int) -> float:
    """Curvature radius of a primitive's articular face: a sphere's radius, inf for a box."""
    t = int(model.geom_type[gid])
    if t == int(mujoco.mjtGeom.mjGEOM_SPHERE):
        return float(model.geom_size[gid, 0])
    if t == int(mujoco.mjtGeom.mjGEOM_BOX):
        return np.inf
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, gid)
    raise ModelError(f"contact geom {name!r}: the elastic foundation of a primitive pair takes "
                     f"spheres and boxes (a box's +z face), found geom type {t}")


def _pair_geoms(model, pair: Mapping[str, Any]) -> list[int]:
    """[target, casting] geom ids of a primitive pair ('geoms': two geom names)."""
    name = str(pair.get("name", "?"))
    geoms = pair.get("geoms")
    if not isinstance(geoms, (list, tuple)) or len(geoms) != 2:
        raise ModelError(f"contact pair {name!r}: expected 'geoms' [target geom, casting geom]")
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, str(g)) for g in geoms]
    for g, i in zip(geoms, ids, strict=True):
        if i < 0:
            raise ModelError(f"contact pair {name!r}: geom {g!r} is not in the model")
    return ids


def primitive_layer(model, pair: Mapping[str, Any]) -> float:
    """Elastic modulus E [Pa] of the two equal layers (each PRIMITIVE_LAYER_THICKNESS,
    Poisson PRIMITIVE_POISSON) on a primitive pair whose elastic-foundation force at the
    reference overlap d_ref matches the pair's linear normal stiffness K_n
    (``pair['normal_stiffness_n_per_m']``, the stiffness the pair's soft contact was set to).

    A rigid sphere of radius R (or two of radii R1, R2: R = R1 R2 / (R1 + R2)) on a thin
    linear layer of aggregate modulus K and total thickness H carries F = pi R (K / H) d^2
    at overlap d (pressure K d(r) / H, d(r) = d - r^2 / (2 R)), so K = K_n H / (pi R d_ref):
    the two laws agree at d_ref, the foundation is softer below it and stiffer above."""
    try:
        kn = float(pair["normal_stiffness_n_per_m"])
    except (KeyError, TypeError, ValueError):
        raise ModelError(f"contact pair {pair.get('name')!r}: the elastic foundation of a primitive "
                         "pair needs its 'normal_stiffness_n_per_m'") from None
    d_ref = float(pair.get("reference_depth_m", PRIMITIVE_REFERENCE_DEPTH))
    ids = _pair_geoms(model, pair)
    curv = sum(1.0 / _geom_radius(model, g) for g in ids)
    if not curv > 0:
        raise ModelError(f"contact pair {pair.get('name')!r}: two flat faces have no elastic "
                         "foundation closed form (one geom must be a sphere)")
    k = kn * 2.0 * PRIMITIVE_LAYER_THICKNESS * curv / (np.pi * d_ref)
    nu = PRIMITIVE_POISSON
    return float(k * (1 + nu) * (1 - 2 * nu) / (1 - nu))


def primitive_surface(model, gid: int, modulus: float) -> tuple[ef.EFMesh, ef.TriangleIndex]:
    """A triangulated articular face of a primitive geom in its body frame (a sphere: an
    icosphere; a box: its +z face as a PRIMITIVE_SPACING grid), normals out of the articular
    side, layer PRIMITIVE_LAYER_THICKNESS thick of modulus ``modulus`` (cached)."""
    import trimesh

    size = tuple(float(x) for x in model.geom_size[gid])
    key = (int(model.geom_type[gid]), size, tuple(model.geom_pos[gid]), tuple(model.geom_quat[gid]),
           float(modulus))
    hit = _PRIMS.get(key)
    if hit is not None:
        return hit
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, gid) or f"geom{gid}"
    if np.isfinite(_geom_radius(model, gid)):
        s = trimesh.creation.icosphere(subdivisions=PRIMITIVE_SPHERE_SUBDIVISIONS, radius=size[0])
        v, f = np.asarray(s.vertices), np.asarray(s.faces)
    else:
        nx = max(2, int(np.ceil(2 * size[0] / PRIMITIVE_SPACING)) + 1)
        ny = max(2, int(np.ceil(2 * size[1] / PRIMITIVE_SPACING)) + 1)
        gx, gy = np.meshgrid(np.linspace(-size[0], size[0], nx), np.linspace(-size[1], size[1], ny),
                             indexing="ij")
        v = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, size[2])])
        i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
        a = (i * ny + j).ravel()
        b, c, dd = a + ny, a + ny + 1, a + 1
        f = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, dd])])  # +z normals
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, model.geom_quat[gid])
    v = v @ R.reshape(3, 3).T + model.geom_pos[gid]
    m = ef.make_ef_mesh(v, f, name, thickness=PRIMITIVE_LAYER_THICKNESS, elastic_modulus=modulus,
                        poissons_ratio=PRIMITIVE_POISSON)
    hit = (m, ef.target_index(m))
    if len(_PRIMS) > 32:
        _PRIMS.clear()
    _PRIMS[key] = hit
    return hit


def _primitive_pairs(model, pairs: Sequence[Mapping[str, Any]], scale: float) -> list[EFPair]:
    out = []
    for p in pairs:
        name = str(p.get("name", "?"))
        ids = _pair_geoms(model, p)
        e = primitive_layer(model, p) * scale
        tgt, tidx = primitive_surface(model, ids[0], e)
        cst, _ = primitive_surface(model, ids[1], e)
        cb = int(model.geom_bodyid[ids[1]])
        out.append(EFPair(
            name=name, target=tgt, casting=cst, index=tidx, target_body=int(model.geom_bodyid[ids[0]]),
            casting_body=cb,
            casting_body_name=mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, cb) or "",
            formulation="linear", lumped=False, min_proximity=0.0, max_proximity=0.01,
            reach=float(np.max(np.linalg.norm(cst.centres, axis=1))),
            hint=np.full(len(cst.faces), -1, np.int64), cache=ef.ray_cache(cst, tidx)))
    return out


def _scaled(mesh: ef.EFMesh, scale: float) -> ef.EFMesh:
    import dataclasses

    return mesh if scale == 1.0 else dataclasses.replace(mesh, elastic_modulus=mesh.elastic_modulus * scale)


def modulus_scale(contact_meta: Mapping[str, Any]) -> float:
    """``meta['contact']['ef_modulus_scale']`` (default 1): a factor on every layer's modulus."""
    s = contact_meta.get("ef_modulus_scale", 1.0)
    try:
        s = float(s)
    except (TypeError, ValueError):
        s = float("nan")
    if not s > 0:
        raise ModelError(f"meta['contact']['ef_modulus_scale'] must be a number > 0, found {s!r}")
    return s


def ef_contacts(model, contact_meta: Mapping[str, Any], primitives: bool = False) -> EFContacts | None:
    """The elastic-foundation pairs of ``meta['contact']``, or None when a pair names no
    contact meshes (primitive-geom pairs: MuJoCo's contact is already smooth there) or a
    mesh file cannot be read (the reason is raised by ``contact="ef"`` callers).

    primitives: pairs of primitive geoms ('geoms': [target, casting], spheres and boxes, as
    on the built-in model) get an elastic foundation too: their faces triangulated
    (:func:`primitive_surface`), two linear layers whose modulus matches the pair's soft
    contact at the reference overlap (:func:`primitive_layer`). Every layer's modulus is
    multiplied by :func:`modulus_scale`."""
    pairs = list(contact_meta.get("pairs", []) or [])
    meshes = {m["name"]: m for m in contact_meta.get("meshes", []) or []}
    scale = modulus_scale(contact_meta)
    if primitives and pairs and all("geoms" in p and "target" not in p for p in pairs):
        return EFContacts(_primitive_pairs(model, pairs, scale))
    if not pairs or not all("target" in p and "casting" in p for p in pairs):
        return None
    out = []
    for p in pairs:
        for role in ("target", "casting"):
            n = p[role]
            if n not in meshes:
                raise ModelError(f"contact pair {p.get('name')!r}: {role} mesh {n!r} is not in "
                                 f"meta['contact']['meshes'] ({sorted(meshes)})")
        tgt, tidx = _mesh(meshes[p["target"]])
        cst, _ = _mesh(meshes[p["casting"]])
        tgt, cst = _scaled(tgt, scale), _scaled(cst, scale)
        name = str(p.get("name", f"{p['casting']}_on_{p['target']}"))
        out.append(EFPair(
            name=name, target=tgt, casting=cst, index=tidx,
            target_body=_body(model, meshes[p["target"]]["body"], name),
            casting_body=_body(model, meshes[p["casting"]]["body"], name),
            casting_body_name=str(meshes[p["casting"]]["body"]),
            formulation=str(p.get("elastic_foundation_formulation") or "nonlinear"),
            lumped=bool(p.get("use_lumped_contact_model", False)),
            min_proximity=float(p.get("min_proximity") or 0.0),
            max_proximity=float(p.get("max_proximity") or 0.01),
            reach=float(np.max(np.linalg.norm(cst.centres, axis=1))) if len(cst.centres) else 0.0,
            hint=np.full(len(cst.faces), -1, np.int64),
            cache=ef.ray_cache(cst, tidx),
        ))
    return EFContacts(out)


def try_ef_contacts(model, contact_meta: Mapping[str, Any]) -> tuple[EFContacts | None, str]:
    """(pairs or None, why not) without raising: for the solver's automatic choice."""
    try:
        return ef_contacts(model, contact_meta), ""
    except ReadySimError as exc:
        return None, str(exc)


def _pose(d, bid: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = d.xmat[bid].reshape(3, 3)
    T[:3, 3] = d.xpos[bid]
    return T


def _relative(d, tb: int, cb: int) -> np.ndarray:
    """4x4 target body <- casting body at the kinematics of ``d``."""
    return relative(_pose(d, tb), _pose(d, cb))


def _extreme(c: np.ndarray) -> np.ndarray:
    """The points of c on their convex hull (all of them where it is flat or degenerate)."""
    if len(c) < 5:
        return c.copy()
    from scipy.spatial import ConvexHull, QhullError

    try:
        return c[ConvexHull(c).vertices].copy()
    except (QhullError, ValueError):
        return c.copy()


def _motion(p: EFPair, pose: np.ndarray | None, T: np.ndarray) -> float:
    """How far the casting centre that moved most moved from ``pose`` to ``T`` (m; inf
    without a pose): max |(R_T - R_pose) c + t_T - t_pose| over the centres c, a convex
    function of c, so its maximum is at a vertex of their convex hull."""
    if pose is None:
        return np.inf
    if p.extreme is None:
        p.extreme = _extreme(p.casting.centres)
    disp = p.extreme @ (T[:3, :3] - pose[:3, :3]).T + (T[:3, 3] - pose[:3, 3])
    return float(np.sqrt(np.max(np.einsum("ij,ij->i", disp, disp)))) if len(disp) else 0.0


def _moved(p: EFPair, T: np.ndarray) -> float:
    return _motion(p, p.near_pose, T)


def _use_probe(p: EFPair, T: np.ndarray) -> None:
    """Make current a kept probe within its validity (PROBE_DISTANCE / 2) of T, else probe."""
    for i, (near, near_tri, pose) in enumerate(p.records):
        if _motion(p, pose, T) <= 0.5 * PROBE_DISTANCE:
            if i:
                p.records.insert(0, p.records.pop(i))
            p.near, p.near_tri, p.near_pose = near, near_tri, pose
            return
    _probe(p, T)


def _probe(p: EFPair, T: np.ndarray) -> None:
    """Casting triangles that may touch while the pose stays within half PROBE_DISTANCE:
    the centre within ``ef_contact``'s search reach of a target centre and less than
    PROBE_DISTANCE outside that target triangle's plane (a centre outside the target moves
    away from it along its ray, so only penetrating centres hit)."""
    r, t = T[:3, :3], T[:3, 3]
    c_t = p.casting.centres @ r.T + t
    reach = min(p.max_proximity, 0.008) + 0.002 + PROBE_DISTANCE
    dist, j = p.index.tree.query(c_t, k=1, distance_upper_bound=reach)
    near = np.flatnonzero(np.isfinite(dist))
    side = np.einsum("ij,ij->i", c_t[near] - p.index.centres[j[near]], p.index.normals[j[near]])
    keep = side < PROBE_DISTANCE
    p.near = near[keep]
    p.near_tri = j[near][keep]
    p.near_pose = T.copy()
    p.probes += 1
    p.records.insert(0, (p.near, p.near_tri, p.near_pose))
    del p.records[PROBE_RECORDS:]


def _band(p: EFPair, T: np.ndarray) -> np.ndarray:
    """The probe's candidates still within SIDE_LIMIT + BAND_SLACK outside the plane of the
    target triangle nearest them at the probe: within the probe's validity (a relative motion
    of PROBE_DISTANCE / 2) that plane departs from the surface under the centre by
    < (PROBE_DISTANCE / 2)^2 / (2 x 20 mm) = 0.1 mm, so a centre left out is more than
    SIDE_LIMIT outside the surface and ``ef_contact`` would not cast it either."""
    r, t = T[:3, :3], T[:3, 3]
    c_t = p.casting.centres[p.near] @ r.T + t
    side = np.einsum("ij,ij->i", c_t - p.index.centres[p.near_tri], p.index.normals[p.near_tri])
    return p.near[side < SIDE_LIMIT + BAND_SLACK]


def _pair_result(p: EFPair, d) -> ef.EFResult:
    T = _relative(d, p.target_body, p.casting_body)
    if _moved(p, T) > 0.5 * PROBE_DISTANCE:
        _use_probe(p, T)
    if p.cache is None:
        p.cache = ef.ray_cache(p.casting, p.index)
    res = ef.ef_contact(p.target, p.casting, T, p.formulation, p.lumped, p.min_proximity,
                        p.max_proximity, index=p.index, subset=_band(p, T), hint=p.hint,
                        side_limit=SIDE_LIMIT, cache=p.cache)
    p.hint = res.target_tri.copy()
    p.last = res
    return res


def _apply(m, d, p: EFPair, force: np.ndarray, moment: np.ndarray, qfrc: np.ndarray) -> None:
    """Add the generalized force of a casting-frame force/moment (about the casting origin)
    on the casting body and its reaction on the target body."""
    R = d.xmat[p.casting_body].reshape(3, 3)
    fw, mw = R @ force, R @ moment
    x0 = d.xpos[p.casting_body].copy()
    mujoco.mj_applyFT(m, d, fw, mw, x0, p.casting_body, qfrc)
    mujoco.mj_applyFT(m, d, -fw, -mw, x0, p.target_body, qfrc)


def ef_generalized(ec: EFContacts, m, d) -> np.ndarray:
    """qfrc [nv] of every pair's elastic-foundation contact at the kinematics of ``d``
    (after mj_inverse or mj_kinematics + mj_comPos); each pair keeps its result in ``last``."""
    q = np.zeros(m.nv)
    for p in ec.pairs:
        res = _pair_result(p, d)
        if res.force.any():
            _apply(m, d, p, res.force, res.moment, q)
    return q


@dataclass(frozen=True)
class _Frozen:
    c: np.ndarray
    n: np.ndarray
    area: np.ndarray
    h_c: np.ndarray
    h_t: np.ndarray
    plane_p: np.ndarray
    plane_n: np.ndarray


def _frozen(p: EFPair) -> _Frozen | None:
    res = p.last
    if res is None:
        return None
    on = np.flatnonzero(res.target_tri >= 0)
    if len(on) == 0:
        return None
    j = res.target_tri[on]
    return _Frozen(p.casting.centres[on], p.casting.normals[on], p.casting.areas[on],
                   p.casting.thickness[on], p.target.thickness[j], p.index.p0[j], p.index.normals[j])


def _frozen_force(p: EFPair, fz: _Frozen, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Casting-frame force and moment with each contacting ray's hit plane held fixed."""
    r, t = T[:3, :3], T[:3, 3]
    c_t = fz.c @ r.T + t
    n_t = fz.n @ r.T
    den = np.einsum("ij,ij->i", fz.plane_n, n_t)
    safe = np.where(np.abs(den) > 1e-9, den, np.inf)
    depth = np.einsum("ij,ij->i", fz.plane_n, c_t - fz.plane_p) / safe
    depth = np.clip(depth, 0.0, None)
    k_c = ef.layer_modulus(p.casting.elastic_modulus, p.casting.poissons_ratio)
    k_t = ef.layer_modulus(p.target.elastic_modulus, p.target.poissons_ratio)
    pr = ef.two_layer_pressure(depth, fz.h_c, fz.h_t, k_c, k_t, p.formulation, p.lumped,
                               0.5 * (p.casting.elastic_modulus + p.target.elastic_modulus),
                               0.5 * (p.casting.poissons_ratio + p.target.poissons_ratio))
    f = -fz.n * (pr * fz.area)[:, None]
    return f.sum(axis=0), ef._cross(fz.c, f).sum(axis=0)


def ef_stiffness(ec: EFContacts, m, d, set_state, x: np.ndarray, jmap_s: np.ndarray) -> np.ndarray:
    """d(jmap_s^T qfrc_ef)/dx at x with frozen hit planes (ns x ns), by forward differences.

    set_state(d, x): writes the secondary vector x into ``d``'s qpos (the rest held);
    ``d`` is scratch data of ``m``; the pairs' ``last`` results at x define the planes."""
    frozen = [(p, _frozen(p)) for p in ec.pairs]
    frozen = [(p, fz) for p, fz in frozen if fz is not None]
    ns = len(x)
    if not frozen:
        return np.zeros((ns, ns))

    def gen(xv: np.ndarray) -> np.ndarray:
        set_state(d, xv)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        q = np.zeros(m.nv)
        for p, fz in frozen:
            f, mo = _frozen_force(p, fz, _relative(d, p.target_body, p.casting_body))
            _apply(m, d, p, f, mo, q)
        return jmap_s.T @ q

    g0 = gen(x)
    K = np.zeros((ns, ns))
    for j in range(ns):
        xp = x.copy()
        xp[j] += _STIFF_STEP
        K[:, j] = (gen(xp) - g0) / _STIFF_STEP
    return K


def pair_loads(ec: EFContacts, d, names: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """Per pair at its last evaluation: total force on the casting body (world, N), normal
    force on its medial / lateral side (N; side by z of the casting body frame, +z lateral
    for a right limb), centre of pressure (casting body frame, m), area (m^2), triangles."""
    out = {}
    for p in ec.pairs:
        if names is not None and p.name not in names:
            continue
        res = p.last
        R = d.xmat[p.casting_body].reshape(3, 3)
        if res is None or not np.any(res.target_tri >= 0):
            out[p.name] = {"body": p.casting_body_name, "total": np.zeros(3), "medial": 0.0,
                           "lateral": 0.0, "cop": np.full(3, np.nan), "area": 0.0, "n": 0}
            continue
        medial, lateral, _ = side_loads(p.casting.centres, res.pressure * p.casting.areas,
                                        p.casting_body_name)
        out[p.name] = {"body": p.casting_body_name, "total": R @ res.force,
                       "medial": medial, "lateral": lateral,
                       "cop": np.asarray(res.cop, float), "area": float(res.area),
                       "n": int(np.count_nonzero(res.target_tri >= 0))}
    return out
