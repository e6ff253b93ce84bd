"""Elastic-foundation articular contact: the reference ("FE truth") for the knee's soft contact.

The law is Smith et al. 2018's (OpenSim-JAM ``Smith2018ArticularContactForce``), built on
Bei & Fregly 2004. Each triangle of the *casting* mesh casts a ray from its centre along
its inward normal ``-n``; the distance to the first hit on the *target* mesh, when in
``(min_proximity, max_proximity)``, is the local overlap depth ``d`` (penetration of the
two undeformed surfaces). The pressure follows from ``d``, the elastic-layer thickness
``h``, and ``K = E (1 - nu) / ((1 + nu)(1 - 2 nu))``:

- linear: ``p = K d / h``;
- nonlinear: ``p = -K ln(1 - d / h)``.

Two deformable layers (cartilage on cartilage), as the JAM documentation and
Zevenbergen et al. 2018 (PLoS One 13:e0205842) describe them:

- ``lumped=True`` (``use_lumped_contact_model``): one layer of thickness ``h_c + h_t``
  with the mean ``E`` and ``nu`` of the two meshes;
- ``lumped=False`` (lenhart2015's setting): each layer has its own law; the overlap splits
  as ``d = d_c + d_t`` with equal pressure ``p_c(d_c) = p_t(d_t)`` (equal and opposite
  forces on triangles of equal area). Linear: closed form. Nonlinear: solved by bisection
  on ``d_c``; with equal ``E, nu`` on both sides it reduces to the lumped law with
  ``h = h_c + h_t`` (``d_c / h_c = d_t / h_t``).

The force on each casting triangle is ``-n A p`` (the target gets the opposite). The
thickness of a mesh is uniform (``thickness``) or, with a back (bone) mesh, per triangle:
the distance from the triangle centre along ``-n`` to the back mesh, clipped to
``[min_thickness, max_thickness]``; a ray that misses the back mesh gets
``min_thickness``. (OpenSim-JAM's Smith2018ContactMesh also sets thicknesses *above*
``max_thickness`` to ``min_thickness``, which reads like a slip; ``above_max="min"``
reproduces it, the default clips.) ``d / h`` is capped at ``DH_MAX`` so the logarithm
stays finite for overlaps deeper than the layer (JAM leaves that case undefined).

Ray casting is exact Moller-Trumbore against the ``k`` target triangles nearest to the
ray's current hit estimate (refined by ray-plane steps), vectorised over all rays.
A repeated caller (the knee solver) passes a :class:`RayCache` with ``side_limit``: the
candidates (the 16 target centres nearest each ray's origin, and the nearest for the side
test) are then reused from the last call while the origin has moved less than half the
distance gap to the next centre (so they are the same), and a ray that misses them and
whose ray-plane step leaves its estimate at the origin is known to miss (``raycast`` would
test the same candidates again): the same result with few KD-tree queries.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import FormatError, ModelError

DH_MAX = 0.95  # cap on d/h in the nonlinear law (p = K ln 20 ~ 3 K at the cap)
FORMULATIONS = ("linear", "nonlinear")


@dataclass(frozen=True)
class EFMesh:
    """A contact surface with its elastic-layer properties, in its own frame (m, Pa).

    centres/normals/areas: per triangle; normals point out of the articular side.
    thickness: (m,) layer thickness per triangle (m). component: (m,) label of the
    vertex-connected sheet each triangle belongs to (e.g. medial/lateral plateau).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    centres: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    thickness: np.ndarray
    elastic_modulus: float
    poissons_ratio: float
    component: np.ndarray


@dataclass(frozen=True)
class EFResult:
    """Elastic-foundation contact of a casting mesh on a target, in the casting mesh's frame.

    depth, pressure: (m,) per casting triangle (m, Pa); 0 where not in contact.
    target_tri: (m,) the hit target triangle, -1 where none.
    tri_force: (m, 3) force on each casting triangle (N). force, moment: totals on the
    casting mesh (N; N m about the frame origin). area: contact area (m^2).
    cop: centre of pressure (m; NaN without contact). comp_force: (ncomp, 3) force per
    casting component; comp_cop: (ncomp, 3); comp_area: (ncomp,).
    """

    depth: np.ndarray
    pressure: np.ndarray
    target_tri: np.ndarray
    tri_force: np.ndarray
    force: np.ndarray
    moment: np.ndarray
    area: float
    cop: np.ndarray
    comp_force: np.ndarray
    comp_cop: np.ndarray
    comp_area: np.ndarray


# ------------------------------------------------------------------ geometry


def _tri_geometry(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tri = v[f]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    a2 = np.linalg.norm(cr, axis=1)
    return tri.mean(axis=1), cr / np.maximum(a2, 1e-300)[:, None], 0.5 * a2


def _components(f: np.ndarray, nv: int) -> np.ndarray:
    from readysim_mj.mjcf.contact import face_components

    return face_components(f, nv)


@dataclass(frozen=True)
class TriangleIndex:
    """A target mesh prepared for ray casting: KD-tree of centres and per-triangle edges."""

    tree: Any
    centres: np.ndarray
    normals: np.ndarray
    p0: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    coarse: Any  # KD-tree of every COARSE-th centre (cheap prefilter)


COARSE = 8


def triangle_index(vertices: Any, faces: Any) -> TriangleIndex:
    """Prepare a mesh for :func:`raycast` (build once, reuse across poses)."""
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    c, n, _ = _tri_geometry(v, f)
    p0 = v[f[:, 0]]
    return TriangleIndex(cKDTree(c), c, n, p0, v[f[:, 1]] - p0, v[f[:, 2]] - p0,
                         cKDTree(c[::COARSE]))


def raycast(
    origins: np.ndarray,
    directions: np.ndarray,
    index: TriangleIndex,
    t_min: float = 0.0,
    t_max: float = np.inf,
    k: int = 16,
    iterations: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Distance along each unit ray to the nearest hit on a triangle mesh, in (t_min, t_max).

    Returns (t (n,), triangle index (n,)); t = NaN and index -1 where no hit was found.
    Candidates are the k triangles whose centres are nearest the ray's current hit
    estimate; the estimate starts at the origin and moves to the ray's intersection with
    the plane of the nearest candidate, ``iterations`` times (Moller-Trumbore tests).
    """
    o = np.asarray(origins, float).reshape(-1, 3)
    dvec = np.asarray(directions, float).reshape(-1, 3)
    n = len(o)
    best_t = np.full(n, np.nan)
    best_i = np.full(n, -1, np.int64)
    if n == 0:
        return best_t, best_i
    k = int(min(k, len(index.centres)))
    q = o.copy()
    pending = np.arange(n)
    for _ in range(iterations):
        if len(pending) == 0:
            break
        _, idx = index.tree.query(q[pending], k=k)
        idx = idx.reshape(len(pending), k)
        tt = _mt_block(o[pending], dvec[pending], idx, index, t_min, t_max)
        j = np.argmin(tt, axis=1)
        r = np.arange(len(pending))
        found = np.isfinite(tt[r, j])
        sel = pending[found]
        best_t[sel] = tt[r, j][found]
        best_i[sel] = idx[r, j][found]
        # the rest: move the estimate to the ray's hit on the nearest candidate's plane
        rest = ~found
        pr = pending[rest]
        tp = _plane_step(o[pr], dvec[pr], idx[rest, 0], index, t_min, t_max)
        q[pr] = o[pr] + tp[:, None] * dvec[pr]
        pending = pr
    return best_t, best_i


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross over the last axis (length 3), the same arithmetic without its overhead."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    return out


def _mt_block(o: np.ndarray, dvec: np.ndarray, idx: np.ndarray, index: TriangleIndex,
              t_min: float, t_max: float) -> np.ndarray:
    """Moller-Trumbore distance of ray i (o[i], dvec[i]) to each triangle idx[i, :]: (n, k),
    +inf where the ray misses the triangle or the distance is outside (t_min, t_max)."""
    p0, e1, e2 = index.p0[idx], index.e1[idx], index.e2[idx]
    dd = dvec[:, None, :]
    h = _cross(dd, e2)
    a = np.einsum("ijk,ijk->ij", e1, h)
    ok = np.abs(a) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, a, 1.0), 0.0)
    s = o[:, None, :] - p0
    u = inv * np.einsum("ijk,ijk->ij", s, h)
    qq = _cross(s, e1)
    w = inv * np.einsum("ijk,ijk->ij", dd, qq)
    t = inv * np.einsum("ijk,ijk->ij", e2, qq)
    tol = 1e-9
    hit = ok & (u >= -tol) & (w >= -tol) & (u + w <= 1 + tol) & (t > t_min) & (t < t_max)
    return np.where(hit, t, np.inf)


def _plane_step(o: np.ndarray, dvec: np.ndarray, i0: np.ndarray, index: TriangleIndex,
                t_min: float, t_max: float) -> np.ndarray:
    """Distance along each ray to the plane of triangle i0[i] (0 where nearly parallel),
    clipped to [max(t_min, -1), min(t_max, 1)]: :func:`raycast`'s next hit estimate."""
    nn = index.normals[i0]
    den = np.einsum("ij,ij->i", nn, dvec)
    num = np.einsum("ij,ij->i", nn, index.centres[i0] - o)
    big = np.abs(den) > 1e-9
    tp = np.where(big, num / np.where(big, den, 1.0), 0.0)
    return np.clip(tp, max(t_min, -1.0), min(t_max, 1.0))


def variable_thickness(
    centres: np.ndarray,
    normals: np.ndarray,
    back_vertices: np.ndarray,
    back_faces: np.ndarray,
    min_thickness: float,
    max_thickness: float,
    above_max: str = "clip",
) -> np.ndarray:
    """Per-triangle thickness: distance from each centre along -normal to the back mesh.

    Clipped to [min_thickness, max_thickness]; a miss gives min_thickness; with
    above_max="min", thicknesses above max_thickness become min_thickness (OpenSim-JAM).
    """
    if not 0 < min_thickness <= max_thickness:
        raise ModelError(
            f"variable thickness: need 0 < min_thickness <= max_thickness, found "
            f"{min_thickness}, {max_thickness}"
        )
    if above_max not in ("clip", "min"):
        raise ModelError(f"variable thickness: above_max must be 'clip' or 'min', found {above_max!r}")
    index = triangle_index(back_vertices, back_faces)
    t, _ = raycast(centres, -normals, index, 0.0, np.inf, k=24, iterations=4)
    out = np.where(np.isfinite(t), t, min_thickness)
    if above_max == "min":
        out = np.where(out > max_thickness, min_thickness, out)
    return np.clip(out, min_thickness, max_thickness)


def make_ef_mesh(
    vertices: Any,
    faces: Any,
    name: str = "mesh",
    *,
    thickness: float = 0.005,
    elastic_modulus: float = 1e6,
    poissons_ratio: float = 0.45,
    back: tuple[Any, Any] | None = None,
    min_thickness: float = 0.001,
    max_thickness: float = 0.01,
    above_max: str = "clip",
) -> EFMesh:
    """An EFMesh from arrays; ``back`` = (vertices, faces) of the back mesh for variable thickness."""
    try:
        v = np.asarray(vertices, float)
        f = np.asarray(faces, np.int64)
    except (TypeError, ValueError) as exc:
        raise FormatError(f"contact mesh {name!r}: vertices/faces are not numeric ({exc})") from None
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise FormatError(
            f"contact mesh {name!r}: found vertices {v.shape} and faces {f.shape}, expected (n,3), (m>=1,3)"
        )
    if f.min() < 0 or f.max() >= len(v):
        raise FormatError(f"contact mesh {name!r}: face index out of range [0, {len(v) - 1}]")
    if not np.all(np.isfinite(v)):
        raise FormatError(f"contact mesh {name!r}: vertices contain NaN or infinity")
    if not (elastic_modulus > 0 and -1.0 < poissons_ratio < 0.5):
        raise ModelError(
            f"contact mesh {name!r}: need E > 0 and -1 < nu < 0.5, found {elastic_modulus}, {poissons_ratio}"
        )
    c, n, a = _tri_geometry(v, f)
    if back is not None:
        bv = np.asarray(back[0], float)
        bf = np.asarray(back[1], np.int64)
        h = variable_thickness(c, n, bv, bf, min_thickness, max_thickness, above_max)
    else:
        if not thickness > 0:
            raise ModelError(f"contact mesh {name!r}: thickness must be > 0, found {thickness}")
        h = np.full(len(f), float(thickness))
    return EFMesh(name, v, f, c, n, a, h, float(elastic_modulus), float(poissons_ratio),
                  _components(f, len(v)))


def load_ef_mesh(mesh_meta: dict[str, Any], above_max: str = "clip") -> EFMesh:
    """An EFMesh from one ``meta['contact']['meshes']`` entry, in the *body* frame.

    The mesh file is scaled by ``scale_factors`` and placed by ``pose_in_body``.
    """
    from readysim_mj.io.mesh import read_mesh

    try:
        name = str(mesh_meta["name"])
        data = read_mesh(mesh_meta["mesh_file"])
        scale = np.asarray(mesh_meta.get("scale_factors", (1, 1, 1)), float)
        pose = mesh_meta.get("pose_in_body", {"R": np.eye(3).tolist(), "t": [0, 0, 0]})
        r, t = np.asarray(pose["R"], float), np.asarray(pose["t"], float)
        back = None
        if mesh_meta.get("use_variable_thickness") and mesh_meta.get("mesh_back_file"):
            b = read_mesh(mesh_meta["mesh_back_file"])
            back = ((b.vertices * scale) @ r.T + t, b.faces)

        def num(key: str, default: float) -> float:
            # absent or null (the model did not set it): the Smith2018ContactMesh default
            v = mesh_meta.get(key)
            return float(default if v is None else v)

        return make_ef_mesh(
            (data.vertices * scale) @ r.T + t,
            data.faces,
            name,
            thickness=num("thickness", 0.005),
            elastic_modulus=num("elastic_modulus", 1e6),
            poissons_ratio=num("poissons_ratio", 0.45),
            back=back,
            min_thickness=num("min_thickness", 0.001),
            max_thickness=num("max_thickness", 0.01),
            above_max=above_max,
        )
    except KeyError as exc:
        raise FormatError(f"contact mesh metadata lacks {exc}", element=str(mesh_meta.get("name"))) from None
    except (TypeError, ValueError) as exc:
        raise FormatError(f"contact mesh metadata has a non-numeric property ({exc})",
                          element=str(mesh_meta.get("name"))) from None


# ------------------------------------------------------------------ pressure law


def layer_modulus(elastic_modulus: Any, poissons_ratio: Any) -> np.ndarray:
    """K = E (1 - nu) / ((1 + nu)(1 - 2 nu)), the elastic foundation's aggregate modulus (Pa)."""
    e = np.asarray(elastic_modulus, float)
    nu = np.asarray(poissons_ratio, float)
    return e * (1 - nu) / ((1 + nu) * (1 - 2 * nu))


def pressure_law(depth: Any, thickness: Any, modulus: Any, formulation: str = "nonlinear") -> np.ndarray:
    """Pressure (Pa) of one layer: K d / h (linear) or -K ln(1 - d/h) (nonlinear, d/h <= DH_MAX)."""
    d = np.maximum(np.asarray(depth, float), 0.0)
    x = d / np.asarray(thickness, float)
    if formulation == "linear":
        return np.asarray(modulus, float) * x
    if formulation == "nonlinear":
        return -np.asarray(modulus, float) * np.log1p(-np.minimum(x, DH_MAX))
    raise ModelError(f"elastic foundation formulation {formulation!r}, expected one of {FORMULATIONS}")


def two_layer_pressure(
    depth: np.ndarray,
    h_c: np.ndarray,
    h_t: np.ndarray,
    k_c: np.ndarray,
    k_t: np.ndarray,
    formulation: str = "nonlinear",
    lumped: bool = False,
    e_mean: float | None = None,
    nu_mean: float | None = None,
) -> np.ndarray:
    """Pressure of two elastic layers in series at total overlap ``depth`` (see module doc)."""
    d = np.maximum(np.asarray(depth, float), 0.0)
    kc0, kt0 = np.asarray(k_c, float), np.asarray(k_t, float)
    # equal moduli (the usual case, two scalars: checked without broadcasting them)
    same = bool(np.isclose(kc0, kt0)) if kc0.ndim == 0 and kt0.ndim == 0 else None
    h_c, h_t = np.broadcast_to(h_c, d.shape), np.broadcast_to(h_t, d.shape)
    k_c, k_t = np.broadcast_to(k_c, d.shape), np.broadcast_to(k_t, d.shape)
    if lumped:
        km = layer_modulus(e_mean, nu_mean) if e_mean is not None else 0.5 * (k_c + k_t)
        return pressure_law(d, h_c + h_t, km, formulation)
    if formulation == "linear":
        sc, st = k_c / h_c, k_t / h_t
        return d * sc * st / (sc + st)
    if same if same is not None else np.allclose(k_c, k_t):
        return pressure_law(d, h_c + h_t, k_c, formulation)
    lo, hi = np.zeros_like(d), d.copy()
    for _ in range(60):  # p_c(d_c) increases, p_t(d - d_c) decreases in d_c
        mid = 0.5 * (lo + hi)
        gt = pressure_law(mid, h_c, k_c, formulation) > pressure_law(d - mid, h_t, k_t, formulation)
        hi = np.where(gt, mid, hi)
        lo = np.where(gt, lo, mid)
    return pressure_law(0.5 * (lo + hi), h_c, k_c, formulation)


# ------------------------------------------------------------------ contact


def _transform(T: Any) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ModelError(f"pose must be a finite 4x4 homogeneous transform, found shape {T.shape}")
    return T[:3, :3], T[:3, 3]


RAY_K = 16  # raycast's candidates per step (its default k)


@dataclass
class RayCache:
    """What repeated :func:`ef_contact` calls at nearby poses keep per casting triangle to
    reuse its ray's RAY_K nearest target centres (the first ray-cast candidates; the
    nearest gives the side test) instead of querying the KD-tree again. Mutable:
    ``ef_contact`` updates it.

    near: (m, RAY_K) the RAY_K nearest target centres at ``at`` (m, 3; target frame, m),
    nearest first (only the first where gapk is -inf); gap1 / gapk: (m,) half the distance
    gap between the 1st and 2nd nearest and between the RAY_K-th and the next (m; -inf: not
    known; +inf: no next). A centre that stays within gap1 of ``at`` has the same nearest
    target centre (every other one stays farther), within gap1 and gapk the same set.
    queried: rows that needed a KD-tree query so far (diagnostics)."""

    near: np.ndarray
    at: np.ndarray
    gap1: np.ndarray
    gapk: np.ndarray
    queried: int = 0


def ray_cache(casting: EFMesh, index: TriangleIndex) -> RayCache:
    """An empty :class:`RayCache` for ``casting`` cast on the target of ``index``."""
    kk = int(min(RAY_K, len(index.centres)))
    m = len(casting.faces)
    return RayCache(np.zeros((m, kk), np.int64), np.zeros((m, 3)), np.full(m, -np.inf),
                    np.full(m, -np.inf))


def _query(o: np.ndarray, rows: np.ndarray, index: TriangleIndex, cache: RayCache,
           kq: int) -> np.ndarray:
    """The kq nearest target centres of o[i] by the KD-tree, nearest first (n, kq), kept in
    the cache as casting row rows[i]'s with the gaps they give (kq <= RAY_K: the nearest
    and the gap to the 2nd only; kq > RAY_K: the RAY_K nearest and both gaps)."""
    nt = len(index.centres)
    k = int(min(RAY_K, nt))
    kq = int(min(kq, nt))
    n = len(rows)
    if n == 0:
        return np.zeros((0, kq), np.int64)
    dist, ii = index.tree.query(o, k=kq)
    ii = np.asarray(ii, np.int64).reshape(n, kq)
    dist = np.asarray(dist, float).reshape(n, kq)
    cache.queried += n
    cache.at[rows] = o
    cache.gap1[rows] = 0.5 * (dist[:, 1] - dist[:, 0]) if kq > 1 else np.inf
    if kq >= k:
        cache.near[rows] = ii[:, :k]
        cache.gapk[rows] = 0.5 * (dist[:, k] - dist[:, k - 1]) if kq > k else np.inf
    else:
        cache.near[rows, 0] = ii[:, 0]
        cache.gapk[rows] = -np.inf
    return ii


def _reuse(o: np.ndarray, rows: np.ndarray, cache: RayCache) -> tuple[np.ndarray, np.ndarray]:
    """(nearest known, set known): whether casting rows ``rows`` at o still have the last
    set's nearest target centre, and its whole set (they moved less than gap1 / gapk)."""
    eps = np.linalg.norm(o - cache.at[rows], axis=1)
    same1 = eps < cache.gap1[rows]
    return same1, same1 & (eps < cache.gapk[rows])


def _search_cached(c_t: np.ndarray, n_t: np.ndarray, rows: np.ndarray, index: TriangleIndex,
                   cache: RayCache, reach: float, limit: float, t_lo: float, t_hi: float,
                   depth: np.ndarray, tri: np.ndarray) -> None:
    """ef_contact's search (nearest-centre reach and side tests, then :func:`raycast`) for
    casting rows ``rows``, with the candidates from ``cache``: the same tests on the same
    candidates, so the same result. The first raycast step is done here; a ray that misses
    and whose plane step leaves its estimate at the origin would repeat that step, so it
    misses; the others (estimate moved on) go through :func:`raycast` itself."""
    if len(rows) == 0:
        return
    k = int(min(RAY_K, len(index.centres)))
    o = c_t[rows]
    dv = -n_t[rows]
    same1, samek = _reuse(o, rows, cache)
    # rows that moved on: their nearest (and the gap to the next) from the KD-tree, with
    # the whole set for those that had one (they were cast last time: likely again)
    whole = ~same1 & (cache.gapk[rows] > -np.inf)
    for sel, kq in ((np.flatnonzero(whole), k + 1), (np.flatnonzero(~same1 & ~whole), 2)):
        _query(o[sel], rows[sel], index, cache, kq)
    samek = samek | whole
    j0 = cache.near[rows, 0]
    dd = o - index.centres[j0]
    within = np.einsum("ij,ij->i", dd, dd) < reach * reach
    side = np.einsum("ij,ij->i", dd, index.normals[j0])
    cast = np.flatnonzero(within & (side < limit))
    if len(cast) == 0:
        return
    need = cast[~samek[cast]]  # cast rays whose candidates are not known: query them
    _query(o[need], rows[need], index, cache, k + 1)
    cc = cache.near[rows[cast]]
    tt = _mt_block(o[cast], dv[cast], cc, index, t_lo, t_hi)
    j = np.argmin(tt, axis=1)
    r = np.arange(len(cast))
    tbest = tt[r, j]
    found = np.isfinite(tbest)
    depth[rows[cast[found]]] = tbest[found]
    tri[rows[cast[found]]] = cc[r, j][found]
    rest = np.flatnonzero(~found)
    if len(rest):
        tp = _plane_step(o[cast[rest]], dv[cast[rest]], cc[rest, 0], index, t_lo, t_hi)
        moved = cast[rest[tp != 0.0]]
        if len(moved):
            dist, idx = raycast(o[moved], dv[moved], index, t_lo, t_hi)
            hit = np.isfinite(dist)
            depth[rows[moved[hit]]] = dist[hit]
            tri[rows[moved[hit]]] = idx[hit]


def ef_contact(
    target: EFMesh,
    casting: EFMesh,
    T_target_casting: Any,
    formulation: str = "nonlinear",
    lumped: bool = False,
    min_proximity: float = 0.0,
    max_proximity: float = 0.01,
    index: TriangleIndex | None = None,
    subset: np.ndarray | None = None,
    hint: np.ndarray | None = None,
    side_limit: float | None = None,
    cache: RayCache | None = None,
) -> EFResult:
    """Elastic-foundation contact of ``casting`` on ``target`` with the casting frame at
    ``T_target_casting`` (4x4, target <- casting). Result in the casting frame.

    subset: casting triangle ids that may touch (the others are taken as out of contact;
    a caller that knows where contact can be, e.g. the quasi-static solver, passes it).
    hint: (m,) a target triangle per casting triangle (-1 none), e.g. the previous pose's
    ``target_tri``: a ray that hits its hinted triangle within the proximity range takes
    that hit without a search (the sheets are single-layered within the range).
    side_limit: rays whose origin lies farther than this [m] outside the plane of the
    nearest target triangle are not cast (such a ray runs away from the target). None: the
    plane of the nearest of every COARSE-th target centre with a 1 mm allowance (cheap,
    for one-off evaluations); a value: the nearest centre of all (a repeated caller such
    as the quasi-static solver passes 0.25 mm: far above the ~0.03 mm by which a tangent
    plane 1 mm off departs from a 20 mm condyle).
    cache: a :func:`ray_cache` of this pair kept between calls (with ``side_limit`` set):
    the nearest centres come from it where it certifies them (same result, no KD-tree
    query); ignored without ``side_limit``."""
    if formulation not in FORMULATIONS:
        raise ModelError(f"elastic foundation formulation {formulation!r}, expected one of {FORMULATIONS}")
    if not max_proximity > min_proximity:
        raise ModelError(f"need max_proximity > min_proximity, found {max_proximity}, {min_proximity}")
    r, t = _transform(T_target_casting)
    m = len(casting.faces)
    index = index if index is not None else target_index(target)
    # candidates: a (coarsely sampled) target centre lies within reach and the casting
    # centre is not clearly outside the target's local tangent plane; others cannot hit
    reach = min(max_proximity, 0.008) + 0.002
    t_lo = max(min_proximity, 0.0)
    if subset is None:
        rows = np.arange(m)
        c_t = casting.centres @ r.T + t
        n_t = casting.normals @ r.T
    else:
        rows = np.asarray(subset, np.int64)
        # only the subset's rows are transformed (the others stay zero and are not used)
        c_t = np.zeros((m, 3))
        n_t = np.zeros((m, 3))
        c_t[rows] = casting.centres[rows] @ r.T + t
        n_t[rows] = casting.normals[rows] @ r.T
    depth = np.zeros(m)
    tri = np.full(m, -1, np.int64)
    if hint is not None and len(rows):
        hs = np.asarray(hint, np.int64)[rows]
        has = hs >= 0
        tried = rows[has]
        if len(tried):
            t_h = _ray_triangle(c_t[tried], -n_t[tried], index, hs[has])
            ok = (t_h > t_lo) & (t_h < max_proximity)
            depth[tried[ok]] = t_h[ok]
            tri[tried[ok]] = hs[has][ok]
            keep = np.ones(len(rows), bool)
            keep[np.flatnonzero(has)[ok]] = False
            rows = rows[keep]
    if cache is not None and side_limit is not None:
        if cache.near.shape != (m, min(RAY_K, len(index.centres))):
            raise ModelError(f"ray cache of shape {cache.near.shape} for a casting mesh of {m} "
                             f"triangles and a target of {len(index.centres)}: make it with "
                             "ray_cache(casting, target_index(target))")
        _search_cached(c_t, n_t, rows, index, cache, reach, float(side_limit), t_lo,
                       max_proximity, depth, tri)
    else:
        tree, stride, limit = (index.coarse, COARSE, 0.001) if side_limit is None else \
            (index.tree, 1, float(side_limit))
        dist0, j0 = tree.query(c_t[rows], k=1, distance_upper_bound=reach)
        near = rows[np.isfinite(dist0)]
        jt = j0[np.isfinite(dist0)] * stride
        side = np.einsum("ij,ij->i", c_t[near] - index.centres[jt], index.normals[jt])
        near = near[side < limit]
        if len(near):
            dist, idx = raycast(c_t[near], -n_t[near], index, t_lo, max_proximity)
            hit = np.isfinite(dist)
            depth[near[hit]] = dist[hit]
            tri[near[hit]] = idx[hit]
    return _result(target, casting, depth, tri, formulation, lumped)


def _result(target: EFMesh, casting: EFMesh, depth: np.ndarray, tri: np.ndarray,
            formulation: str, lumped: bool) -> EFResult:
    """Pressures, forces and their sums from the per-triangle depths and hit triangles
    (sums over the triangles in contact only)."""
    m = len(casting.faces)
    on = np.flatnonzero(tri >= 0)
    p = np.zeros(m)
    if len(on):
        k_c = layer_modulus(casting.elastic_modulus, casting.poissons_ratio)
        k_t = layer_modulus(target.elastic_modulus, target.poissons_ratio)
        p[on] = two_layer_pressure(
            depth[on], casting.thickness[on], target.thickness[tri[on]], k_c, k_t, formulation, lumped,
            0.5 * (casting.elastic_modulus + target.elastic_modulus),
            0.5 * (casting.poissons_ratio + target.poissons_ratio),
        )
    fa_on = p[on] * casting.areas[on]
    f_on = -casting.normals[on] * fa_on[:, None]
    tri_force = np.zeros((m, 3))
    tri_force[on] = f_on
    c_on = casting.centres[on]
    force = f_on.sum(axis=0)
    moment = np.cross(c_on, f_on).sum(axis=0)
    area = float(casting.areas[on].sum())
    w = fa_on.sum()
    cop = (c_on * fa_on[:, None]).sum(axis=0) / w if w > 0 else np.full(3, np.nan)
    ncomp = int(casting.component.max()) + 1
    comp = casting.component[on]
    comp_force = np.zeros((ncomp, 3))
    comp_cop = np.full((ncomp, 3), np.nan)
    comp_area = np.bincount(comp, weights=casting.areas[on], minlength=ncomp).astype(float)
    wk = np.bincount(comp, weights=fa_on, minlength=ncomp)
    for a in range(3):
        comp_force[:, a] = np.bincount(comp, weights=f_on[:, a], minlength=ncomp)
    pos = wk > 0
    if pos.any():
        mom = np.stack([np.bincount(comp, weights=c_on[:, a] * fa_on, minlength=ncomp)
                        for a in range(3)], axis=1)
        comp_cop[pos] = mom[pos] / wk[pos, None]
    return EFResult(depth, p, tri, tri_force, force, moment, area, cop, comp_force, comp_cop, comp_area)


def _ray_triangle(o: np.ndarray, dvec: np.ndarray, index: TriangleIndex, tri: np.ndarray) -> np.ndarray:
    """Moller-Trumbore distance of ray i to triangle tri[i] (NaN where it misses)."""
    p0, e1, e2 = index.p0[tri], index.e1[tri], index.e2[tri]
    h = _cross(dvec, e2)
    a = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(a) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, a, 1.0), 0.0)
    s = o - p0
    u = inv * np.einsum("ij,ij->i", s, h)
    q = _cross(s, e1)
    w = inv * np.einsum("ij,ij->i", dvec, q)
    t = inv * np.einsum("ij,ij->i", e2, q)
    tol = 1e-9
    hit = ok & (u >= -tol) & (w >= -tol) & (u + w <= 1 + tol)
    return np.where(hit, t, np.nan)


def target_index(target: EFMesh) -> TriangleIndex:
    """The target's :class:`TriangleIndex`, reusable across ``ef_contact`` calls."""
    return triangle_index(target.vertices, target.faces)


def mesh_from_file(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of a mesh file (STL/OBJ/VTP) through readysim_mj.io.mesh."""
    from readysim_mj.io.mesh import read_mesh

    d = read_mesh(path)
    return np.asarray(d.vertices, float), np.asarray(d.faces, np.int64)
