"""Soft-contact calibration: MuJoCo's cartilage contact fitted to the elastic foundation.

MuJoCo's quasi-static contact force (qvel = qacc = 0, as ``mj_inverse`` computes it) on one
contact of penetration ``delta = margin - dist >= 0``, with the direct ``solref = (-S, -B)``
and ``solimp = (d0, dw, width, mid, power)``, is (MuJoCo 4.0 docs, Computation "Parameters":
``R = (1 - d) / d * Ahat``, ``aref = -k r``, ``k = S d(r) / dw^2``; checked against
``efc_force`` to machine precision)::

    f(delta) = S d(delta)^2 delta / (dw^2 (1 - d(delta)) Ahat)

``d(delta)`` is solimp's sigmoid from d0 at 0 to dw at ``width``; ``Ahat`` is MuJoCo's
approximate inverse inertia of the contact row, for a frictionless (condim 1) contact the sum
of the two bodies' ``body_invweight0[:, 0]`` at ``qpos0``. So the force depends on the pair's
bodies' inertia: a rescaled model changes Ahat, and the per-pair ``S`` must be multiplied by
the new/old Ahat ratio (stored as ``ahat`` in the metadata) to keep the same law.

Each cartilage pair makes one contact per overlapping pair of convex patches (multiccd
off: the package option disables it, since multiccd adds up to ~3 contacts per patch pair
at the same depth, only tripling the solver's rows); the number grows with approach. The
calibration sweeps the knee through flexion 0, 30, 60, 90 deg and, at each, an approach
along the casting bone's axis (tibia +Y for TF; radially into the trochlea for PF) spanning
the requested force range on the elastic foundation; MuJoCo's contacts (depths, normals,
and the two convex pieces each came from) are collected once per sample.

Per-pair law (an elastic foundation per patch pair): the MJCF pair between target piece i
and casting piece j gets ``S_ij = scale[comp_j] * min(A_i, A_j) * K_ij / h_ij * Ahat`` and
solimp width ``width_per_h * h_ij``, where A are the pieces' areas, ``h_ij = h_i + h_j`` their
area-weighted mean EF layer thicknesses (variable thickness from the back meshes) and
``K_ij = h_ij / (h_i / K_t + h_j / K_c)`` the two layers in series. Each contact then carries
``scale * A K / h * delta * g(delta / h_ij)``: the patch pair's linear EF stiffness times a
shape ``g`` (solimp) common to the pair family, so thin (stiff) and thick (soft) cartilage
regions, and so the flexion-dependent contact location, are represented by construction.
Fitted per contact force: the solimp shape (d0, dw, width_per_h, mid, power), a margin, and
one scale per casting-mesh component (medial/lateral tibial plateau), on the relative total
force error and the medial share error, evaluated in closed form; with two components the
shape and margin are then refitted per component (``PairLaw.comp_shape``), which removes most
of the medial-share (and so centre-of-pressure) error a common shape leaves.

Depth correction: a convex piece over a concave patch (the trochlear groove) is a lid above
the surface, so MuJoCo's depth overstates the overlap there by about the pieces' hull sags
(``mjcf.contact.hull_sag``, stored per piece in the metadata); each MJCF pair's margin is
``margin[comp_j] - (sag_i + sag_j)`` (negative margins get gap = -margin, as MuJoCo requires),
so the penetration MuJoCo feeds the law is corrected pair by pair.

Pose families: TF at knee_flex = theta, knee_add chosen so the EF splits the load evenly
between the compartments at the reference force, knee_t{x,y,z} = s * (tibia Y in the femur).
PF: the patella's default pose rotated about the femur's Z by -PF_RATIO * theta (patellar
flexion lags the knee's), then moved by s along the femur origin -> patella direction,
inward.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import ModelError, SolverError
from readysim_mj.knee import contact_ef as ef

MJ_MINIMP, MJ_MAXIMP = 0.0001, 0.9999
MARGIN_FLOOR = 0.0005  # m: the fitted margin may go this far negative (MuJoCo: margin + gap >= 0)
PROBE_MARGIN = 0.001  # m: contacts are collected up to this gap so the margin can be fitted
PF_RATIO = 0.75  # patellar flexion per knee flexion in the PF pose family
FLEXIONS_DEG = (0.0, 30.0, 60.0, 90.0)
TF_RANGE_N = (100.0, 3000.0)
PF_RANGE_N = (50.0, 2000.0)


# ------------------------------------------------------------------ MuJoCo contact law


def impedance(delta: np.ndarray, solimp: Sequence[Any]) -> np.ndarray:
    """MuJoCo's impedance d(r) at penetration ``delta`` (solimp sigmoid, clamped to [1e-4, 0.9999]).

    Each solimp entry may be a scalar or an array broadcasting with ``delta`` (per contact)."""
    d0, dw, width, mid, power = (np.asarray(x, float) for x in solimp[:5])
    x = np.clip(np.abs(np.asarray(delta, float)) / np.maximum(width, 1e-12), 0.0, 1.0)
    midc = np.clip(mid, 1e-12, 1 - 1e-12)
    with np.errstate(over="ignore", invalid="ignore"):
        y = np.where(
            x <= midc,
            x**power / midc ** (power - 1),
            1 - (1 - x) ** power / (1 - midc) ** (power - 1),
        )
    y = np.where(power == 1, x, y)
    d = d0 + y * (dw - d0)
    return np.clip(np.where(x >= 1.0, dw, d), MJ_MINIMP, MJ_MAXIMP)


def contact_force_law(delta: np.ndarray, stiffness: Any, solimp: Sequence[Any],
                      ahat: np.ndarray | float) -> np.ndarray:
    """Quasi-static normal force of each contact (N) for direct solref (-stiffness, -damping);
    stiffness and the solimp entries may be per-contact arrays."""
    dl = np.maximum(np.asarray(delta, float), 0.0)
    d = impedance(dl, solimp)
    dw = np.clip(np.asarray(solimp[1], float), MJ_MINIMP, MJ_MAXIMP)
    return np.asarray(stiffness, float) * d**2 * dl / (dw**2 * (1 - d) * np.asarray(ahat, float))


# ------------------------------------------------------------------ data


@dataclass(frozen=True)
class Sample:
    """One pose of a sweep: the EF truth and MuJoCo's raw contacts (casting-body frame).

    ef_force: approach-axis force (N, compressive > 0); ef_vec: EF force on the casting
    body (3,); ef_cop (3,); ef_medial_share (nan for one-compartment casting meshes).
    delta (k,): penetration -dist (m; negative: a gap, collected up to PROBE_MARGIN);
    weight (k,): contact normal projected on the approach axis, with the sign of the force
    on the casting body; pos (k,3); comp (k,) casting-mesh component; ahat (k,);
    normal (k,3): unit force direction on the casting body. Per contact, from its pair of
    pieces (i target, j casting): unit (k,) = min(A_i, A_j) K_ij / h_ij (N/m, the linear
    elastic foundation's stiffness of the smaller patch), h (k,) = h_i + h_j (m) and
    sag (k,) = sag_i + sag_j (m): how far the two pieces' hulls stand above their surfaces,
    subtracted from MuJoCo's depth (None: 0).
    """

    flexion: float
    approach: float
    qpos: np.ndarray
    ef_force: float
    ef_vec: np.ndarray
    ef_cop: np.ndarray
    ef_comp_force: np.ndarray
    ef_medial_share: float
    delta: np.ndarray
    weight: np.ndarray
    pos: np.ndarray
    comp: np.ndarray
    ahat: np.ndarray
    normal: np.ndarray
    unit: np.ndarray
    h: np.ndarray
    sag: np.ndarray | None = None


@dataclass(frozen=True)
class PairLaw:
    """The per-pair soft-contact law of one contact force (see ``pair_stiffness``).

    Contact between target piece i and casting piece j has direct solref
    S_ij = scale[comp_j] * unit_ij * ahat and solimp (d0, dw, width_per_h * h_ij, mid,
    power), so that its quasi-static force is scale * unit * delta * d^2 / (dw^2 (1 - d))
    with d a function of delta / h_ij: an elastic foundation per patch pair, with one shape
    and one scale per casting-mesh component fitted. The MJCF pair's margin is
    ``margin - sag_ij`` (the hull-sag depth correction), so MuJoCo's penetration past it is
    ``delta + margin - sag_ij``.

    comp_shape: optional per casting component (d0, dw, width_per_h, mid, power, margin)
    overriding the common shape (the medial and lateral plateaus fitted apart); () for none.
    """

    scale: tuple[float, ...]
    d0: float
    dw: float
    width_per_h: float
    mid: float
    power: float
    margin: float
    comp_shape: tuple[tuple[float, ...], ...] = ()

    def shape(self, comp: Any = None) -> tuple[np.ndarray, ...]:
        """(d0, dw, width_per_h, mid, power, margin), each an array over ``comp`` (casting
        component per contact) or scalars without it."""
        common = (self.d0, self.dw, self.width_per_h, self.mid, self.power, self.margin)
        if not self.comp_shape or comp is None:
            return tuple(np.asarray(v, float) for v in common)
        tab = np.asarray(self.comp_shape, float)
        c = np.minimum(np.asarray(comp, np.int64), len(tab) - 1)
        return tuple(tab[c, k] for k in range(6))

    def solimp(self, h: Any, comp: Any = None) -> tuple:
        d0, dw, wph, mid, power, _ = self.shape(comp)
        return (d0, dw, wph * np.asarray(h, float), mid, power)

    def margins(self, comp: Any = None) -> np.ndarray:
        return self.shape(comp)[5]

    def max_margin(self) -> float:
        return float(max([self.margin] + [c[5] for c in self.comp_shape]))


@dataclass(frozen=True)
class PairFit:
    """Calibrated parameters of one contact pair and their fit on the sweep."""

    name: str
    solref: tuple[float, float]
    solimp: tuple[float, float, float, float, float]
    margin: float
    ahat: float
    force_rel_err_max: float
    force_rel_err_rms: float
    n_samples: int
    force_range_n: tuple[float, float]
    flexions_deg: tuple[float, ...]
    law: PairLaw
    medial_share_err_max: float = float("nan")


@dataclass(frozen=True)
class CalibrationResult:
    """What ``calibrate_contact`` wrote: the new package and one PairFit per pair."""

    package: Path
    pairs: tuple[PairFit, ...]
    samples: dict[str, list[Sample]] = field(repr=False)
    wall_s: float = 0.0


# ------------------------------------------------------------------ model access


@dataclass
class KneeContactModel:
    """A loaded package with what the contact sweep needs."""

    pkg: Any
    model: Any
    data: Any
    cmap: Any
    meshes: dict[str, ef.EFMesh]
    index: dict[str, ef.TriangleIndex]
    pairs: list[dict[str, Any]]
    mesh_meta: dict[str, dict[str, Any]]
    pieces: dict[str, PieceTable]
    geom_piece: dict[int, tuple[str, int]]

    def body_id(self, name: str) -> int:
        import mujoco

        i = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise ModelError(f"body {name!r} is not in the package model", self.pkg.path)
        return int(i)

    def set_coords(self, values: dict[str, float]) -> np.ndarray:
        q = self.cmap.as_vector(None)
        for k, v in values.items():
            q[self.cmap.index(k)] = v
        self.data.qpos[:] = self.cmap.qpos(q)
        self.data.qvel[:] = 0.0
        return self.data.qpos.copy()

    def relative_pose(self, body_a: str, body_b: str) -> np.ndarray:
        """4x4 transform a <- b at the current qpos (after mj_kinematics)."""
        import mujoco

        mujoco.mj_kinematics(self.model, self.data)
        ia, ib = self.body_id(body_a), self.body_id(body_b)
        ra = self.data.xmat[ia].reshape(3, 3)
        rb = self.data.xmat[ib].reshape(3, 3)
        T = np.eye(4)
        T[:3, :3] = ra.T @ rb
        T[:3, 3] = ra.T @ (self.data.xpos[ib] - self.data.xpos[ia])
        return T


def open_knee(package_path: str | Path, above_max: str = "clip",
              probe_margin: float | None = PROBE_MARGIN) -> KneeContactModel:
    """Load a package and its contact meshes' elastic-foundation description (multiccd off).

    probe_margin: margin given to every pair while sampling (None keeps the package's)."""
    import mujoco

    from readysim_mj.mjcf.package import load_package

    pkg = load_package(package_path)
    contact = pkg.meta.get("contact")
    if not contact or not contact.get("pairs"):
        raise ModelError("the package has no contact pairs (meta['contact'] is empty)", pkg.path)
    model = pkg.model
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
    if probe_margin is not None:
        model.pair_margin[:] = probe_margin
    data = mujoco.MjData(model)
    mesh_meta = {m["name"]: m for m in contact["meshes"]}
    meshes = {n: ef.load_ef_mesh(m, above_max) for n, m in mesh_meta.items()}
    index = {n: ef.target_index(m) for n, m in meshes.items()}
    pieces, geom_piece = {}, {}
    for n, m in mesh_meta.items():
        names = list(m.get("geoms", []))
        pieces[n] = piece_table(meshes[n], len(names), m.get("face_piece"), m.get("piece_component"),
                                m.get("piece_sag"))
        for i, g in enumerate(names):
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g)
            if gid < 0:
                raise ModelError(f"contact mesh {n!r}: geom {g!r} is not in the package model", pkg.path)
            geom_piece[int(gid)] = (n, i)
    return KneeContactModel(pkg, model, data, pkg.coordinate_map(), meshes, index,
                            list(contact["pairs"]), mesh_meta, pieces, geom_piece)


@dataclass(frozen=True)
class PieceTable:
    """Per convex piece of a contact mesh: area (m^2), mean layer thickness (m), component."""

    area: np.ndarray
    thickness: np.ndarray
    component: np.ndarray
    modulus: float  # K = E (1 - nu) / ((1 + nu)(1 - 2 nu)), Pa
    sag: np.ndarray | None = None  # hull height above the surface (m), see mjcf.contact.hull_sag


def piece_table(mesh: ef.EFMesh, n_pieces: int, face_piece: Sequence[int] | None = None,
                piece_component: Sequence[int] | None = None,
                piece_sag: Sequence[float] | None = None) -> PieceTable:
    """Area and area-weighted mean EF thickness of each piece, from the triangle -> piece map.

    Without a map (or with unmapped triangles), every piece gets the sheet's mean area and
    thickness; without piece components, each piece takes its triangles' majority component.
    piece_sag: per piece hull sag (m) or None (0)."""
    n = max(int(n_pieces), 1)
    sag = np.zeros(n)
    if piece_sag is not None and len(piece_sag) == n:
        sag = np.nan_to_num(np.asarray(piece_sag, float), nan=0.0)
    k = float(ef.layer_modulus(mesh.elastic_modulus, mesh.poissons_ratio))
    fp = None if face_piece is None else np.asarray(face_piece, np.int64)
    if fp is None or len(fp) != len(mesh.faces) or fp.min(initial=0) < 0 or fp.max(initial=0) >= n:
        area = np.full(n, mesh.areas.sum() / n)
        h = np.full(n, float(np.average(mesh.thickness, weights=mesh.areas)))
        comp = np.asarray(piece_component, np.int64) if piece_component is not None and \
            len(piece_component) == n else np.zeros(n, np.int64)
        return PieceTable(area, h, np.maximum(comp, 0), k, sag)
    area = np.bincount(fp, weights=mesh.areas, minlength=n)
    h = np.bincount(fp, weights=mesh.areas * mesh.thickness, minlength=n) / np.maximum(area, 1e-300)
    if piece_component is not None and len(piece_component) == n and min(piece_component) >= 0:
        comp = np.asarray(piece_component, np.int64)
    else:
        ncomp = int(mesh.component.max()) + 1
        votes = np.zeros((n, ncomp))
        np.add.at(votes, (fp, mesh.component), mesh.areas)
        comp = np.argmax(votes, axis=1)
    return PieceTable(area, h, comp, k, sag)


def pair_unit(km: KneeContactModel, pair: dict[str, Any], target_piece: np.ndarray,
              casting_piece: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit, h) of piece pairs: unit = min(A_i, A_j) K_ij / h_ij (N/m), h_ij = h_i + h_j,
    K_ij = h_ij / (h_i / K_t + h_j / K_c) (the two layers in series)."""
    pt, pc = km.pieces[pair["target"]], km.pieces[pair["casting"]]
    ti, cj = np.asarray(target_piece, np.int64), np.asarray(casting_piece, np.int64)
    hi, hj = pt.thickness[ti], pc.thickness[cj]
    h = hi + hj
    k = h / (hi / pt.modulus + hj / pc.modulus)
    return np.minimum(pt.area[ti], pc.area[cj]) * k / h, h


def pair_sag(km: KneeContactModel, pair: dict[str, Any], target_piece: np.ndarray,
             casting_piece: np.ndarray) -> np.ndarray:
    """sag_i + sag_j (m) of piece pairs: MuJoCo's depth minus the surfaces' overlap, roughly."""
    pt, pc = km.pieces[pair["target"]], km.pieces[pair["casting"]]
    ti, cj = np.asarray(target_piece, np.int64), np.asarray(casting_piece, np.int64)
    st = pt.sag if pt.sag is not None else np.zeros(len(pt.area))
    sc = pc.sag if pc.sag is not None else np.zeros(len(pc.area))
    return st[ti] + sc[cj]


def with_contacts(km: KneeContactModel, pair: dict[str, Any], smp: Sample, qpos: np.ndarray,
                  u: np.ndarray) -> Sample:
    """``smp`` with MuJoCo's contacts of ``pair`` at qpos collected again (current margins)."""
    from dataclasses import replace

    d, w, pos, nrm, ah, ti, cj = mj_contacts(km, pair, qpos, u)
    unit, h = pair_unit(km, pair, ti, cj)
    return replace(smp, delta=d, weight=w, pos=pos, normal=nrm, ahat=ah, unit=unit, h=h,
                   comp=km.pieces[pair["casting"]].component[cj], sag=pair_sag(km, pair, ti, cj))


def _side(body: str) -> str:
    return "l" if body.endswith("_l") else "r"


def medial_component(mesh: ef.EFMesh, body: str) -> int | None:
    """Index of the medial component of a two-compartment sheet (right knee: lower Z), else None."""
    ncomp = int(mesh.component.max()) + 1
    if ncomp != 2:
        return None
    z = [np.average(mesh.centres[mesh.component == k, 2], weights=mesh.areas[mesh.component == k])
         for k in range(2)]
    lo = int(np.argmin(z))
    return lo if _side(body) == "r" else 1 - lo


# ------------------------------------------------------------------ pose families


def _coord_prefix(km: KneeContactModel, kind: str, side: str) -> dict[str, str]:
    names = {
        "tf": {k: f"knee_{k}_{side}" for k in ("flex", "add", "rot", "tx", "ty", "tz")},
        "pf": {k: f"pf_{k}_{side}" for k in ("flex", "rot", "tilt", "tx", "ty", "tz")},
    }[kind]
    for n in names.values():
        if n not in km.cmap.coordinates:
            raise ModelError(f"the contact sweep needs coordinate {n!r}, which the package lacks",
                             km.pkg.path)
    return names


def pair_kind(km: KneeContactModel, pair: dict[str, Any]) -> str:
    body = km.mesh_meta[pair["casting"]]["body"].lower()
    return "pf" if "patella" in body else "tf"


def pose_family(km: KneeContactModel, pair: dict[str, Any]) -> Callable[[float, float, float], tuple]:
    """(flexion rad, approach m, adduction rad) -> (qpos, T target_body <- casting_body, u).

    u: the approach direction in the casting body's frame (unit)."""
    tb = km.mesh_meta[pair["target"]]["body"]
    cb = km.mesh_meta[pair["casting"]]["body"]
    kind = pair_kind(km, pair)
    side = _side(cb)
    c = _coord_prefix(km, kind, side)
    if kind == "tf":

        def tf(theta: float, s: float, add: float = 0.0):
            km.set_coords({c["flex"]: theta, c["add"]: add})
            T0 = km.relative_pose(tb, cb)
            u_f = T0[:3, 1]
            qpos = km.set_coords({c["flex"]: theta, c["add"]: add, c["tx"]: T0[0, 3] + s * u_f[0],
                                  c["ty"]: T0[1, 3] + s * u_f[1], c["tz"]: T0[2, 3] + s * u_f[2]})
            T = km.relative_pose(tb, cb)
            return qpos, T, T[:3, :3].T @ u_f

        return tf
    defaults = {k: float(km.cmap.defaults[km.cmap.index(v)]) for k, v in c.items()}
    # sign of the flexion coordinate that turns the patella by -phi about the femur's Z
    km.set_coords({c["flex"]: defaults["flex"] + 0.1})
    r1 = km.relative_pose(tb, cb)[:3, :3]
    km.set_coords({})
    r0 = km.relative_pose(tb, cb)[:3, :3]
    dr = r1 @ r0.T
    sign = -1.0 if np.arctan2(dr[1, 0], dr[0, 0]) > 0 else 1.0
    p0 = np.array([defaults["tx"], defaults["ty"], defaults["tz"]])

    def pf(theta: float, s: float, add: float = 0.0):
        phi = PF_RATIO * theta
        rz = np.array([[np.cos(phi), np.sin(phi), 0], [-np.sin(phi), np.cos(phi), 0], [0, 0, 1.0]])
        p = rz @ p0
        u_f = -p / np.linalg.norm(p)
        p = p + s * u_f
        qpos = km.set_coords({c["flex"]: defaults["flex"] + sign * phi, c["tx"]: p[0], c["ty"]: p[1],
                              c["tz"]: p[2]})
        T = km.relative_pose(tb, cb)
        return qpos, T, T[:3, :3].T @ u_f

    return pf


# ------------------------------------------------------------------ sampling


def _ef_at(km: KneeContactModel, pair: dict[str, Any], T: np.ndarray, u: np.ndarray) -> tuple:
    tgt, cst = km.meshes[pair["target"]], km.meshes[pair["casting"]]
    r = ef.ef_contact(tgt, cst, T, pair.get("elastic_foundation_formulation") or "nonlinear",
                      bool(pair.get("use_lumped_contact_model", False)),
                      float(pair.get("min_proximity") or 0.0), float(pair.get("max_proximity") or 0.01),
                      index=km.index[pair["target"]])
    return r, float(-r.force @ u)


def mj_contacts(km: KneeContactModel, pair: dict[str, Any], qpos: np.ndarray, u: np.ndarray) -> tuple:
    """MuJoCo's contacts of ``pair`` at qpos: (delta, weight, pos, normal, ahat, target piece,
    casting piece), in the casting frame."""
    import mujoco

    m, d = km.model, km.data
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    tb = km.body_id(km.mesh_meta[pair["target"]]["body"])
    cb = km.body_id(km.mesh_meta[pair["casting"]]["body"])
    rc = d.xmat[cb].reshape(3, 3)
    pc = d.xpos[cb]
    out_d, out_w, out_p, out_n, out_a, out_ti, out_cj = [], [], [], [], [], [], []
    for i in range(d.ncon):
        con = d.contact[i]
        b1, b2 = int(m.geom_bodyid[con.geom1]), int(m.geom_bodyid[con.geom2])
        if {b1, b2} != {tb, cb}:
            continue
        n_w = np.asarray(con.frame[:3], float)  # from geom1 to geom2: force on geom2 is +f n
        n_cast = n_w if b2 == cb else -n_w
        n_c = rc.T @ n_cast
        out_d.append(float(-con.dist))
        out_w.append(float(-(n_c @ u)))
        out_p.append(rc.T @ (np.asarray(con.pos) - pc))
        out_n.append(n_c)
        out_a.append(float(m.body_invweight0[b1, 0] + m.body_invweight0[b2, 0]))
        g1, g2 = (int(con.geom1), int(con.geom2)) if b2 == cb else (int(con.geom2), int(con.geom1))
        out_ti.append(km.geom_piece.get(g1, ("", 0))[1])
        out_cj.append(km.geom_piece.get(g2, ("", 0))[1])
    k = len(out_d)
    return (np.asarray(out_d), np.asarray(out_w), np.asarray(out_p).reshape(k, 3),
            np.asarray(out_n).reshape(k, 3), np.asarray(out_a), np.asarray(out_ti, np.int64),
            np.asarray(out_cj, np.int64))


def _sample(km, pair, fam, theta, s, add, med) -> Sample:
    qpos, T, u = fam(theta, s, add)
    r, f_ap = _ef_at(km, pair, T, u)
    share = np.nan
    if med is not None:
        fc = -r.comp_force @ u
        share = float(fc[med] / fc.sum()) if fc.sum() > 0 else np.nan
    delta, w, pos, nrm, ah, ti, cj = mj_contacts(km, pair, qpos, u)
    comp = km.pieces[pair["casting"]].component[cj]
    unit, h = pair_unit(km, pair, ti, cj)
    return Sample(float(theta), float(s), qpos, f_ap, r.force, r.cop, -r.comp_force @ u, share,
                  delta, w, pos, comp, ah, nrm, unit, h, pair_sag(km, pair, ti, cj))


def _solve_approach(fun: Callable[[float], float], target: float, s0: float = 0.0,
                    step: float = 0.0002, tol: float = 0.01) -> float:
    """s with fun(s) ~ target (fun increasing in s): bracket by steps, then bisection/secant."""
    lo, flo = s0, fun(s0)
    if flo >= target:
        hi, fhi = lo, flo
        for _ in range(60):
            lo -= step
            flo = fun(lo)
            if flo < target:
                break
        else:
            raise SolverError(f"contact force stays above {target:.0f} N when backing off")
    else:
        hi, fhi = lo, flo
        reach, st = 0.0, step
        while True:
            hi = hi + st
            reach += st
            fhi = fun(hi)
            if fhi >= target:
                break
            if reach > 0.04:
                raise SolverError(f"contact force does not reach {target:.0f} N within 40 mm of approach")
            lo, flo = hi, fhi
            if fhi <= 0:
                st = min(2 * st, 0.004)  # not touching yet: move faster
            else:
                st = step
    for _ in range(30):
        # log-space secant, guarded by bisection
        if flo > 0 and fhi > 0:
            mid = lo + (hi - lo) * (np.log(target) - np.log(flo)) / (np.log(fhi) - np.log(flo))
            mid = min(max(mid, lo + 0.1 * (hi - lo)), hi - 0.1 * (hi - lo))
        else:
            mid = 0.5 * (lo + hi)
        fm = fun(mid)
        if abs(fm - target) <= tol * target:
            return mid
        if fm < target:
            lo, flo = mid, fm
        else:
            hi, fhi = mid, fm
    return 0.5 * (lo + hi)


def balance_adduction(km, pair, fam, theta: float, med: int, force: float = 1000.0,
                      iterations: int = 6) -> tuple[float, float]:
    """knee_add where the EF's medial share is 50 % at ``force`` (secant); returns (add, s)."""
    def share(add: float) -> tuple[float, float]:
        def f_of_s(s: float) -> float:
            _, T, u = fam(theta, s, add)
            return _ef_at(km, pair, T, u)[1]

        s = _solve_approach(f_of_s, force)
        _, T, u = fam(theta, s, add)
        r, _ = _ef_at(km, pair, T, u)
        fc = -r.comp_force @ u
        return (float(fc[med] / fc.sum()) - 0.5 if fc.sum() > 0 else 0.0), s

    grid = np.radians(np.arange(-6.0, 12.1, 3.0))
    vals = []
    for a in grid:
        try:
            vals.append(share(float(a)))
        except SolverError:
            vals.append((np.nan, np.nan))
    g = np.array([v[0] for v in vals])
    ok = np.isfinite(g)
    if not ok.any():
        raise SolverError(f"no adduction in [-6, 12] deg gives {force:.0f} N of contact")
    i = int(np.nanargmin(np.abs(g)))
    best = (abs(g[i]), float(grid[i]), vals[i][1])
    # bracket around the best grid point, then secant
    for j in (i - 1, i + 1):
        if 0 <= j < len(grid) and ok[j] and np.sign(g[j]) != np.sign(g[i]):
            a0, g0, a1, g1 = float(grid[j]), g[j], float(grid[i]), g[i]
            for _ in range(iterations):
                if abs(g1 - g0) < 1e-9 or best[0] < 0.01:
                    break
                a2 = a1 - g1 * (a1 - a0) / (g1 - g0)
                try:
                    g2, s2 = share(a2)
                except SolverError:
                    break
                if abs(g2) < best[0]:
                    best = (abs(g2), a2, s2)
                if np.sign(g2) == np.sign(g1):
                    a1, g1 = a2, g2
                else:
                    a0, g0, a1, g1 = a1, g1, a2, g2
            break
    return best[1], best[2]


def sweep(km: KneeContactModel, pair: dict[str, Any], flexions_deg: Sequence[float] = FLEXIONS_DEG,
          force_range: tuple[float, float] | None = None, levels: int = 7,
          balance: bool = True) -> list[Sample]:
    """EF-and-MuJoCo samples of one pair: per flexion, ``levels`` log-spaced EF force levels."""
    kind = pair_kind(km, pair)
    lo_f, hi_f = force_range or (TF_RANGE_N if kind == "tf" else PF_RANGE_N)
    fam = pose_family(km, pair)
    med = medial_component(km.meshes[pair["casting"]], km.mesh_meta[pair["casting"]]["body"])
    out = []
    for fl in flexions_deg:
        theta = np.radians(fl)
        add = 0.0
        if kind == "tf" and balance and med is not None:
            add, _ = balance_adduction(km, pair, fam, theta, med, float(np.sqrt(lo_f * hi_f)))

        def f_of_s(s: float, theta=theta, add=add) -> float:
            _, T, u = fam(theta, s, add)
            return _ef_at(km, pair, T, u)[1]

        s_prev = 0.0
        for level in np.geomspace(lo_f, hi_f, levels):
            s = _solve_approach(f_of_s, float(level), s_prev)
            s_prev = s
            out.append(_sample(km, pair, fam, theta, s, add, med))
    return out


# ------------------------------------------------------------------ fit


def predicted_forces(samples: Sequence[Sample], law: PairLaw) -> np.ndarray:
    """Approach-axis MuJoCo force of each sample under the per-pair ``law``, closed form."""
    return _Stacked(samples).forces(law)


def predicted_component_forces(samples: Sequence[Sample], law: PairLaw, ncomp: int) -> np.ndarray:
    """(n, ncomp) approach-axis MuJoCo force per casting component, closed form."""
    return _Stacked(samples).comp_forces(law, ncomp)


class _Stacked:
    """All samples' contacts in flat arrays, for fast repeated force evaluation."""

    def __init__(self, samples: Sequence[Sample]) -> None:
        self.n = len(samples)

        def cat(name: str, dtype: Any = float) -> np.ndarray:
            return np.concatenate([np.asarray(getattr(s, name), dtype) for s in samples]) \
                if samples else np.zeros(0, dtype)

        self.delta, self.weight, self.ahat = cat("delta"), cat("weight"), cat("ahat")
        self.unit, self.h, self.comp = cat("unit"), cat("h"), cat("comp", np.int64)
        self.sag = np.concatenate([np.zeros(len(s.delta)) if s.sag is None else np.asarray(s.sag, float)
                                   for s in samples]) if samples else np.zeros(0)
        self.seg = np.repeat(np.arange(self.n), [len(s.delta) for s in samples])

    def contact_forces(self, law: PairLaw) -> np.ndarray:
        scale = np.asarray(law.scale, float)
        c = scale[np.minimum(self.comp, len(scale) - 1)]
        stiff = c * self.unit * self.ahat
        pen = self.delta + law.margins(self.comp) - self.sag
        return contact_force_law(pen, stiff, law.solimp(self.h, self.comp), self.ahat) * self.weight

    def forces(self, law: PairLaw) -> np.ndarray:
        return np.bincount(self.seg, weights=self.contact_forces(law), minlength=self.n)

    def comp_forces(self, law: PairLaw, ncomp: int) -> np.ndarray:
        f = self.contact_forces(law)
        return np.stack([np.bincount(self.seg, weights=f * (self.comp == k), minlength=self.n)
                         for k in range(ncomp)], axis=1)


def _law(x: np.ndarray, ncomp: int) -> PairLaw:
    scale = tuple(float(np.exp(v)) for v in x[:ncomp])
    d0, dw, wph, mid, power, mg = (float(v) for v in x[ncomp:])
    return PairLaw(scale, float(np.clip(d0, MJ_MINIMP, MJ_MAXIMP)), float(np.clip(dw, MJ_MINIMP, MJ_MAXIMP)),
                   wph, mid, power, mg)


def fit_pair(samples: Sequence[Sample], max_margin: float = PROBE_MARGIN, polish: bool = True,
             medial: int | None = None, ncomp: int = 1, n_starts: int = 8,
             per_component: bool = True) -> tuple[PairLaw, np.ndarray]:
    """Fit the per-pair law (a scale per casting component, the solimp shape in delta / h, a
    margin) to the EF: least squares from several starts, then a minimax polish (Nelder-Mead
    on the largest residual). Residuals: relative total force error per sample and, with
    ``medial`` (ncomp = 2), the medial share error (fraction). n_starts: how many of the 8
    least-squares starts to try (and, plus one, of the per-component ones). per_component (two components): then refit the shape and
    margin of each component apart from the common fit (``PairLaw.comp_shape``), kept when it
    lowers the largest residual. Returns (law, relative errors)."""
    from scipy.optimize import least_squares, minimize

    f_ef = np.array([s.ef_force for s in samples])
    if not np.all(f_ef > 0):
        raise SolverError("calibration samples must all carry a positive elastic-foundation force")
    if any(not np.any(s.delta > 0) for s in samples):
        raise SolverError("MuJoCo reports no contact at some calibration pose; the collision "
                          "geometry does not reach the elastic foundation's contact there")
    nc = ncomp if medial is not None and ncomp == 2 else 1
    share_ef = np.array([s.ef_medial_share for s in samples]) if nc == 2 else None
    stacked = _Stacked(samples)
    lb = np.array([-30.0] * nc + [MJ_MINIMP, MJ_MINIMP, 0.02, 0.05, 1.0, 0.0])
    ub = np.array([30.0] * nc + [MJ_MAXIMP, MJ_MAXIMP, 3.0, 0.95, 6.0, max(max_margin, 1e-9)])

    def res(x: Any) -> np.ndarray:
        law = x if isinstance(x, PairLaw) else _law(np.clip(x, lb, ub), nc)
        if nc == 1:
            return stacked.forces(law) / f_ef - 1.0
        fc = stacked.comp_forces(law, 2)
        tot = fc.sum(axis=1)
        share = fc[:, medial] / np.where(tot > 0, tot, 1.0)
        return np.concatenate([tot / f_ef - 1.0, np.where(np.isfinite(share_ef), share - share_ef, 0.0)])

    best = None
    starts = [(st, mg) for st in ([0.9, 0.9, 0.5, 0.5, 2.0], [0.1, 0.95, 0.5, 0.5, 2.0],
                                  [0.5, 0.99, 0.3, 0.5, 1.5], [0.01, 0.9, 1.0, 0.3, 2.0])
              for mg in (0.0, 0.5 * max_margin)]
    for start, mg in starts[:max(1, n_starts)]:
        x0 = np.array([0.0] * nc + [*start, mg])
        tot = stacked.forces(_law(x0, nc))
        x0[:nc] += np.log(np.median(f_ef / np.maximum(tot, 1e-300)))
        x0 = np.clip(x0, lb + 1e-9, ub - 1e-9)
        sol = least_squares(res, x0, bounds=(lb, ub), x_scale="jac", max_nfev=400)
        err = float(np.max(np.abs(sol.fun)))
        if best is None or err < best[0]:
            best = (err, sol.x)
    span = ub - lb

    def worst(z: np.ndarray) -> float:
        return float(np.max(np.abs(res(lb + np.clip(z, 0, 1) * span))))

    x = best[1]
    if polish:
        pol = minimize(worst, (best[1] - lb) / span, method="Nelder-Mead",
                       options={"maxfev": 4000, "xatol": 1e-7, "fatol": 1e-6})
        if pol.fun < best[0]:
            x = lb + np.clip(pol.x, 0, 1) * span
    law = _law(x, nc)
    if nc == 2 and per_component:
        lb_s = lb[nc:].copy()
        lb_s[-1] = -MARGIN_FLOOR
        ef_comp = np.array([np.asarray(s.ef_comp_force, float)[:2] for s in samples])
        law = _fit_components(law, res, stacked, ef_comp / f_ef[:, None], f_ef, lb_s, ub[nc:], polish,
                              n_starts)
    return law, stacked.forces(law) / f_ef - 1.0


def _comp_law(y: np.ndarray, common: PairLaw) -> PairLaw:
    shapes = []
    for k in range(2):
        d0, dw, wph, mid, power, mg = (float(v) for v in y[2 + 6 * k: 8 + 6 * k])
        shapes.append((float(np.clip(d0, MJ_MINIMP, MJ_MAXIMP)), float(np.clip(dw, MJ_MINIMP, MJ_MAXIMP)),
                       wph, mid, power, mg))
    return PairLaw((float(np.exp(y[0])), float(np.exp(y[1]))), common.d0, common.dw, common.width_per_h,
                   common.mid, common.power, common.margin, tuple(shapes))


def _fit_components(law: PairLaw, res: Callable, stacked: _Stacked, ef_frac: np.ndarray,
                    f_ef: np.ndarray, lb_s: np.ndarray, ub_s: np.ndarray, polish: bool,
                    n_starts: int = 8) -> PairLaw:
    """Per-component shapes from the common fit ``law`` (see ``fit_pair``; ``res(law)`` its
    residuals): each component's (scale, shape, margin) fitted alone to its EF force (as a
    fraction of the sample's total, ``ef_frac`` (n, 2)) from the common shape and the
    standard starts, then all together on ``res``; the common law is kept unless it wins."""
    from scipy.optimize import least_squares, minimize

    base = np.array([law.d0, law.dw, law.width_per_h, law.mid, law.power, law.margin])
    lb = np.concatenate([[-30.0, -30.0], lb_s, lb_s])
    ub = np.concatenate([[30.0, 30.0], ub_s, ub_s])
    y0 = np.clip(np.concatenate([np.log(law.scale[:2]), base, base]), lb + 1e-12, ub - 1e-12)

    def r2(y: np.ndarray) -> np.ndarray:
        return res(_comp_law(np.clip(y, lb, ub), law))

    start = float(np.max(np.abs(r2(y0))))
    y = y0.copy()
    starts = [base] + [np.array([*st, mg]) for st in ([0.9, 0.9, 0.5, 0.5, 2.0], [0.1, 0.95, 0.5, 0.5, 2.0],
                                                      [0.5, 0.99, 0.3, 0.5, 1.5], [0.01, 0.9, 1.0, 0.3, 2.0])
                       for mg in (0.0, 0.5 * ub_s[-1])][: max(1, n_starts) + 1]
    for k in range(2):
        sl = np.r_[k, 2 + 6 * k: 8 + 6 * k]

        def rk(z: np.ndarray, k: int = k, sl: np.ndarray = sl) -> np.ndarray:
            yy = y.copy()
            yy[sl] = np.clip(z, lb[sl], ub[sl])
            return stacked.comp_forces(_comp_law(yy, law), 2)[:, k] / f_ef - ef_frac[:, k]

        best_k = None
        for st in starts:
            z0 = np.clip(np.concatenate([[y0[k]], st]), lb[sl] + 1e-12, ub[sl] - 1e-12)
            tot = rk(z0) + ef_frac[:, k]
            ok = tot > 0
            if ok.any():
                z0[0] += np.log(np.median(ef_frac[ok, k] / tot[ok]))
            z0 = np.clip(z0, lb[sl] + 1e-12, ub[sl] - 1e-12)
            sol = least_squares(rk, z0, bounds=(lb[sl], ub[sl]), x_scale="jac", max_nfev=300)
            e = float(np.max(np.abs(sol.fun)))
            if best_k is None or e < best_k[0]:
                best_k = (e, sol.x)
        y[sl] = best_k[1]
    sol = least_squares(r2, np.clip(y, lb + 1e-12, ub - 1e-12), bounds=(lb, ub), x_scale="jac", max_nfev=400)
    if float(np.max(np.abs(sol.fun))) < float(np.max(np.abs(r2(y)))):
        y = sol.x
    best = float(np.max(np.abs(r2(y))))
    if polish:
        span = ub - lb
        pol = minimize(lambda z: float(np.max(np.abs(r2(lb + np.clip(z, 0, 1) * span)))), (y - lb) / span,
                       method="Nelder-Mead", options={"maxfev": 6000, "xatol": 1e-7, "fatol": 1e-6})
        if pol.fun < best:
            y, best = lb + np.clip(pol.x, 0, 1) * span, float(pol.fun)
    return _comp_law(y, law) if best < start else law


# ------------------------------------------------------------------ entry point


def recollect(km: KneeContactModel, pair: dict[str, Any], samples: Sequence[Sample],
              margin: float) -> list[Sample]:
    """The samples with MuJoCo's contacts collected again with every pair's margin = ``margin``."""
    fam = pose_family(km, pair)
    saved = km.model.pair_margin.copy()
    km.model.pair_margin[:] = margin
    out = []
    try:
        for smp in samples:
            _, _, u = fam(smp.flexion, smp.approach, 0.0)
            out.append(with_contacts(km, pair, smp, smp.qpos, u))
    finally:
        km.model.pair_margin[:] = saved
    return out


def _pair_names(spec: Any, base: str) -> list[Any]:
    return [p for p in spec.pairs if p.name.startswith(f"{base}_")]


def pair_parameters(km: KneeContactModel, pair: dict[str, Any], law: PairLaw, ahat: float,
                    target_piece: np.ndarray, casting_piece: np.ndarray) -> tuple:
    """(S, solimp rows (k,5), margins (k,)) of MJCF pairs between the given pieces under
    ``law``: margin_ij = margin[comp_j] - sag_ij."""
    unit, h = pair_unit(km, pair, target_piece, casting_piece)
    comp = km.pieces[pair["casting"]].component[np.asarray(casting_piece, np.int64)]
    scale = np.asarray(law.scale, float)
    stiff = scale[np.minimum(comp, len(scale) - 1)] * unit * ahat
    imp = np.column_stack([np.broadcast_to(np.asarray(v, float), h.shape) for v in law.solimp(h, comp)])
    margin = np.broadcast_to(law.margins(comp), h.shape) - pair_sag(km, pair, target_piece, casting_piece)
    return stiff, imp, margin


def calibrate_contact(
    package_path: str | Path,
    out_path: str | Path | None = None,
    *,
    flexions_deg: Sequence[float] = FLEXIONS_DEG,
    tf_range_n: tuple[float, float] = TF_RANGE_N,
    pf_range_n: tuple[float, float] = PF_RANGE_N,
    levels: int = 7,
    above_max: str = "clip",
) -> CalibrationResult:
    """Fit each contact force's per-pair law to the elastic foundation and write a new package.

    ``out_path`` defaults to ``package_path`` (replaced atomically). Each MJCF pair (target
    piece i, casting piece j) gets solref = (-S_ij, -2 sqrt(S_ij)), solimp with width
    width_per_h * h_ij, and the fitted margin (see ``PairLaw``); the option disables multiccd;
    ``meta['contact']['pairs'][k]`` gets the law, calibrated=True, ahat, the fit errors, and
    representative solref/solimp (of the median pair).
    """
    import mujoco

    from readysim_mj.mjcf.package import MESH_DIR, write_package

    t0 = time.perf_counter()
    package_path = Path(package_path)
    km = open_knee(package_path, above_max)
    fits, all_samples = [], {}
    new_pairs = []
    spec = km.pkg.spec
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
    for pair in km.pairs:
        kind = pair_kind(km, pair)
        rng = tf_range_n if kind == "tf" else pf_range_n
        samples = sweep(km, pair, flexions_deg, rng, levels)
        cmesh = km.meshes[pair["casting"]]
        med = medial_component(cmesh, km.mesh_meta[pair["casting"]]["body"])
        ncomp = int(km.pieces[pair["casting"]].component.max()) + 1
        law, rel = fit_pair(samples, medial=med, ncomp=ncomp)
        if law.max_margin() < PROBE_MARGIN:
            # refit on the contacts MuJoCo makes at the fitted margin (the probe margin moves
            # near pairs' contact points slightly); the margin cannot grow past it now
            mg = max(law.max_margin(), 0.0)
            samples = recollect(km, pair, samples, mg)
            law, rel = fit_pair(samples, max_margin=mg, medial=med, ncomp=ncomp)
        share_err = float("nan")
        if med is not None and len(law.scale) == 2:
            fc = predicted_component_forces(samples, law, 2)
            sh = fc[:, med] / np.maximum(fc.sum(axis=1), 1e-300)
            share_err = float(np.nanmax(np.abs(sh - np.array([s.ef_medial_share for s in samples]))))
        ahat = float(np.median(np.concatenate([x.ahat for x in samples])))
        # the MJCF pairs of this force, by their geoms' pieces
        t_geoms = {g: i for i, g in enumerate(km.mesh_meta[pair["target"]]["geoms"])}
        c_geoms = {g: j for j, g in enumerate(km.mesh_meta[pair["casting"]]["geoms"])}
        ps = _pair_names(spec, pair["name"])
        if not ps:
            raise ModelError(f"contact pair {pair['name']!r}: no MJCF <pair> named {pair['name']}_*",
                             package_path)
        ti, cj = [], []
        for p in ps:
            a, b = p.geomname1, p.geomname2
            if a in c_geoms and b in t_geoms:
                a, b = b, a
            if a not in t_geoms or b not in c_geoms:
                raise ModelError(f"MJCF pair {p.name!r} joins geoms {a!r}, {b!r}, which are not pieces "
                                 f"of {pair['target']!r} and {pair['casting']!r}", package_path)
            ti.append(t_geoms[a])
            cj.append(c_geoms[b])
        stiff, imp, marg = pair_parameters(km, pair, law, ahat, np.asarray(ti), np.asarray(cj))
        for p, s_ij, imp_ij, m_ij in zip(ps, stiff, imp, marg, strict=True):
            p.solref = np.array([-s_ij, -2.0 * np.sqrt(s_ij)])
            p.solimp = imp_ij
            p.margin = float(m_ij)
            p.gap = max(0.0, -float(m_ij))  # MuJoCo needs margin + gap >= 0
        k_med = int(np.argsort(stiff)[len(stiff) // 2])
        solref = (float(-stiff[k_med]), float(-2.0 * np.sqrt(stiff[k_med])))
        solimp = tuple(float(v) for v in imp[k_med])
        fits.append(PairFit(pair["name"], solref, solimp, law.margin, ahat,
                            float(np.max(np.abs(rel))), float(np.sqrt(np.mean(rel**2))), len(samples),
                            tuple(rng), tuple(flexions_deg), law, share_err))
        all_samples[pair["name"]] = samples
        new_pairs.append({**pair, "solref": list(solref), "solimp": list(solimp), "margin": law.margin,
                          "calibrated": True, "ahat": ahat,
                          "law": {"scale": list(law.scale), "d0": law.d0, "dw": law.dw,
                                  "width_per_h": law.width_per_h, "mid": law.mid, "power": law.power,
                                  "margin": law.margin,
                                  "comp_shape": [list(c) for c in law.comp_shape],
                                  "per_pair": "S_ij = scale[comp_j] min(A_i, A_j) K_ij / h_ij ahat, "
                                              "solimp width_ij = width_per_h[comp_j] h_ij, "
                                              "margin_ij = margin[comp_j] - (sag_i + sag_j)"},
                          "fit": {"force_rel_err_max": fits[-1].force_rel_err_max,
                                  "force_rel_err_rms": fits[-1].force_rel_err_rms,
                                  "medial_share_err_max": share_err if np.isfinite(share_err) else None,
                                  "n_samples": len(samples), "force_range_n": list(rng),
                                  "flexions_deg": list(flexions_deg),
                                  "law": "f = S d^2 delta / (dw^2 (1-d) ahat) per contact"}})
    meta = {k: v for k, v in km.pkg.meta.items() if k not in ("format", "format_version", "mujoco")}
    meta["contact"] = {**meta["contact"], "pairs": new_pairs, "multiccd": False}
    mesh_dir = package_path / MESH_DIR
    meshes = {str(p.relative_to(mesh_dir)): p.read_bytes() for p in mesh_dir.rglob("*") if p.is_file()} \
        if mesh_dir.is_dir() else {}
    out = write_package(spec, meta, out_path or package_path, meshes)
    return CalibrationResult(Path(out), tuple(fits), all_samples, time.perf_counter() - t0)


def measure_static(km: KneeContactModel, pair: dict[str, Any], qpos: np.ndarray, u: np.ndarray,
                   medial: int | None = None) -> dict[str, Any]:
    """MuJoCo's quasi-static contact force of ``pair`` at qpos (qvel = qacc = 0, mj_inverse).

    Returns approach-axis force (N), force vector on the casting body and CoP (casting
    frame), medial share, number of contacts.
    """
    import mujoco
    from scipy.spatial import cKDTree

    m, d = km.model, km.data
    d.qpos[:] = qpos
    d.qvel[:] = 0.0
    d.qacc[:] = 0.0
    mujoco.mj_inverse(m, d)
    tb = km.body_id(km.mesh_meta[pair["target"]]["body"])
    cb = km.body_id(km.mesh_meta[pair["casting"]]["body"])
    rc = d.xmat[cb].reshape(3, 3)
    pc = d.xpos[cb]
    f6 = np.zeros(6)
    fvec, fs, fp, ps, comps = np.zeros(3), [], [], [], []
    pcomp = km.pieces[pair["casting"]].component
    for i in range(d.ncon):
        con = d.contact[i]
        b1, b2 = int(m.geom_bodyid[con.geom1]), int(m.geom_bodyid[con.geom2])
        if {b1, b2} != {tb, cb} or con.efc_address < 0:
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        n_w = np.asarray(con.frame[:3], float) * (1.0 if b2 == cb else -1.0)
        fw = f6[0] * n_w
        fvec += rc.T @ fw
        fs.append(f6[0])
        fp.append(float(-(rc.T @ fw) @ u))
        ps.append(rc.T @ (np.asarray(con.pos) - pc))
        g_cast = int(con.geom2) if b2 == cb else int(con.geom1)
        comps.append(int(pcomp[km.geom_piece[g_cast][1]]) if g_cast in km.geom_piece else -1)
    fs_a = np.asarray(fs)
    ps_a = np.asarray(ps).reshape(-1, 3)
    cop = (ps_a * fs_a[:, None]).sum(0) / fs_a.sum() if fs_a.sum() > 0 else np.full(3, np.nan)
    share = np.nan
    if medial is not None and len(ps_a):
        comp = np.asarray(comps)
        if np.any(comp < 0):  # a geom that is no piece: the nearest casting triangle's component
            cst = km.meshes[pair["casting"]]
            _, j = cKDTree(cst.centres).query(ps_a)
            comp = np.where(comp < 0, cst.component[j], comp)
        fp_a = np.asarray(fp)
        share = float(fp_a[comp == medial].sum() / fp_a.sum()) if fp_a.sum() > 0 else np.nan
    return {"force": float(-fvec @ u), "vec": fvec, "cop": cop, "medial_share": share,
            "ncon": len(fs)}
