"""Rerun recordings of a model package moving through a trial.

Entity paths (one scheme, used by every stage; ``<x>`` is a name escaped with
``rr.escape_entity_path_part``; time runs on the ``time`` timeline, a duration in s):

=====================================  ===========================================================
``/world``                             static ``ViewCoordinates.RIGHT_HAND_Y_UP`` (OpenSim's world)
``/world/bodies/<body>``               ``Transform3D`` per frame: the body's world pose (MuJoCo
                                       ``xpos``, ``xquat`` as xyzw), m
``/world/bodies/<body>/<geom>``        static ``Mesh3D`` of a visual (or contact) mesh geom, its
                                       vertices in the body frame (geom pose baked in)
``/world/markers/experimental/<m>``    ``Points3D``: the measured marker (absent where missing)
``/world/markers/model/<m>``           ``Points3D``: the model marker (its site)
``/world/markers/error/<m>``           ``LineStrips3D``: segment measured -> model, green (0 mm) to
                                       red (>= ``ERROR_RED_MM``)
``/world/muscles/<name>``              ``LineStrips3D`` through the tendon's path points (sites and
                                       wrap tangent points, MuJoCo ``wrap_xpos``); colour blue ->
                                       red with activation, radius grows with force
``/world/ligaments/<name>``            ``LineStrips3D`` along the ligament; colour yellow -> red by
                                       force (by strain when no force is given), slack ones grey
``/world/contact/<pair>/points``       ``Points3D``: the contact points of the pair
``/world/contact/<pair>/force``        ``Arrows3D`` at the COP, ``ARROW_M_PER_N`` m per N
``/world/contact/<pair>/cop``          ``Points3D``: the centre of pressure
``/world/grf/<plate>``                 ``Arrows3D``: ground reaction force at the plate's COP
``/plots/joint_angles/<coord>``        ``Scalars``: deg (rotational) or mm (translational)
``/plots/muscle_forces/<name>``        ``Scalars``: N
``/plots/ligament_forces/<name>``      ``Scalars``: N
``/plots/contact_bw/<pair>/model``     ``Scalars``: |F| / body weight
``/plots/contact_bw/<pair>/measured``  ``Scalars``: a measured curve (e.g. eTibia), BW
``/plots/marker_rmse_mm``              ``Scalars``: RMS marker error per frame over the markers
                                       measured that frame, mm
``/plots/reserves/<coord>``            ``Scalars``: reserve actuator torque/force, N m or N
=====================================  ===========================================================

All poses are computed with MuJoCo first (one ``mj_kinematics``/``mj_tendon`` per frame) and sent
as Arrow columns built straight from numpy with rerun's own component descriptors: one record
batch for all the temporal columns on the frames' times, one for the static data (styles,
meshes), never one log call per frame or per entity. Rerun stores positions as float32 (about
6e-8 m resolution at 1 m).
"""

from __future__ import annotations

import functools
import gc
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import ModelError, ReadySimError

__all__ = [
    "ARROW_M_PER_N",
    "ERROR_RED_MM",
    "TIMELINE",
    "ContactFrames",
    "GRFFrames",
    "Kinematics",
    "RecordFrames",
    "blueprint",
    "compute_kinematics",
    "entity",
    "record",
]

TIMELINE = "time"
ARROW_M_PER_N = 5e-4  # arrow length per newton (1000 N -> 0.5 m)
ERROR_RED_MM = 40.0  # marker error shown fully red
KNEE_BODY_PREFIXES = ("femur", "tibia", "patella")
# Styles the 3D views supply as defaults (so the many marker, muscle and ligament entities
# carry no style column of their own: each Arrow column costs rerun's encoder time)
DEFAULT_POINT_RGB = (240, 240, 240)  # model markers
DEFAULT_POINT_RADIUS_M = 0.008  # markers
DEFAULT_STRIP_RGB = (200, 60, 60)  # muscles without activations
DEFAULT_STRIP_RADIUS_M = 0.003  # marker error segments, ligaments, muscles without forces
MUSCLE_RGB = DEFAULT_STRIP_RGB


def entity(*parts: str) -> str:
    """An entity path from its parts, each escaped (``entity('world', 'bodies', 'femur_r')``)."""
    import rerun as rr

    return "/" + "/".join(rr.escape_entity_path_part(str(p)) for p in parts)


@dataclass(frozen=True)
class ContactFrames:
    """One contact pair over the frames: total force (n, 3) N on the second body, centre of
    pressure (n, 3) m (NaN where no contact), and optionally the contact points of each frame
    (a tuple of n (k_i, 3) arrays, m)."""

    name: str
    force: np.ndarray
    cop: np.ndarray
    points: tuple[np.ndarray, ...] | None = None


@dataclass(frozen=True)
class GRFFrames:
    """One force plate: ground reaction force (n, 3) N and its centre of pressure (n, 3) m."""

    name: str
    force: np.ndarray
    cop: np.ndarray


@dataclass(frozen=True)
class RecordFrames:
    """What to record, frame by frame (n frames). Anything left empty is not logged.

    time (n,) s. The pose is ``qpos`` (n, nq) or ``q`` (n, ncoord) with ``coordinates`` names
    (OpenSim coordinates of the package's coordinate map; missing ones take their default).
    markers: names with marker_xyz (n, m, 3) m, NaN where missing. muscles: names with
    activations (n, nmus) in [0, 1] and/or muscle_forces (n, nmus) N. ligaments: names with
    ligament_forces (n, nlig) N. contacts / grf: per pair / plate. reserves: names with
    reserve_values (n, k) N m or N.
    """

    time: np.ndarray
    qpos: np.ndarray | None = None
    q: np.ndarray | None = None
    coordinates: tuple[str, ...] = ()
    markers: tuple[str, ...] = ()
    marker_xyz: np.ndarray | None = None
    muscles: tuple[str, ...] = ()
    activations: np.ndarray | None = None
    muscle_forces: np.ndarray | None = None
    ligaments: tuple[str, ...] = ()
    ligament_forces: np.ndarray | None = None
    contacts: tuple[ContactFrames, ...] = ()
    grf: tuple[GRFFrames, ...] = ()
    reserves: tuple[str, ...] = ()
    reserve_values: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = int(np.asarray(self.time).shape[0]) if np.ndim(self.time) == 1 else -1
        if n < 1:
            raise ReadySimError(f"RecordFrames.time must be a non-empty (n,) array, got shape {np.shape(self.time)}")
        if self.qpos is None and self.q is None:
            raise ReadySimError("RecordFrames needs qpos (n, nq) or q (n, ncoord) with coordinate names")

        def check(name: str, arr: Any, cols: int | None, tail: tuple[int, ...] = ()) -> None:
            if arr is None:
                return
            shape = np.shape(arr)
            want = (n,) + ((cols,) if cols is not None else shape[1:2]) + tail
            if shape != want:
                raise ReadySimError(f"RecordFrames.{name} has shape {shape}, expected {want}")

        check("qpos", self.qpos, None)
        check("q", self.q, len(self.coordinates))
        check("marker_xyz", self.marker_xyz, len(self.markers), (3,))
        check("activations", self.activations, len(self.muscles))
        check("muscle_forces", self.muscle_forces, len(self.muscles))
        check("ligament_forces", self.ligament_forces, len(self.ligaments))
        check("reserve_values", self.reserve_values, len(self.reserves))
        for c in self.contacts:
            check(f"contacts[{c.name!r}].force", c.force, 3)
            check(f"contacts[{c.name!r}].cop", c.cop, 3)
            if c.points is not None and len(c.points) != n:
                raise ReadySimError(f"contact {c.name!r} has points for {len(c.points)} frames, expected {n}")
        for g in self.grf:
            check(f"grf[{g.name!r}].force", g.force, 3)
            check(f"grf[{g.name!r}].cop", g.cop, 3)

    @property
    def n_frames(self) -> int:
        return int(np.asarray(self.time).shape[0])


@dataclass(frozen=True)
class Kinematics:
    """MuJoCo's poses for each frame: body positions (n, nbody, 3) m and quaternions
    (n, nbody, 4) wxyz, site positions (n, nsite, 3) m, tendon lengths (n, ntendon) m, and the
    path of each requested tendon as (counts (n,) int, points (sum counts, 3) m): frame f's
    points are ``points[offsets[f]:offsets[f + 1]]`` with ``offsets = [0, cumsum(counts)]``."""

    xpos: np.ndarray
    xquat: np.ndarray
    site_xpos: np.ndarray
    ten_length: np.ndarray
    paths: tuple[tuple[np.ndarray, np.ndarray], ...] = field(default_factory=tuple)

    def path(self, k: int, frame: int) -> np.ndarray:
        """The (m, 3) path points of requested tendon ``k`` at ``frame``."""
        counts, pts = self.paths[k]
        a = int(np.sum(counts[:frame]))
        return pts[a : a + int(counts[frame])]


def _qpos(package, frames: RecordFrames) -> np.ndarray:
    model = package.model
    if frames.qpos is not None:
        qp = np.asarray(frames.qpos, float)
        if qp.shape[1] != model.nq:
            raise ModelError(f"RecordFrames.qpos has {qp.shape[1]} columns, the model has nq = {model.nq}")
        return qp
    cmap = package.coordinate_map()
    q = np.tile(cmap.defaults, (frames.n_frames, 1))
    for j, name in enumerate(frames.coordinates):
        q[:, cmap.index(name)] = np.asarray(frames.q, float)[:, j]
    return cmap.qpos(q)


def compute_kinematics(model, qpos: np.ndarray, tendons: Sequence[int] = ()) -> Kinematics:
    """Body, site and tendon-path poses for each row of ``qpos`` (n, nq).

    A tendon's path is MuJoCo's ``wrap_xpos[ten_wrapadr : ten_wrapadr + ten_wrapnum]`` (its
    sites and the tangent points of the wrap geoms it touches that frame), pulleys left out.
    """
    import mujoco

    qpos = np.atleast_2d(np.asarray(qpos, float))
    n = qpos.shape[0]
    data = mujoco.MjData(model)
    xpos = np.empty((n, model.nbody, 3))
    xquat = np.empty((n, model.nbody, 4))
    site = np.empty((n, model.nsite, 3))
    tlen = np.zeros((n, model.ntendon))
    tendons = np.asarray([int(t) for t in tendons], int)
    nt = tendons.size
    kcount = np.zeros((n, nt), np.int64)
    frame_pts: list[np.ndarray] = []
    frame_obj: list[np.ndarray] = []
    wxv = data.wrap_xpos.reshape(-1, 3)
    wov = data.wrap_obj.reshape(-1)
    for f in range(n):
        data.qpos[:] = qpos[f]
        mujoco.mj_kinematics(model, data)
        if model.ntendon:
            # lengths and wrap points need only the kinematics (mj_comPos feeds ten_J, unused here)
            mujoco.mj_tendon(model, data)
            tlen[f] = data.ten_length
        xpos[f] = data.xpos
        xquat[f] = data.xquat
        site[f] = data.site_xpos
        if nt:  # copy only the requested tendons' rows of wrap_xpos
            a = data.ten_wrapadr[tendons]
            k = data.ten_wrapnum[tendons]
            idx = np.repeat(a - (np.cumsum(k) - k), k) + np.arange(int(k.sum()))
            frame_pts.append(wxv[idx])
            frame_obj.append(wov[idx])
            kcount[f] = k
    paths = []
    if nt:  # point p belongs to (frame fi[p], tendon ti[p]); regroup tendon-major, frames in order
        pts = np.concatenate(frame_pts) if frame_pts else np.zeros((0, 3))
        obj = np.concatenate(frame_obj) if frame_obj else np.zeros(0, int)
        per = kcount.reshape(-1)
        ti = np.repeat(np.tile(np.arange(nt), n), per)
        fi = np.repeat(np.repeat(np.arange(n), nt), per)
        keep = obj != -2  # pulleys separate branches; they are not points
        ti, fi, pts = ti[keep], fi[keep], pts[keep]
        order = np.argsort(ti, kind="stable")
        pts = pts[order]
        counts = np.bincount(ti * n + fi, minlength=nt * n).astype(np.int64).reshape(nt, n)
        ends = np.concatenate([[0], np.cumsum(counts.sum(axis=1))])
        paths = [(counts[i], pts[ends[i] : ends[i + 1]]) for i in range(nt)]
    return Kinematics(xpos=xpos, xquat=xquat, site_xpos=site, ten_length=tlen, paths=tuple(paths))


# ----------------------------------------------------------------------------- colours


def _lerp_rgb(a: Sequence[int], b: Sequence[int], s: np.ndarray) -> np.ndarray:
    s = np.clip(np.nan_to_num(np.asarray(s, float)), 0.0, 1.0)[..., None]
    return (np.asarray(a, float) * (1 - s) + np.asarray(b, float) * s).round().astype(np.uint8)


BLUE, RED, GREEN, YELLOW, GREY = (40, 90, 220), (225, 30, 30), (40, 200, 60), (235, 205, 60), (110, 110, 110)


# ----------------------------------------------------------------------------- helpers


def _name2id(model, kind, name: str) -> int:
    import mujoco

    return int(mujoco.mj_name2id(model, kind, name))


def _bw(model) -> float:
    return float(np.sum(model.body_mass) * np.linalg.norm(model.opt.gravity)) or 1.0


@functools.cache
def _schema(archetype: str) -> dict[str, tuple[dict[bytes, bytes], Any]]:
    """component field -> (Arrow field metadata without the entity path, value type), read once
    from rerun's own columns/batches for ``archetype``, so that columns built here directly
    carry exactly rerun's descriptors and types."""
    import rerun as rr

    z3 = np.zeros((1, 3), np.float32)
    one = np.array([1], np.int32)
    if archetype == "Points3D":
        cols = rr.Points3D.columns(positions=z3, colors=[0], radii=[0.1]).partition(one)
    elif archetype == "LineStrips3D":
        cols = rr.LineStrips3D.columns(strips=[z3], colors=[0], radii=[0.1]).partition(one)
    elif archetype == "Transform3D":
        cols = rr.Transform3D.columns(translation=z3, quaternion=np.array([[0, 0, 0, 1]], np.float32))
    elif archetype == "Scalars":
        cols = rr.Scalars.columns(scalars=np.zeros(1))
    elif archetype == "Arrows3D":
        cols = rr.Arrows3D.columns(origins=z3, vectors=z3, colors=[0], radii=[0.1]).partition(one)
    elif archetype == "Mesh3D":
        cols = rr.Mesh3D(vertex_positions=np.zeros((3, 3), np.float32), triangle_indices=np.array([[0, 1, 2]], np.uint32),
                         albedo_factor=np.array([1, 2, 3, 4], np.uint8)).as_component_batches()
    else:
        raise ModelError(f"no direct Arrow schema for rerun archetype {archetype!r}")
    out: dict[str, tuple[dict[bytes, bytes], Any]] = {}
    for col in cols:
        d = col.component_descriptor()
        md = {b"rerun:component": d.component.encode(), b"rerun:kind": b"data"}
        if d.archetype:
            md[b"rerun:archetype"] = d.archetype.encode()
        if d.component_type:
            md[b"rerun:component_type"] = d.component_type.encode()
        t = col.as_arrow_array().type
        out[d.component.split(":", 1)[1]] = (md, t.value_type if hasattr(t, "value_type") and archetype != "Mesh3D" else t)
    return out


def _np_dtype(t: Any) -> Any:
    """numpy dtype of a primitive Arrow type (without pyarrow's pandas shim, which imports pandas)."""
    import pyarrow as pa

    for pt, dt in ((pa.float32(), np.float32), (pa.float64(), np.float64), (pa.uint32(), np.uint32),
                   (pa.int32(), np.int32), (pa.uint8(), np.uint8)):
        if t == pt:
            return dt
    raise ModelError(f"no numpy dtype for rerun's Arrow type {t}")


@functools.cache
def _kind(archetype: str, component: str) -> tuple[Any, Any, int]:
    """(value type, numpy dtype of its primitive, fixed-size list width or 0) of a component."""
    import pyarrow as pa

    vt = _schema(archetype)[component][1]
    if pa.types.is_fixed_size_list(vt):
        return vt, _np_dtype(vt.value_type), int(vt.list_size)
    if pa.types.is_list(vt):
        return vt, None, 0
    return vt, _np_dtype(vt), 0


def _values(archetype: str, component: str, data: Any):
    """The flat Arrow values of one component: an (k, d) array as fixed-size lists, a (k,)
    array as is; an Arrow array passes through."""
    import pyarrow as pa

    if isinstance(data, pa.Array):
        return data
    vt, dt, width = _kind(archetype, component)
    arr = pa.array(np.ascontiguousarray(data, dtype=dt).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(arr, type=vt) if width else arr.cast(vt) if arr.type != vt else arr


class _Sink:
    """The recording stream plus the columns waiting to be sent on the frames' shared time column.

    Columns on ``times`` are gathered and sent as one Arrow record batch (one chunk per entity,
    each column carrying its rerun descriptor); static data (styles, meshes) goes in one
    single-row record batch. Both are built straight from numpy with the descriptors of
    :func:`_schema`, with no rerun archetype objects per entity.
    """

    def __init__(self, rec, times: np.ndarray) -> None:
        self.rec = rec
        self.times = times
        self.pending: list[tuple[Any, Any]] = []
        self.static: list[tuple[Any, Any]] = []

    @staticmethod
    def _field(ent: str, archetype: str, component: str, arr: Any):
        import pyarrow as pa

        md = {**_schema(archetype)[component][0], b"rerun:entity_path": ent.encode()}
        return pa.field(f"{ent}:{archetype}:{component}", arr.type, metadata=md)

    def log_static(self, ent: str, archetype: str, **components: Any) -> None:
        """One static row of ``archetype`` at ``ent`` (each component: values for that row)."""
        import pyarrow as pa

        for comp, data in components.items():
            flat = _values(archetype, comp, data)
            arr = pa.ListArray.from_arrays(pa.array(np.array([0, len(flat)], np.int32)), flat)
            self.static.append((self._field(ent, archetype, comp, arr), arr))

    def columns(self, ent: str, archetype: str, lengths: np.ndarray | None, **components: Any) -> None:
        """Temporal columns of ``archetype`` at ``ent`` on the shared times: row f holds
        ``lengths[f]`` values of each component (None: one value per row)."""
        import pyarrow as pa

        n = len(self.times)
        offsets = np.arange(n + 1, dtype=np.int32) if lengths is None else np.concatenate(
            [[0], np.cumsum(lengths)]).astype(np.int32)
        off = pa.array(offsets)
        for comp, data in components.items():
            arr = pa.ListArray.from_arrays(off, _values(archetype, comp, data))
            self.pending.append((self._field(ent, archetype, comp, arr), arr))

    def flush_pending(self) -> None:
        import pyarrow as pa
        import rerun as rr

        if self.static:
            rr.send_record_batch(pa.RecordBatch.from_arrays([a for _, a in self.static],
                                                            schema=pa.schema([f for f, _ in self.static])),
                                 recording=self.rec, index=None)
            self.static.clear()
        if not self.pending:
            return
        fields = [pa.field(TIMELINE, pa.duration("ns"))] + [f for f, _ in self.pending]
        arrays = [pa.array(np.round(self.times * 1e9).astype("timedelta64[ns]"), pa.duration("ns"))]
        arrays += [a for _, a in self.pending]
        rr.send_record_batch(pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields)), recording=self.rec,
                             index=TIMELINE)
        self.pending.clear()


def _send_scalars(rec: _Sink, path: str, times: np.ndarray, values: np.ndarray) -> None:
    import rerun as rr

    if times is rec.times:
        rec.columns(path, "Scalars", None, scalars=np.asarray(values, float))
        return
    rec.rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=times)],
                         columns=rr.Scalars.columns(scalars=np.asarray(values, float)))


def _rgb_u32(color) -> np.ndarray:
    return np.array([(int(color[0]) << 24) | (int(color[1]) << 16) | (int(color[2]) << 8) | 255], np.uint32)


def _send_points(rec: _Sink, path: str, times: np.ndarray, xyz: np.ndarray, color=None,
                 radius: float | None = None) -> None:
    """One point per frame, none where ``xyz`` is NaN; colour / radius None: the views'
    defaults (:data:`DEFAULT_POINT_RGB`, :data:`DEFAULT_POINT_RADIUS_M`), no column logged."""
    ok = np.all(np.isfinite(xyz), axis=1)
    if not ok.any():
        return
    style: dict[str, Any] = {}
    if color is not None:
        style["colors"] = _rgb_u32(color)
    if radius is not None:
        style["radii"] = np.array([radius], np.float32)
    if style:
        rec.log_static(path, "Points3D", **style)
    rec.columns(path, "Points3D", ok.astype(np.int32), positions=xyz[ok])


def _pa_colors(rgb: np.ndarray):
    """Packed RGBA (uint32, alpha 255) as rerun's Color arrow array."""
    import pyarrow as pa

    c = np.asarray(rgb, np.uint32)
    return pa.array((c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | np.uint32(255), pa.uint32())


def _styles(archetype: str, ok: np.ndarray, colors: np.ndarray | None, radii: np.ndarray | None) -> tuple[dict, dict]:
    """(static, temporal) style components of the rows ``ok``: a colour or radius that is
    the same on every row is logged once, static, instead of as a column; None: none (the
    views' default)."""
    import pyarrow as pa

    static: dict[str, Any] = {}
    temporal: dict[str, Any] = {}
    if colors is not None:
        c = np.asarray(colors)[ok]
        if np.all(c == c[:1]):
            static["colors"] = _pa_colors(c[:1])
        else:
            temporal["colors"] = _pa_colors(c)
    if radii is not None:
        r = np.asarray(radii, np.float32)[ok]
        if np.all(r == r[:1]):
            static["radii"] = pa.array(r[:1], pa.float32())
        else:
            temporal["radii"] = pa.array(r, pa.float32())
    return static, temporal


def _send_strips(rec: _Sink, path: str, times, counts: np.ndarray, points: np.ndarray,
                 colors: np.ndarray | None, radii: np.ndarray | None) -> None:
    """One strip per frame (``counts[f]`` points of ``points``); frames with fewer than two
    finite points get none. Arrow arrays are built directly (no per-frame Python objects);
    a colour or radius constant over the frames is logged once, static."""
    import pyarrow as pa

    counts = np.asarray(counts, np.int64)
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    frame = np.repeat(np.arange(counts.shape[0]), counts)
    bad = np.bincount(frame[~np.all(np.isfinite(pts), axis=1)], minlength=counts.shape[0])
    ok = (counts >= 2) & (bad == 0)
    if not ok.any():
        return
    sel = ok[frame]
    offsets = np.concatenate([[0], np.cumsum(counts[ok])]).astype(np.int32)
    dtype = _schema("LineStrips3D")["strips"][1]
    values = pa.FixedSizeListArray.from_arrays(pa.array(pts[sel].reshape(-1), pa.float32()), type=dtype.value_type)
    strips = pa.ListArray.from_arrays(pa.array(offsets), values, type=dtype)
    static, temporal = _styles("LineStrips3D", ok, colors, radii)
    if static:
        rec.log_static(path, "LineStrips3D", **static)
    rec.columns(path, "LineStrips3D", ok.astype(np.int32), strips=strips, **temporal)


def _pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colours as packed RGBA uint32 (alpha 255)."""
    c = np.asarray(rgb, np.uint32)
    return (c[..., 0] << 24) | (c[..., 1] << 16) | (c[..., 2] << 8) | np.uint32(255)


def _send_strip_set(rec: _Sink, names: Sequence[str], paths: Sequence[tuple[np.ndarray, np.ndarray]],
                    colors: np.ndarray | None, radii: np.ndarray | None) -> None:
    """The strips of many entities at once: entity i has ``paths[i]`` = (counts (n,), points),
    colours ``colors[i]`` (n, 3) uint8 and radii ``radii[i]`` (n,) m (None: the views'
    defaults). Points, colours and radii of all entities become one Arrow array each; an
    entity whose every frame has a finite strip gets zero-copy slices of them (others go
    through :func:`_send_strips`); a style constant over the frames is logged once, static."""
    import pyarrow as pa

    if not names:
        return
    dtype = _schema("LineStrips3D")["strips"][1]
    counts = np.stack([np.asarray(c, np.int64) for c, _ in paths])  # (L, n)
    L, n = counts.shape
    pts = np.concatenate([np.asarray(p, np.float32).reshape(-1, 3) for _, p in paths])
    seg = np.repeat(np.arange(L * n), counts.reshape(-1))
    bad = np.bincount(seg[~np.isfinite(pts).all(axis=1)], minlength=L * n).reshape(L, n)
    ok = (counts >= 2) & (bad == 0)
    start = np.concatenate([[0], np.cumsum(counts.sum(axis=1))])
    values = pa.FixedSizeListArray.from_arrays(pa.array(pts.reshape(-1)), type=dtype.value_type)
    packed = all_colors = rad = all_radii = None
    if colors is not None:
        packed = np.ascontiguousarray(_pack_rgb(colors).reshape(L, n))
        all_colors = pa.array(packed.reshape(-1), pa.uint32())
    if radii is not None:
        rad = np.ascontiguousarray(np.broadcast_to(np.asarray(radii, np.float32), (L, n)))
        all_radii = pa.array(rad.reshape(-1), pa.float32())
    for i, name in enumerate(names):
        if not ok[i].all():
            if ok[i].any():
                _send_strips(rec, name, None, counts[i], pts[start[i] : start[i + 1]],
                             None if colors is None else np.asarray(colors[i]), None if rad is None else rad[i])
            continue
        offsets = np.zeros(n + 1, np.int32)  # a new array each time: pa.array keeps a view of it
        np.cumsum(counts[i], out=offsets[1:])
        strips = pa.ListArray.from_arrays(pa.array(offsets), values.slice(int(start[i]), int(start[i + 1] - start[i])),
                                          type=dtype)
        static: dict[str, Any] = {}
        temporal: dict[str, Any] = {}
        for comp, arr, full in (("colors", packed, all_colors), ("radii", rad, all_radii)):
            if arr is None:
                continue
            if np.all(arr[i] == arr[i, 0]):
                static[comp] = full.slice(i * n, 1)
            else:
                temporal[comp] = full.slice(i * n, n)
        if static:
            rec.log_static(name, "LineStrips3D", **static)
        rec.columns(name, "LineStrips3D", None, strips=strips, **temporal)


def _send_segments(rec: _Sink, path: str, a: np.ndarray, b: np.ndarray, colors: np.ndarray) -> None:
    """One two-point strip a[f] -> b[f] per frame where both ends are finite."""
    import pyarrow as pa

    ok = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    k = int(ok.sum())
    if k == 0:
        return
    pts = np.empty((k, 2, 3), np.float32)
    pts[:, 0] = a[ok]
    pts[:, 1] = b[ok]
    dtype = _schema("LineStrips3D")["strips"][1]
    values = pa.FixedSizeListArray.from_arrays(pa.array(pts.reshape(-1)), type=dtype.value_type)
    strips = pa.ListArray.from_arrays(pa.array(np.arange(0, 2 * k + 1, 2, dtype=np.int32)), values, type=dtype)
    static, temporal = _styles("LineStrips3D", ok, colors, None)
    if static:
        rec.log_static(path, "LineStrips3D", **static)
    rec.columns(path, "LineStrips3D", ok.astype(np.int32), strips=strips, **temporal)


def _send_arrows(rec: _Sink, path: str, times, origin: np.ndarray, force: np.ndarray, color) -> None:
    ok = np.all(np.isfinite(origin), axis=1) & np.all(np.isfinite(force), axis=1)
    if not ok.any():
        return
    rec.log_static(path, "Arrows3D", colors=_rgb_u32(color), radii=np.array([0.004], np.float32))
    rec.columns(path, "Arrows3D", ok.astype(np.int32), origins=origin[ok], vectors=force[ok] * ARROW_M_PER_N)


# ----------------------------------------------------------------------------- blueprint


def blueprint(knee_contents: Sequence[str] = (), plot_groups: Sequence[str] = (),
              mesh_rgba: Sequence[int] | None = None) -> Any:
    """The default layout: the 3D scene beside the time series, and a knee close-up below the
    scene when ``knee_contents`` (entity expressions) is not empty. Both 3D views default
    points and strips to DEFAULT_POINT_* / DEFAULT_STRIP_* (entities without a style of
    their own), and meshes to the colour ``mesh_rgba`` (0-255) when given."""
    import rerun as rr
    import rerun.blueprint as rrb

    defaults = [rr.Points3D.from_fields(colors=[DEFAULT_POINT_RGB], radii=[DEFAULT_POINT_RADIUS_M]),
                rr.LineStrips3D.from_fields(colors=[DEFAULT_STRIP_RGB], radii=[DEFAULT_STRIP_RADIUS_M])]
    if mesh_rgba is not None:
        defaults.append(rr.Mesh3D.from_fields(albedo_factor=[tuple(int(x) for x in mesh_rgba)]))
    scene = rrb.Spatial3DView(origin="/world", name="scene", defaults=defaults)
    left: Any = scene
    if knee_contents:
        knee = rrb.Spatial3DView(origin="/world", contents=list(knee_contents), name="knee", defaults=defaults)
        left = rrb.Vertical(scene, knee, row_shares=[2, 1])
    groups = list(plot_groups) or ["joint_angles"]
    plots = [rrb.TimeSeriesView(origin=f"/plots/{g}", name=g) for g in groups]
    right = plots[0] if len(plots) == 1 else rrb.Vertical(*plots)
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]), collapse_panels=False)


# ----------------------------------------------------------------------------- record


def _mesh_geoms(package, contact_geoms: bool) -> list[tuple[int, str]]:
    """(geom id, body name) of the mesh geoms to draw: the package's visual meshes (or, when it
    lists none, every mesh geom in group 1), plus contact mesh geoms when asked."""
    import mujoco

    model = package.model
    out: list[tuple[int, str]] = []
    listed = package.meta.get("visual_meshes") if package.meta else None
    if listed:
        for v in listed:
            g = _name2id(model, mujoco.mjtObj.mjOBJ_GEOM, v["geom"])
            if g >= 0:
                out.append((g, v.get("body") or model.body(int(model.geom_bodyid[g])).name))
    else:
        for g in range(model.ngeom):
            if int(model.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_MESH) and model.geom_group[g] == 1:
                out.append((g, model.body(int(model.geom_bodyid[g])).name))
    if contact_geoms:
        seen = {g for g, _ in out}
        for g in range(model.ngeom):
            if g in seen or int(model.geom_type[g]) != int(mujoco.mjtGeom.mjGEOM_MESH):
                continue
            if model.geom_contype[g] or model.geom_conaffinity[g]:
                out.append((g, model.body(int(model.geom_bodyid[g])).name))
    return out


def _mesh_colour(package, contact_geoms: bool) -> tuple[int, ...] | None:
    """The most common RGBA (0-255) of the drawn mesh geoms (the views' default mesh colour)."""
    from collections import Counter

    model = package.model
    c = Counter(tuple(int(x) for x in (np.asarray(model.geom_rgba[g]) * 255).round())
                for g, _ in _mesh_geoms(package, contact_geoms))
    return c.most_common(1)[0][0] if c else None


def _log_meshes(rec: _Sink, package, contact_geoms: bool, default_rgba: Sequence[int] | None = None) -> None:
    """Each mesh geom once, static: vertices in the body frame (geom pose baked in, float32)
    and MuJoCo's faces (no copy); its colour only when it differs from ``default_rgba``."""
    import mujoco

    model = package.model
    for g, body in _mesh_geoms(package, contact_geoms):
        rgba = np.asarray(model.geom_rgba[g], float)
        if rgba[3] <= 0.0:
            continue  # hidden in the source model
        m = int(model.geom_dataid[g])
        va, vn = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
        fa, fn = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, model.geom_quat[g])
        v = model.mesh_vert[va : va + vn] @ R.reshape(3, 3).T.astype(np.float32)
        v += model.geom_pos[g].astype(np.float32)
        c = (rgba * 255).round().astype(np.uint32)
        extra = {}
        if default_rgba is None or tuple(int(x) for x in c) != tuple(default_rgba):
            extra["albedo_factor"] = np.array([(c[0] << 24) | (c[1] << 16) | (c[2] << 8) | c[3]], np.uint32)
        rec.log_static(
            entity("world", "bodies", body, model.geom(g).name), "Mesh3D",
            vertex_positions=v,
            triangle_indices=model.mesh_face[fa : fa + fn].view(np.uint32),
            **extra,
        )


def record(
    package,
    frames: RecordFrames,
    path: str | Path,
    *,
    measured: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
    application_id: str = "readysim-mj",
    contact_geoms: bool = False,
) -> Path:
    """Write a rerun recording (.rrd) of ``frames`` on ``package`` to ``path``.

    ``measured`` maps a contact pair name to (time (k,) s, force (k,) BW), drawn beside the
    model's contact force. Returns the path written.

    Atomic: the recording is written to a hidden temporary file beside ``path``
    (``.<stem>.<random><suffix>``) and renamed over ``path`` only once complete, so a failure
    leaves an earlier recording as it was and no temporary file behind.
    """
    import os

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ReadySimError(f"cannot write the recording ({e.strerror})", path) from None
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}{path.suffix}")
    gc_was_on = gc.isenabled()
    gc.disable()  # thousands of small Arrow objects: the cyclic collector's passes cost more than the work
    try:
        _record(package, frames, tmp, measured=measured, application_id=application_id,
                contact_geoms=contact_geoms, shown=path)
        os.replace(tmp, path)
    except OSError as e:
        raise ReadySimError(f"cannot write the recording ({e.strerror or e})", path) from None
    finally:
        if gc_was_on:
            gc.enable()
        tmp.unlink(missing_ok=True)
    return path


def _record(package, frames: RecordFrames, path: str | Path, *, measured, application_id: str,
            contact_geoms: bool, shown: Path | None = None) -> Path:
    """Write the recording to ``path`` (``shown``: the path error messages name)."""
    import mujoco
    import rerun as rr

    model = package.model
    meta = package.meta or {}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    times = np.asarray(frames.time, float)
    n = frames.n_frames
    qpos = _qpos(package, frames)

    # what is drawn: muscles and ligaments from the package (else the tendons themselves)
    muscle_tendons: dict[str, int] = {}
    lig_tendons: dict[str, int] = {}
    for mu in meta.get("muscles", []):
        t = _name2id(model, mujoco.mjtObj.mjOBJ_TENDON, mu.get("tendon", mu["name"]))
        if t >= 0:
            muscle_tendons[mu["name"]] = t
    lig_meta = {}
    for li in meta.get("ligaments", []):
        tnames = li.get("tendons") or [li["name"]]
        t = _name2id(model, mujoco.mjtObj.mjOBJ_TENDON, tnames[0])
        if t >= 0:
            lig_tendons[li["name"]] = t
            lig_meta[li["name"]] = li
    if not meta.get("muscles") and not meta.get("ligaments"):
        for t in range(model.ntendon):
            muscle_tendons[model.tendon(t).name or f"tendon{t}"] = t
    drawn = list(muscle_tendons.values()) + list(lig_tendons.values())
    kin = compute_kinematics(model, qpos, drawn)
    path_of = dict(zip(drawn, kin.paths, strict=True))

    plot_groups = ["joint_angles"]
    knee_bodies = [
        model.body(b).name for b in range(1, model.nbody) if model.body(b).name.startswith(KNEE_BODY_PREFIXES)
    ]
    knee_contents = [entity("world", "bodies", b) + "/**" for b in knee_bodies]
    if knee_contents:
        knee_contents += ["/world/ligaments/**", "/world/contact/**"]

    rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4())
    for g, present in (
        ("muscle_forces", frames.muscle_forces is not None),
        ("ligament_forces", frames.ligament_forces is not None),
        ("contact_bw", bool(frames.contacts)),
        ("marker_rmse_mm", frames.marker_xyz is not None),
        ("reserves", frames.reserve_values is not None),
    ):
        if present:
            plot_groups.append(g)
    try:
        mesh_rgba = _mesh_colour(package, contact_geoms)
        rec.save(path, default_blueprint=blueprint(knee_contents, plot_groups, mesh_rgba))
    except Exception as e:  # rerun raises its own errors for unwritable paths
        raise ReadySimError(f"cannot write the recording: {e}", shown or path) from None
    stream = rec
    stream.log("/world", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
    rec = _Sink(stream, times)

    # bodies: meshes once, poses as one column per body
    _log_meshes(rec, package, contact_geoms, mesh_rgba)
    for b in range(1, model.nbody):
        rec.columns(entity("world", "bodies", model.body(b).name), "Transform3D", None,
                    translation=kin.xpos[:, b], quaternion=kin.xquat[:, b][:, [1, 2, 3, 0]])

    # markers
    model_markers: dict[str, np.ndarray] = {}
    for mk in meta.get("markers", []):
        s = _name2id(model, mujoco.mjtObj.mjOBJ_SITE, mk.get("site", mk["name"]))
        if s >= 0:
            model_markers[mk["name"]] = kin.site_xpos[:, s]
    for name, xyz in model_markers.items():
        _send_points(rec, entity("world", "markers", "model", name), times, xyz)  # view defaults
    if frames.marker_xyz is not None:
        exp = np.asarray(frames.marker_xyz, float)
        nan3 = np.full((n, 3), np.nan)
        mod = np.stack([model_markers.get(name, nan3) for name in frames.markers], axis=1)  # (n, m, 3)
        err = np.linalg.norm(exp - mod, axis=2)  # NaN where either is missing
        colors = _lerp_rgb(GREEN, RED, err * 1000.0 / ERROR_RED_MM)
        for j, name in enumerate(frames.markers):
            _send_points(rec, entity("world", "markers", "experimental", name), times, exp[:, j], (250, 60, 200))
            if name in model_markers:
                _send_segments(rec, entity("world", "markers", "error", name), exp[:, j], mod[:, j], colors[:, j])
        ok = np.isfinite(err)
        cnt = ok.sum(axis=1)
        sq = np.where(ok, err, 0.0) ** 2
        with np.errstate(invalid="ignore", divide="ignore"):
            rmse = np.where(cnt > 0, np.sqrt(sq.sum(axis=1) / np.maximum(cnt, 1)) * 1000.0, np.nan)
        _send_scalars(rec, "/plots/marker_rmse_mm", times, rmse)

    # muscles
    act = {m: j for j, m in enumerate(frames.muscles)}
    fmax_all = 1.0
    if frames.muscle_forces is not None and np.isfinite(frames.muscle_forces).any():
        fmax_all = max(float(np.nanmax(np.abs(frames.muscle_forces))), 1e-9)
    mus = list(muscle_tendons)
    cols = [act.get(name) for name in mus]
    a_all = np.full((n, len(mus)), np.nan)
    f_all = np.full((n, len(mus)), np.nan)
    for k, j in enumerate(cols):
        if j is not None and frames.activations is not None:
            a_all[:, k] = np.asarray(frames.activations)[:, j]
        if j is not None and frames.muscle_forces is not None:
            f_all[:, k] = np.asarray(frames.muscle_forces)[:, j]
    colors = None  # no activations: the views' default strip colour
    if frames.activations is not None:
        colors = _lerp_rgb(BLUE, RED, a_all).transpose(1, 0, 2)  # (M, n, 3)
        colors[np.isnan(a_all).T] = MUSCLE_RGB
    radii = None  # no forces: the views' default strip radius
    if frames.muscle_forces is not None:
        radii = np.where(np.isnan(f_all), DEFAULT_STRIP_RADIUS_M,
                         0.003 + 0.009 * np.abs(np.nan_to_num(f_all)) / fmax_all).T
    _send_strip_set(rec, [entity("world", "muscles", name) for name in mus],
                    [path_of[muscle_tendons[name]] for name in mus], colors, radii)
    if frames.muscle_forces is not None:
        for j, name in enumerate(frames.muscles):
            _send_scalars(rec, entity("plots", "muscle_forces", name), times, np.asarray(frames.muscle_forces)[:, j])

    # ligaments
    lig_index = {m: j for j, m in enumerate(frames.ligaments)}
    lf = None if frames.ligament_forces is None else np.asarray(frames.ligament_forces, float)
    lmax = max(float(np.nanmax(np.abs(lf))), 1e-9) if lf is not None and np.isfinite(lf).any() else 1.0
    ligs = list(lig_tendons)
    level = np.zeros((n, len(ligs)))
    slack = np.ones((n, len(ligs)), bool)
    for k, name in enumerate(ligs):
        j = lig_index.get(name)
        if lf is not None and j is not None:
            force = lf[:, j]
            slack[:, k] = ~(force > 1e-6)
            level[:, k] = force / lmax
        else:
            l0 = float(lig_meta[name].get("slack_length") or 0.0)
            strain = kin.ten_length[:, lig_tendons[name]] / l0 - 1.0 if l0 > 0 else np.zeros(n)
            slack[:, k] = ~(strain > 0)
            level[:, k] = strain / 0.1
    colors = _lerp_rgb(YELLOW, RED, level)
    colors[slack] = GREY
    _send_strip_set(rec, [entity("world", "ligaments", name) for name in ligs],
                    [path_of[lig_tendons[name]] for name in ligs], colors.transpose(1, 0, 2), None)
    if lf is not None:
        for j, name in enumerate(frames.ligaments):
            _send_scalars(rec, entity("plots", "ligament_forces", name), times, lf[:, j])

    # contact
    bw = _bw(model)
    for c in frames.contacts:
        force = np.asarray(c.force, float)
        cop = np.asarray(c.cop, float)
        if c.points is not None:
            pts = [np.asarray(p, float).reshape(-1, 3) for p in c.points]
            lengths = np.array([p.shape[0] for p in pts], np.int32)
            allp = np.concatenate(pts) if lengths.sum() else np.zeros((0, 3))
            p_path = entity("world", "contact", c.name, "points")
            rec.log_static(p_path, "Points3D", colors=_rgb_u32((255, 150, 0)), radii=np.array([0.0015], np.float32))
            rec.columns(p_path, "Points3D", lengths, positions=allp)
        _send_arrows(rec, entity("world", "contact", c.name, "force"), times, cop, force, (255, 120, 0))
        _send_points(rec, entity("world", "contact", c.name, "cop"), times, cop, (255, 60, 0), 0.004)
        _send_scalars(rec, entity("plots", "contact_bw", c.name, "model"), times, np.linalg.norm(force, axis=1) / bw)
    for name, (mt, mv) in (measured or {}).items():
        mt = np.asarray(mt, float)
        mv = np.asarray(mv, float)
        if mt.shape != mv.shape or mt.ndim != 1:
            raise ReadySimError(f"measured[{name!r}] needs (k,) time and (k,) values, got {mt.shape} and {mv.shape}")
        _send_scalars(rec, entity("plots", "contact_bw", name, "measured"), mt, mv)

    # ground reaction forces
    for g in frames.grf:
        _send_arrows(rec, entity("world", "grf", g.name), times, np.asarray(g.cop, float),
                     np.asarray(g.force, float), (40, 200, 255))

    # joint angles (deg / mm), reserves
    names, values, rot = _coordinate_series(package, frames, qpos)
    for j, name in enumerate(names):
        _send_scalars(rec, entity("plots", "joint_angles", name), times,
                      values[:, j] * (np.rad2deg(1.0) if rot[j] else 1000.0))
    if frames.reserve_values is not None:
        for j, name in enumerate(frames.reserves):
            _send_scalars(rec, entity("plots", "reserves", name), times, np.asarray(frames.reserve_values)[:, j])

    rec.flush_pending()
    stream.flush()
    stream.disconnect()
    return path


def _coordinate_series(package, frames: RecordFrames, qpos: np.ndarray) -> tuple[list[str], np.ndarray, list[bool]]:
    """Names, values (n, k) and rotational flags of the coordinates to plot."""
    import mujoco

    meta = package.meta or {}
    coords = meta.get("coordinates") or []
    if coords:
        rot_of = {c["name"]: c.get("motion_type", "rotational") != "translational" for c in coords}
        if frames.q is not None:
            names = list(frames.coordinates)
            return names, np.asarray(frames.q, float), [rot_of.get(c, True) for c in names]
        cmap = package.coordinate_map()
        names = list(cmap.coordinates)
        return names, cmap.coords_from_qpos(qpos), [rot_of.get(c, True) for c in names]
    model = package.model
    names, cols, rot = [], [], []
    for j in range(model.njnt):
        jt = int(model.jnt_type[j])
        if jt in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            names.append(model.joint(j).name or f"joint{j}")
            cols.append(qpos[:, model.jnt_qposadr[j]])
            rot.append(jt == int(mujoco.mjtJoint.mjJNT_HINGE))
    return names, (np.stack(cols, axis=1) if cols else np.zeros((qpos.shape[0], 0))), rot
