"""Articular contact meshes as MuJoCo collision geometry.

MuJoCo collides a mesh geom as its convex hull, so a non-convex cartilage sheet
(an open, curved triangle surface whose normals point out of the articular side)
is represented by a union of convex pieces. The default method, ``"patches"``,
splits the sheet into compact surface patches of about ``patch_size`` across
(k-means on the triangle centres, then split into edge-connected pieces) and
extrudes each patch along the inward vertex normals by ``thickness``: the hull of
the patch's top and bottom vertices is a thin convex prism whose top face lies on
the articular surface to within the patch's sag ``s^2 / (8 R)`` (s patch size,
R radius of curvature: ~0.2 mm for 6 mm patches on a 20 mm condyle). Two
overlapping prisms report a depth equal to the local normal overlap of the sheets
as long as it is below ``thickness``; the defaults (4 mm patches, 4 mm prisms) cover the
~3.4 mm overlaps lenhart2015's patellofemoral contact reaches at 2 kN (1.5 mm prisms
passed through each other there and the force fell). On lenhart2015 (notes/contact) 6 mm
patches give a per-contact depth error of ~0.13 mm (CoACD: ~0.9 mm); 4 mm halves it and
resolves the contact area finely enough for the per-pair elastic-foundation law of
``knee.calibrate`` (force within ~10 % of the EF over 100-3000 N) at ~5x the explicit pairs
(~95k, mj_collision ~3.5-5.5 ms on the 2-core dev box vs ~1-2 ms at 6 mm). A height field of the tibial plateau is as accurate but ~20x slower. ``"coacd"`` (CoACD on the sheet, optionally
thickened first) and ``"hull"`` (one convex hull) are kept for comparison.

Each piece also records its hull sag (``hull_sag``: how far the hull stands above the patch's
own vertices, 0 on convex patches, ~s^2 / (8 R) over a groove of radius R), which the knee
calibration subtracts from MuJoCo's depth pair by pair through the pair margin.

Only the pairs the model's contact forces name collide: every geom added here has
``contype = conaffinity = 0`` and collides through explicit MjSpec ``<pair>``s
(``add_contact_pair``), whose solref/solimp are per pair, so the soft contact can
be calibrated pair by pair.

Pieces are cached as ``.npz`` (never pickle) under ``cache_dir``, keyed by a hash
of the mesh arrays, the method and its parameters, so a reconversion is fast.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import FormatError, ModelError

METHODS = ("patches", "coacd", "hull")
_VERSION = 3  # bump when an algorithm changes, so stale cache entries are not reused

_DEFAULTS: dict[str, dict[str, Any]] = {
    "patches": {
        "patch_size": 0.004,
        "thickness": 0.004,
        "min_faces": 4,
        "iterations": 8,
        "max_top_vertices": 0,
    },
    "coacd": {"threshold": 0.05, "thickness": 0.0, "seed": 0},
    "hull": {},
}


@dataclass(frozen=True)
class ContactGeometry:
    """Convex pieces of one contact surface, in the frame of the input vertices (m).

    pieces: one (vertices (n,3) float64, faces (k,3) int32) per convex piece; faces
      are the piece's convex hull, outward wound.
    piece_patch: (npieces,) index of the sheet's connected component each piece came
      from (e.g. the medial/lateral tibial plateau), -1 when unknown.
    face_piece: (nfaces,) the piece each input triangle went into ("patches"; the
      whole sheet is piece 0 for "hull"), -1 when unknown ("coacd").
    name: the contact mesh's name (geom and mesh names derive from it).
    method, params: how the pieces were made.
    key: hex digest of the mesh arrays, method, params and algorithm version.
    build_time_s: seconds spent building (0.0-ish when read from the cache).
    from_cache: True when read from ``cache_dir``.
    piece_sag: (npieces,) mean height (m) of each piece's hull above its own surface
      vertices, along their normals (``hull_sag``): 0 for a convex patch, > 0 where the hull
      bridges a concave one (the trochlear groove), so MuJoCo's depth overstates the overlap
      by about the two pieces' sags; None when unknown ("coacd").
    """

    name: str
    pieces: tuple[tuple[np.ndarray, np.ndarray], ...]
    piece_patch: np.ndarray
    face_piece: np.ndarray
    method: str
    params: dict[str, Any]
    key: str
    build_time_s: float
    from_cache: bool
    piece_sag: np.ndarray | None = None


# ---------------------------------------------------------------- mesh helpers


def _check_mesh(vertices: Any, faces: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
    except (TypeError, ValueError) as exc:
        raise FormatError(
            f"contact mesh {name!r}: vertices/faces are not numeric arrays ({exc})"
        ) from None
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise FormatError(
            f"contact mesh {name!r}: found vertices of shape {v.shape}, expected (n>=3, 3)"
        )
    if f.ndim != 2 or f.shape[1] != 3 or len(f) < 1:
        raise FormatError(
            f"contact mesh {name!r}: found faces of shape {f.shape}, expected (m>=1, 3)"
        )
    if not np.all(np.isfinite(v)):
        raise FormatError(f"contact mesh {name!r}: vertices contain NaN or infinity")
    if f.min() < 0 or f.max() >= len(v):
        raise FormatError(
            f"contact mesh {name!r}: face indices span [{f.min()}, {f.max()}], expected [0, {len(v) - 1}]"
        )
    return v, f


def _face_normals_areas(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    a2 = np.linalg.norm(cr, axis=1)
    n = cr / np.maximum(a2, 1e-300)[:, None]
    return n, 0.5 * a2


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (the sum of the adjacent faces' cross products)."""
    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, f[:, k], cr)
    nrm = np.linalg.norm(acc, axis=1)
    return acc / np.where(nrm > 0, nrm, 1.0)[:, None]


def face_components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Label of the vertex-connected component of each face (0..k-1, by first face)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, np.int64)
    m = len(f)
    rows = np.repeat(np.arange(m), 3)
    g = coo_matrix((np.ones(3 * m), (rows, f.ravel())), shape=(m, n_vertices)).tocsr()
    _, lab = connected_components(g @ g.T, directed=False)
    # relabel in order of first appearance: deterministic and independent of scipy internals
    _, first = np.unique(lab, return_index=True)
    order = np.argsort(first)
    remap = np.empty_like(order)
    remap[order] = np.arange(len(order))
    return remap[lab]


def _hull(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convex hull as (vertices, outward faces), or raise ModelError if degenerate."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        h = ConvexHull(points)
    except (QhullError, ValueError) as exc:
        raise ModelError(f"convex hull of {len(points)} points is degenerate ({exc})") from None
    used = np.unique(h.simplices)
    remap = -np.ones(len(points), np.int64)
    remap[used] = np.arange(len(used))
    hv = points[used]
    hf = remap[h.simplices]
    # orient outward: the face normal must point away from the hull's centroid
    c = hv.mean(axis=0)
    n = np.cross(hv[hf[:, 1]] - hv[hf[:, 0]], hv[hf[:, 2]] - hv[hf[:, 0]])
    flip = np.einsum("ij,ij->i", n, hv[hf[:, 0]] - c) < 0
    hf[flip] = hf[flip][:, [0, 2, 1]]
    return hv, hf.astype(np.int32)


def hull_sag(vertices: np.ndarray, faces: np.ndarray, face_piece: np.ndarray,
             pieces: Sequence[tuple[np.ndarray, np.ndarray]], cap: float = 0.004) -> np.ndarray:
    """Per piece: mean over its surface vertices of the distance along the vertex normal
    from the vertex to the piece's hull boundary (m, capped at ``cap``).

    The hull of a convex patch passes through its vertices (0); over a concave patch it
    is a lid above the surface, and two such pieces report a depth larger than the true
    overlap by about the sum of their sags (``s^2 / (8 R)`` for a groove of radius R).
    """
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    vn = vertex_normals(v, f)
    fp = np.asarray(face_piece, np.int64)
    out = np.zeros(len(pieces))
    for i, (pv, _) in enumerate(pieces):
        vids = np.unique(f[fp == i])
        if len(vids) == 0:
            continue
        try:
            h = ConvexHull(np.asarray(pv, float))
        except (QhullError, ValueError):
            continue
        a, b = h.equations[:, :3], -h.equations[:, 3]
        an = vn[vids] @ a.T
        slack = b[None, :] - v[vids] @ a.T
        t = np.where(an > 1e-9, slack / np.where(an > 1e-9, an, 1.0), np.inf).min(axis=1)
        out[i] = float(np.mean(np.clip(t, 0.0, cap)))
    return out


# ---------------------------------------------------------------- methods


def _kmeans_patches(centres: np.ndarray, areas: np.ndarray, k: int, iterations: int) -> np.ndarray:
    """Deterministic k-means labels: farthest-point seeds from the first centre, Lloyd steps."""
    from scipy.spatial import cKDTree

    k = max(1, min(k, len(centres)))
    seeds = np.empty(k, np.int64)
    seeds[0] = 0
    d = np.linalg.norm(centres - centres[0], axis=1)
    for i in range(1, k):
        seeds[i] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(centres - centres[seeds[i]], axis=1))
    c = centres[seeds].copy()
    lab = np.zeros(len(centres), np.int64)
    for _ in range(iterations):
        _, lab = cKDTree(c).query(centres)
        w = np.bincount(lab, weights=areas, minlength=k)
        for ax in range(3):
            s = np.bincount(lab, weights=areas * centres[:, ax], minlength=k)
            c[:, ax] = np.where(w > 0, s / np.where(w > 0, w, 1.0), c[:, ax])
    _, lab = cKDTree(c).query(centres)
    return lab


def _farthest_subset(v: np.ndarray, vids: np.ndarray, k: int) -> np.ndarray:
    """k of the vertices vids: the one nearest their mean, then farthest-point sampling
    (keeps the patch's centre and outline, so the hull top stays on the surface)."""
    pts = v[vids]
    chosen = [int(np.argmin(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))]
    d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(pts - pts[chosen[-1]], axis=1))
    return vids[np.sort(chosen)]


def _patches(v: np.ndarray, f: np.ndarray, p: dict[str, Any]) -> tuple[list, list, np.ndarray]:
    size, t = float(p["patch_size"]), float(p["thickness"])
    if not (size > 0 and t > 0):
        raise ModelError(f"patches: patch_size and thickness must be > 0, found {size}, {t}")
    fn, fa = _face_normals_areas(v, f)
    vn = vertex_normals(v, f)
    comp = face_components(f, len(v))
    centres = v[f].mean(axis=1)
    k = int(np.ceil(fa.sum() / size**2))
    lab = _kmeans_patches(centres, fa, k, int(p["iterations"]))
    pieces, origin = [], []
    min_faces = int(p["min_faces"])
    # each (k-means cluster, sheet component) pair, split into vertex-connected pieces;
    # slivers below min_faces join the neighbouring piece that shares most vertices
    groups: list[np.ndarray] = []
    group_comp: list[int] = []
    for key in np.unique(lab * (comp.max() + 1) + comp):
        idx = np.flatnonzero(lab * (comp.max() + 1) + comp == key)
        sub = face_components(f[idx], len(v))
        for s in range(sub.max() + 1):
            groups.append(idx[sub == s])
            group_comp.append(int(comp[idx[0]]))
    owner = -np.ones(len(f), np.int64)
    for gi, idx in enumerate(groups):
        owner[idx] = gi
    small = [gi for gi, idx in enumerate(groups) if len(idx) < min_faces]
    if small:
        vert_owner: dict[int, set[int]] = {}
        for gi, idx in enumerate(groups):
            if len(idx) >= min_faces:
                for vi in np.unique(f[idx]):
                    vert_owner.setdefault(int(vi), set()).add(gi)
        for gi in small:
            votes: dict[int, int] = {}
            for vi in np.unique(f[groups[gi]]):
                for o in vert_owner.get(int(vi), ()):
                    if group_comp[o] == group_comp[gi]:
                        votes[o] = votes.get(o, 0) + 1
            if votes:
                target = max(sorted(votes), key=lambda o: votes[o])
                owner[groups[gi]] = target
    face_piece = -np.ones(len(f), np.int64)
    for gi in range(len(groups)):
        idx = np.flatnonzero(owner == gi)
        if len(idx) == 0:
            continue
        face_piece[idx] = len(pieces)
        vids = np.unique(f[idx])
        kmax = int(p["max_top_vertices"])
        if 0 < kmax < len(vids):
            vids = _farthest_subset(v, vids, kmax)
        top = v[vids]
        # the patch's mean normal keeps the prism's side walls straight for a near-flat patch
        nrm = vn[vids]
        bottom = top - t * nrm
        pts = np.vstack([top, bottom])
        pieces.append(_hull(pts))
        origin.append(group_comp[gi])
    return pieces, origin, face_piece


def _thicken(v: np.ndarray, f: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Close an open sheet into a solid of thickness t: a copy offset by -t along the
    vertex normals, reversed, and a strip of quads along every boundary edge."""
    vn = vertex_normals(v, f)
    n = len(v)
    vv = np.vstack([v, v - t * vn])
    e = np.sort(np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    directed = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    _, inv, cnt = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    b = directed[cnt[inv.ravel()] == 1]
    side = np.vstack(
        [
            np.column_stack([b[:, 1], b[:, 0], b[:, 0] + n]),
            np.column_stack([b[:, 1], b[:, 0] + n, b[:, 1] + n]),
        ]
    )
    ff = np.vstack([f, f[:, ::-1] + n, side])
    return vv, ff


def _coacd(v: np.ndarray, f: np.ndarray, p: dict[str, Any]) -> tuple[list, list, np.ndarray]:
    try:
        import coacd
    except ImportError as exc:  # pragma: no cover - coacd is a dependency
        raise ModelError(f"method 'coacd' needs the coacd package ({exc})") from None
    nf = len(f)
    if float(p["thickness"]) > 0:
        v, f = _thicken(v, f, float(p["thickness"]))
    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(v, f), threshold=float(p["threshold"]), seed=int(p["seed"]))
    pieces = [_hull(np.asarray(pv, float)) for pv, _ in parts]
    return pieces, [-1] * len(pieces), -np.ones(nf, np.int64)


def _key(v: np.ndarray, f: np.ndarray, method: str, params: dict[str, Any]) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(v, "<f8").tobytes())
    h.update(np.ascontiguousarray(f, "<i8").tobytes())
    h.update(json.dumps({"m": method, "p": params, "v": _VERSION}, sort_keys=True).encode())
    return h.hexdigest()[:24]


def _load_cache(
    path: Path, name: str, method: str, params: dict, key: str
) -> ContactGeometry | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            n = int(z["n"])
            pieces = tuple(
                (z[f"v{i}"].astype(np.float64), z[f"f{i}"].astype(np.int32)) for i in range(n)
            )
            patch = z["patch"].astype(np.int64)
            face_piece = z["face_piece"].astype(np.int64)
            sag = z["sag"].astype(np.float64) if "sag" in z.files else None
    except (OSError, KeyError, ValueError):
        return None  # unreadable or stale entry: rebuild (and overwrite)
    return ContactGeometry(name, pieces, patch, face_piece, method, params, key, 0.0, True, sag)


def _save_cache(path: Path, g: ContactGeometry) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {"n": np.array(len(g.pieces)), "patch": g.piece_patch,
                                     "face_piece": g.face_piece}
    if g.piece_sag is not None:
        arrays["sag"] = np.asarray(g.piece_sag, np.float64)
    for i, (pv, pf) in enumerate(g.pieces):
        arrays[f"v{i}"] = pv
        arrays[f"f{i}"] = pf
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def build_contact_geometry(
    vertices: Any,
    faces: Any,
    name: str,
    method: str = "patches",
    cache_dir: str | Path | None = None,
    **params: Any,
) -> ContactGeometry:
    """Convex pieces representing a (possibly open, non-convex) contact surface.

    vertices (n,3) in metres, faces (m,3) with normals pointing out of the articular
    side. method: "patches" (params patch_size [m, 0.004], thickness [m, 0.004],
    min_faces, iterations, max_top_vertices [0: all]), "coacd" (threshold [0.05], thickness [m, 0: the raw
    sheet; > 0 thickens it into a closed slab first], seed) or "hull". Deterministic:
    the same input gives the same pieces. With cache_dir, pieces are read from / written
    to ``cache_dir/<name>-<method>-<key>.npz``.
    """
    if method not in METHODS:
        raise ModelError(
            f"contact mesh {name!r}: unknown method {method!r}, expected one of {METHODS}"
        )
    unknown = set(params) - set(_DEFAULTS[method])
    if unknown:
        raise ModelError(
            f"contact mesh {name!r}: unknown parameter(s) {sorted(unknown)} for method {method!r}, "
            f"expected some of {sorted(_DEFAULTS[method])}"
        )
    p = {**_DEFAULTS[method], **params}
    v, f = _check_mesh(vertices, faces, name)
    key = _key(v, f, method, p)
    path = None
    if cache_dir is not None:
        safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)
        path = Path(cache_dir) / f"{safe}-{method}-{key}.npz"
        if path.is_file():
            hit = _load_cache(path, name, method, p, key)
            if hit is not None:
                return hit
    t0 = time.perf_counter()
    if method == "patches":
        pieces, origin, face_piece = _patches(v, f, p)
    elif method == "coacd":
        pieces, origin, face_piece = _coacd(v, f, p)
    else:
        pieces, origin, face_piece = [_hull(v)], [-1], np.zeros(len(f), np.int64)
    sag = None if method == "coacd" else hull_sag(v, f, face_piece, pieces, float(p.get("thickness", 0.004)))
    g = ContactGeometry(
        name=name,
        pieces=tuple(pieces),
        piece_patch=np.asarray(origin, np.int64),
        face_piece=face_piece,
        method=method,
        params=p,
        key=key,
        build_time_s=time.perf_counter() - t0,
        from_cache=False,
        piece_sag=sag,
    )
    if path is not None:
        _save_cache(path, g)
    return g


# ---------------------------------------------------------------- MjSpec


def add_contact_geometry(
    spec: Any,
    body: Any,
    geometry: ContactGeometry,
    *,
    pos: Sequence[float] = (0.0, 0.0, 0.0),
    quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    group: int = 3,
    rgba: Sequence[float] = (0.2, 0.8, 0.9, 0.5),
    margin: float = 0.0,
) -> list[str]:
    """Add one mesh asset and one mesh geom per convex piece to ``body``; return geom names.

    pos/quat (wxyz) place the contact mesh's frame in the body (OpenSim's location /
    orientation). Geoms are massless (density 0), in ``group`` (hidden by default in the
    viewer) and collide with nothing (contype = conaffinity = 0) until
    ``add_contact_pair`` pairs them explicitly.
    """
    import mujoco

    names = []
    for i, (pv, pf) in enumerate(geometry.pieces):
        mname = f"{geometry.name}_{i:04d}"
        if spec.mesh(mname) is not None or spec.geom(mname) is not None:
            raise ModelError(
                f"contact geometry {geometry.name!r}: name {mname!r} is already in the model"
            )
        mesh = spec.add_mesh()
        mesh.name = mname
        mesh.uservert = np.asarray(pv, np.float64).ravel().tolist()
        mesh.userface = np.asarray(pf, np.int32).ravel().tolist()
        g = body.add_geom()
        g.name = mname
        g.type = mujoco.mjtGeom.mjGEOM_MESH
        g.meshname = mname
        g.pos = np.asarray(pos, float)
        g.quat = np.asarray(quat, float)
        g.contype = 0
        g.conaffinity = 0
        g.density = 0.0
        g.group = group
        g.rgba = np.asarray(rgba, float)
        g.margin = margin
        names.append(mname)
    return names


def add_contact_pair(
    spec: Any,
    geoms_a: Sequence[str],
    geoms_b: Sequence[str],
    *,
    name: str | None = None,
    mode: str = "pairs",
    bit: int = 0,
    condim: int = 1,
    solref: Sequence[float] = (0.02, 1.0),
    solimp: Sequence[float] = (0.9, 0.95, 0.001, 0.5, 2.0),
    margin: float = 0.0,
    friction: Sequence[float] = (0.0, 0.0, 0.005, 0.0001, 0.0001),
) -> list[str]:
    """Make every geom of ``geoms_a`` collide with every geom of ``geoms_b``, and nothing else.

    mode "pairs": explicit MjSpec ``<pair>``s named ``{name}_{i}_{j}`` (returned); their
    solref/solimp/margin/condim are per pair, for the per-pair soft-contact calibration.
    Each pair costs a bounding test per mj_collision even when far apart (~0.15 us
    each; 195 x 57 patches ~ 11k pairs).
    mode "filter": no pairs; sets bit ``bit`` in geoms_a's contype and geoms_b's
    conaffinity (the contact geoms start at 0/0, so only pairs sharing a bit collide,
    through MuJoCo's broad- and midphase), and gives geoms_b priority 1 with the
    pair's solref/solimp/condim/friction/margin, so the pair's parameters are geoms_b's
    (give each casting surface its own pair). Returns geoms_b's names.
    condim 1 (frictionless) suits cartilage.
    """
    if not geoms_a or not geoms_b:
        raise ModelError(f"contact pair {name!r}: both geom lists must be non-empty")
    if mode not in ("pairs", "filter"):
        raise ModelError(
            f"contact pair {name!r}: unknown mode {mode!r}, expected 'pairs' or 'filter'"
        )
    geoms = {}
    for gname in (*geoms_a, *geoms_b):
        g = spec.geom(gname)
        if g is None:
            raise ModelError(f"contact pair {name!r}: geom {gname!r} is not in the model")
        geoms[gname] = g
    if mode == "filter":
        if not 0 <= bit < 32:
            raise ModelError(f"contact pair {name!r}: bit must be in [0, 32), found {bit}")
        for ga in geoms_a:
            geoms[ga].contype = int(geoms[ga].contype) | (1 << bit)
        for gb in geoms_b:
            g = geoms[gb]
            g.conaffinity = int(g.conaffinity) | (1 << bit)
            g.priority = 1
            g.condim = condim
            g.solref = np.asarray(solref, float)
            g.solimp = np.asarray(solimp, float)
            g.margin = margin
            g.friction = np.asarray(friction, float)[:3]
        return list(geoms_b)
    base = name or "contact"
    out = []
    for i, ga in enumerate(geoms_a):
        for j, gb in enumerate(geoms_b):
            p = spec.add_pair()
            p.name = f"{base}_{i}_{j}"
            p.geomname1 = ga
            p.geomname2 = gb
            p.condim = condim
            p.solref = np.asarray(solref, float)
            p.solimp = np.asarray(solimp, float)
            p.margin = margin
            p.friction = np.asarray(friction, float)
            out.append(p.name)
    return out
