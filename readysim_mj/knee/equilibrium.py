"""Quasi-static equilibrium of the knee's secondary coordinates: the project's one solver.

Given the primary pose q_p and the loads, find the secondary coordinates q_s (lenhart2015:
5 tibiofemoral + 6 patellofemoral, ``role == "secondary"`` in ``meta['coordinates']``) at
which the generalized forces balance::

    r(q_s) = J_map_s^T [ qfrc_inverse(q) - qfrc_ext(q) - qfrc_muscle(q) ] - tau_coord = 0

``qfrc_inverse`` is MuJoCo's inverse dynamics at zero velocity and acceleration: gravity
(qfrc_bias), minus the passive forces (ligament tendon springs, joint springs) and the
constraint forces (soft cartilage contact as a function of overlap, joint limits);
``J_map = dqpos/dq`` is the coordinate map's Jacobian, so r is in coordinate units (N for
translations, N m for rotations). ``qfrc_ext`` holds body loads (``mj_applyFT``),
``qfrc_muscle = -J_ten^T F`` muscle tensions (given, from activations through MuJoCo's
muscle actuators, or a total force shared by max isometric force that balances one
coordinate, e.g. a quadriceps force balancing the knee flexion torque of the external
load and gravity).

Tolerance (physical units): converged when every |r_i| <= tol_force (default 0.1 N) for
translations and tol_torque (default 0.01 N m) for rotations, far below what a force plate
or an implant measures; every result states the tolerances it was solved to.

Method: Levenberg-Marquardt (Nielsen's damping update) on phi = |S r|^2 / 2 in scaled
variables (S scales torques by 1 / ``LENGTH_SCALE`` so 1 N m counts as 20 N, and rotations
by ``LENGTH_SCALE`` so 1 rad counts as 5 cm), steps capped at ``max_step``. The Jacobian
dr/dq_s is assembled from two parts: everything except contact by forward differences on a
contact-free copy of the model (~0.1 ms an evaluation on lenhart2015: no collision), and
the contact part analytically, K_c = J_c^T diag(-df/dd) J_c over the active contact rows
(J_c: ``efc_J`` through the map; df/dd from ``efc_KBIP`` and ``efc_D``: the force MuJoCo's
inverse solver gives a soft contact at rest is f = -k imp^2 d / ((1 - imp) A_ii), d the
signed distance past the margin). When no damping makes that model reduce phi, the
Jacobian is formed by full finite differences (contact included) and kept up to date by
Broyden updates. ``jacobian="fd"`` uses full finite differences throughout.

Pair culling: a converted knee has thousands of explicit cartilage pairs (lenhart2015:
18,915 patch pairs), each tested every collision. The solver's private model copy keeps
only the pairs within ``CULL_DISTANCE`` (beyond their own margin) of touching, found by one
collision pass with every pair's margin raised by that distance (a "probe"); the other
pairs get a margin that makes MuJoCo's bounding-sphere test reject them. The probe stays
valid while no casting body has moved by more than ``CULL_DISTANCE`` relative to its
target body (|dt| + |dtheta| x reach of its pieces), so culling never drops a contact: the
residual is the same as with every pair. MuJoCo still visits every explicit pair per
collision (a bounding-sphere test, ~18 ns each: ~1.7 ms for 94k pairs). With
``SLOT_PAIRS`` > 0 (off by default) the solver evaluates on a *slot model*: the package MJCF
compiled with only that many pair slots, into which each probe writes the active pairs' geoms
and parameters (in the full model's order); the full model serves the probes only. When more
pairs are near than there are slots, the nearest ones are taken and the validity budget
shrinks to match (more probes, same residual). Measured on lenhart2015 (167k pairs, loaded
2-core box) it saved little (median solve 518 vs 623 ms CPU, the sweep's CPU no better): the
probes' narrowphase and the active pairs' GJK calls, not the pair loop, dominate there, and
building the slot model costs ~10 s per package, so it stays off.

``settle_by_simulation`` reaches the same state by damped forward dynamics (primary
coordinates held by resetting them each step), for the speed comparison.
"""

from __future__ import annotations

import copy
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from readysim_mj import work
from readysim_mj.errors import ModelError, SolverError
from readysim_mj.knee.kinematics import side_loads
from readysim_mj.knee.ligaments import LINEAR_SUFFIX, ligament_tendon_ids

LENGTH_SCALE = 0.05  # m: torque residuals and rotation steps are scaled by this length
DEFAULT_TOL_FORCE = 0.1  # N
DEFAULT_TOL_TORQUE = 0.01  # N m
CULL_DISTANCE = 0.006  # m: probe distance beyond the pairs' margins (see pair culling)
_FD_STEP = 1e-6  # coordinate units (m or rad)
SLOT_PAIRS = 0  # pair slots of the solver's slot model (see pair culling); 0: off (default)
_PAIR_FIELDS = ("pair_dim", "pair_geom1", "pair_geom2", "pair_signature", "pair_solref",
                "pair_solreffriction", "pair_solimp", "pair_margin", "pair_gap", "pair_friction")

__all__ = [
    "BodyLoad",
    "MuscleBalance",
    "Loads",
    "ContactForce",
    "Equilibrium",
    "ModelView",
    "model_view",
    "load_forces",
    "SimulationSettle",
    "solve_secondary",
    "secondary_names",
    "without_ligaments",
    "settle_by_simulation",
    "solve_continued",
    "evaluate_residual",
]


# ----------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class BodyLoad:
    """A force [N] and torque [N m] on ``body`` at ``point`` [m].

    frame "body": force, torque and point are expressed in the body's frame (they turn
    with it); "world": in the world frame (point still a world position).
    """

    body: str
    force: Sequence[float] = (0.0, 0.0, 0.0)
    torque: Sequence[float] = (0.0, 0.0, 0.0)
    point: Sequence[float] = (0.0, 0.0, 0.0)
    frame: str = "body"


@dataclass(frozen=True)
class MuscleBalance:
    """Muscles whose common force balances ``coordinate``'s generalized force from the
    external loads (and gravity): F_i = w_i F, w_i = max_isometric_force_i / sum, F >= 0."""

    coordinate: str
    muscles: tuple[str, ...]
    include_gravity: bool = True


@dataclass(frozen=True)
class Loads:
    """Loads acting at the equilibrium (all optional; the default is gravity only).

    external: body loads; coordinate_forces: generalized forces [N or N m] on coordinates;
    muscle_forces: tendon tensions [N] by muscle name; activations: MuJoCo muscle actuator
    activations by muscle name (others 0, so their passive force acts too) or None (no
    actuator forces at all); balance: a muscle group balancing one coordinate;
    gravity: include gravity.
    """

    external: tuple[BodyLoad, ...] = ()
    coordinate_forces: Mapping[str, float] = field(default_factory=dict)
    muscle_forces: Mapping[str, float] = field(default_factory=dict)
    activations: Mapping[str, float] | None = None
    balance: MuscleBalance | None = None
    gravity: bool = True


# ----------------------------------------------------------------------------- outputs


@dataclass(frozen=True)
class ContactForce:
    """One articular contact (a pair of contact meshes) at the equilibrium.

    body: the reference body (the casting mesh's: tibia, patella); total: force on that body
    [N, world frame]; magnitude = |total|; medial/lateral: sum of contact normal forces
    [N] with the contact point on the medial / lateral side (z of the reference body frame;
    +z is lateral for a right limb); cop: centre of pressure [m, in the reference body frame]
    (NaN without contact); area: summed top-face area of the casting-side pieces in contact
    [m^2] (piece volume / prism thickness; elastic foundation: casting triangles in contact);
    n_contacts: MuJoCo contacts (elastic foundation: casting triangles in contact).
    """

    name: str
    body: str
    total: np.ndarray
    magnitude: float
    medial: float
    lateral: float
    cop: np.ndarray
    area: float
    n_contacts: int


@dataclass(frozen=True)
class Equilibrium:
    """Result of ``solve_secondary``.

    coordinate_names / coordinates: the full coordinate vector (rad, m) at the solution;
    secondary_names / secondary: the solved ones; ligament_names, ligament_force [N],
    ligament_strain [-] (L / L0 - 1); contacts: by contact-force name (lenhart2015:
    ``tf_contact``, ``pf_contact``); residual: r at the solution (N, N m);
    residual_norm: max(|r_trans| / tol_force, |r_rot| / tol_torque) (<= 1: converged);
    tol_force [N], tol_torque [N m]: the tolerances solved to;
    balance_force: the balancing muscle group's total force [N] (0 without one);
    iterations: Levenberg-Marquardt iterations; evaluations: residual evaluations with
    collision (finite differences included); converged, reason; wall_s; history:
    residual_norm after each iteration; jacobian: the last dr/dq_s the solver formed
    (secondary order; N/m, N/rad, N m/m, N m/rad), at or next to the solution;
    active_pairs: explicit contact pairs in the collision set at the solution (of
    ``npair``; with the elastic foundation: casting triangles in the candidate sets);
    probes: pair-culling (or candidate-set) probes run; cpu_s: process CPU time of the solve
    [s] (wall_s inflates on a loaded machine); contact_model: "ef" (elastic foundation of
    the contact meshes) or "mujoco" (MuJoCo's soft contact), the law balanced; contact_note:
    why contact="auto" balanced MuJoCo's contact although the pairs name contact meshes (e.g.
    a mesh file that cannot be read), else "".
    """

    coordinate_names: tuple[str, ...]
    coordinates: np.ndarray
    secondary_names: tuple[str, ...]
    secondary: np.ndarray
    ligament_names: tuple[str, ...]
    ligament_force: np.ndarray
    ligament_strain: np.ndarray
    contacts: dict[str, ContactForce]
    residual: np.ndarray
    residual_norm: float
    balance_force: float
    iterations: int
    evaluations: int
    converged: bool
    reason: str
    wall_s: float
    history: tuple[float, ...] = ()
    tol_force: float = DEFAULT_TOL_FORCE
    tol_torque: float = DEFAULT_TOL_TORQUE
    jacobian: np.ndarray | None = None
    active_pairs: int = 0
    probes: int = 0
    cpu_s: float = 0.0
    contact_model: str = "mujoco"
    contact_note: str = ""

    def coordinate(self, name: str) -> float:
        try:
            return float(self.coordinates[self.coordinate_names.index(name)])
        except ValueError:
            raise ModelError(f"unknown coordinate {name!r}") from None

    def ligament(self, name: str) -> float:
        try:
            return float(self.ligament_force[self.ligament_names.index(name)])
        except ValueError:
            raise ModelError(f"unknown ligament {name!r}") from None


# ----------------------------------------------------------------------------- context


@dataclass(frozen=True)
class ModelView:
    """A compiled model with its coordinate map, for solving without a ModelPackage.

    meta holds what the solver reads: ``coordinates`` (name, role, motion_type, range).
    """

    model: Any
    cmap: Any
    meta: dict[str, Any]
    path: Any = None

    def coordinate_map(self):
        return self.cmap


def _motion_type(model, cmap, name: str) -> str:
    """'rotational' or 'translational' from the coordinate's carrier joint (hinge / slide)."""
    for lk in cmap.links:
        if lk.coordinate == name and lk.function is None:
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, lk.joint)
            if jid >= 0:
                return "translational" if model.jnt_type[jid] == mujoco.mjtJoint.mjJNT_SLIDE else "rotational"
    parts = name.split("_")
    return "translational" if len(parts) > 1 and parts[1].startswith("t") and parts[1] != "tilt" else "rotational"


def model_view(model, cmap, secondary: Sequence[str]) -> ModelView:
    """A ``ModelView`` of ``model`` whose coordinates ``secondary`` (names of ``cmap``) are solved."""
    unknown = [n for n in secondary if n not in cmap.coordinates]
    if unknown:
        raise ModelError(f"secondary coordinates {unknown} are not coordinates of the map")
    coords = []
    for i, n in enumerate(cmap.coordinates):
        coords.append({"name": n, "role": "secondary" if n in secondary else "primary",
                       "motion_type": _motion_type(model, cmap, n),
                       "range": [float(cmap.ranges[i, 0]), float(cmap.ranges[i, 1])]})
    order = {n: k for k, n in enumerate(secondary)}
    sec = sorted((c for c in coords if c["role"] == "secondary"), key=lambda c: order[c["name"]])
    prim = [c for c in coords if c["role"] != "secondary"]
    return ModelView(model=model, cmap=cmap, meta={"coordinates": prim + sec})


@dataclass
class _Cull:
    """Explicit-pair culling state (see the module docstring)."""

    margin0: np.ndarray  # the pairs' own margins
    margin_off: np.ndarray  # margins that make MuJoCo's bounding-sphere test reject a pair
    keys: np.ndarray  # sorted geom-pair keys g1 * ngeom + g2 (both orders)
    key_pair: np.ndarray  # pair index of each key
    body1: np.ndarray  # (k,) target body of each body pair
    body2: np.ndarray  # (k,) casting body
    reach: np.ndarray  # (k,) max distance of body2's pair geoms from body2's origin [m]
    distance: float  # probe distance beyond the margins [m]
    pdist: np.ndarray | None = None  # per pair: contact distance at the probe (inf: none)
    budget: float = 0.0  # active pairs: pdist <= margin0 + budget; valid while moved < budget
    ref_R: np.ndarray | None = None
    ref_t: np.ndarray | None = None
    probes: int = 0
    n_active: int = 0
    full: Any = None  # slot mode: the full model (probes) and its data; None: cull in place
    full_data: Any = None
    src: dict[str, np.ndarray] | None = None  # slot mode: the full model's pair arrays
    off_margin: np.ndarray | None = None  # slot mode: per slot, a margin that rejects it


_BUDGET_STEP = 0.001  # m: the active set covers this much motion beyond the current one


def _make_cull(model, distance: float) -> _Cull | None:
    if model.npair == 0 or distance <= 0 or model.opt.enableflags & int(mujoco.mjtEnableBit.mjENBL_OVERRIDE):
        return None
    g1, g2 = model.pair_geom1.astype(np.int64), model.pair_geom2.astype(np.int64)
    ng = int(model.ngeom)
    keys = np.concatenate([g1 * ng + g2, g2 * ng + g1])
    pidx = np.concatenate([np.arange(model.npair), np.arange(model.npair)])
    o = np.argsort(keys, kind="stable")
    b1, b2 = model.geom_bodyid[g1], model.geom_bodyid[g2]
    bp = np.unique(np.stack([b1, b2], axis=1), axis=0)
    reach = np.zeros(len(bp))
    for k, (_, bb) in enumerate(bp):
        gs = np.unique(np.concatenate([g2[b2 == bb], g1[b1 == bb]]))
        reach[k] = float(np.max(np.linalg.norm(model.geom_pos[gs], axis=1) + model.geom_rbound[gs]))
    off = -(model.geom_rbound[g1] + model.geom_rbound[g2] + model.pair_gap)
    return _Cull(model.pair_margin.copy(), off, keys[o], pidx[o], bp[:, 0].copy(), bp[:, 1].copy(), reach,
                 float(distance))


def _relative(cull: _Cull, d) -> tuple[np.ndarray, np.ndarray]:
    R1 = d.xmat[cull.body1].reshape(-1, 3, 3)
    R2 = d.xmat[cull.body2].reshape(-1, 3, 3)
    Rr = np.einsum("kji,kjl->kil", R1, R2)
    tr = np.einsum("kji,kj->ki", R1, d.xpos[cull.body2] - d.xpos[cull.body1])
    return Rr, tr


def _moved(cull: _Cull, d) -> float:
    """Largest displacement of a casting body's pair geoms relative to its target body since
    the probe [m] (|dt| + angle x reach)."""
    Rr, tr = _relative(cull, d)
    c = (np.einsum("kij,kij->k", Rr, cull.ref_R) - 1.0) / 2.0  # cos of the rotation since the probe
    theta = np.arccos(np.clip(c, -1.0, 1.0))
    return float(np.max(np.linalg.norm(tr - cull.ref_t, axis=1) + theta * cull.reach))


def _set_active(cull: _Cull, m, budget: float) -> None:
    cull.budget = min(budget, cull.distance)
    if cull.full is None:
        active = cull.pdist <= cull.margin0 + cull.budget
        m.pair_margin[:] = np.where(active, cull.margin0, cull.margin_off)
        cull.n_active = int(active.sum())
        return
    rel = cull.pdist - cull.margin0
    active = rel <= cull.budget
    k = int(m.npair)
    if int(active.sum()) > k:  # more near pairs than slots: the nearest k, a smaller budget
        cut = float(np.partition(rel, k)[k])
        if cut <= 0.0:
            raise SolverError(f"{int(np.sum(rel <= 0))} explicit contact pairs are in contact, more than "
                              f"the solver's {k} pair slots; raise equilibrium.SLOT_PAIRS")
        cull.budget = min(cull.budget, max(0.0, np.nextafter(cut, -np.inf)))
        active = rel < cut
    idx = np.flatnonzero(active)[:k]  # the full model's order: sorted by signature, as compiled
    n = len(idx)
    for name, arr in cull.src.items():
        getattr(m, name)[:n] = arr[idx]
    # free slots: the last pair's geoms with a margin no bounding sphere passes
    if n < k:
        last = idx[-1] if n else 0
        for name, arr in cull.src.items():
            getattr(m, name)[n:] = arr[last]
        m.pair_gap[n:] = 0.0
        m.pair_margin[n:] = cull.off_margin[last]
    cull.n_active = n


def _cull_update(cull: _Cull, m, d, safety: float = 1.0) -> str:
    """Keep the active set valid at the kinematics of ``d``: "ok"; "widened" from the stored
    probe distances when the bodies moved (cheap; collide again); "probe": a new probe is due."""
    if cull.pdist is None:
        return "probe"
    moved = _moved(cull, d)
    if moved < safety * cull.budget:
        return "ok"
    if moved + _BUDGET_STEP >= cull.distance:
        return "probe"
    _set_active(cull, m, moved + _BUDGET_STEP)
    return "widened"


def _probe(cull: _Cull, m, d) -> None:
    """Collide every pair with its margin raised by ``cull.distance`` (kinematics of ``d``),
    store each pair's contact distance, and activate those within the budget."""
    m_eval = m
    if cull.full is not None:  # slot mode: probe on the full model at the same pose
        m, dd = cull.full, cull.full_data
        dd.qpos[:] = d.qpos
        mujoco.mj_kinematics(m, dd)
        d = dd
    m.pair_margin[:] = cull.margin0 + cull.distance
    mujoco.mj_collision(m, d)
    n = d.ncon
    pdist = np.full(m.npair, np.inf)
    if n:
        keys = d.contact.geom1[:n].astype(np.int64) * int(m.ngeom) + d.contact.geom2[:n].astype(np.int64)
        j = np.clip(np.searchsorted(cull.keys, keys), 0, len(cull.keys) - 1)
        hit = cull.keys[j] == keys
        np.minimum.at(pdist, cull.key_pair[j[hit]], d.contact.dist[:n][hit])
    cull.pdist = pdist
    cull.ref_R, cull.ref_t = _relative(cull, d)
    cull.probes += 1
    _set_active(cull, m_eval, _BUDGET_STEP)


_PAIR_RX = re.compile(rb"<pair\b[^>]*/>\s*")
# model sizes allowed to differ between the full and the slot model (all else must match)
_SLOT_SIZES_FREE = {"npair", "nnames", "nnames_map", "nbuffer", "npaths"}


def _slot_model(pkg, model, n_slots: int | None = None):
    """``model`` (the package's compiled model, possibly edited after loading) with only
    ``n_slots`` explicit pairs, or None (no spec, or too few pairs to gain): the package MJCF
    compiled without its ``<pair>`` elements plus ``n_slots`` placeholder pairs that name every
    paired geom (so MuJoCo prepares each geom's collision data), then every other array copied
    from ``model``; None as well when any model size but the pairs' and names' differs."""
    n_slots = SLOT_PAIRS if n_slots is None else int(n_slots)
    if n_slots < 1 or model.npair <= 2 * n_slots:
        return None
    path = getattr(pkg, "path", None)
    xml_file = None if path is None else Path(path) / "model.xml"
    try:
        if xml_file is not None and xml_file.is_file():
            text = xml_file.read_bytes()
            base = str(xml_file.parent) + "/"
        elif getattr(pkg, "spec", None) is not None:
            text = pkg.spec.to_xml().encode()
            base = pkg.spec.modelfiledir or ""
        else:
            return None
        s2 = mujoco.MjSpec.from_string(_PAIR_RX.sub(b"", text).decode())
        s2.modelfiledir = base
        # placeholders: a pair through every paired geom first, then any pairs
        g1, g2 = model.pair_geom1, model.pair_geom2
        _, first1 = np.unique(g1, return_index=True)
        _, first2 = np.unique(g2, return_index=True)
        cover = np.unique(np.concatenate([first1, first2]))
        if len(cover) > n_slots:
            return None
        rest = np.setdiff1d(np.arange(n_slots), cover)[: n_slots - len(cover)]
        for k in np.concatenate([cover, rest]):
            s2.add_pair(geomname1=mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g1[k])),
                        geomname2=mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g2[k])))
        m2 = s2.compile()
    except Exception:  # noqa: BLE001 - any failure: solve on the full model as before
        return None
    for name in dir(model):
        if name.startswith("n") and isinstance(getattr(model, name, None), int) and \
                name not in _SLOT_SIZES_FREE and getattr(m2, name, None) != getattr(model, name):
            return None
    if m2.npair != n_slots:
        return None
    for name in dir(model):
        if name.startswith(("pair_", "name", "_")):
            continue
        try:
            a = getattr(model, name)
        except Exception:  # noqa: BLE001
            continue
        if isinstance(a, np.ndarray) and a.flags.writeable:
            b = getattr(m2, name, None)
            if isinstance(b, np.ndarray) and b.shape == a.shape and b.dtype == a.dtype:
                b[...] = a
    for name in dir(model.opt):
        if not name.startswith("_"):
            try:
                setattr(m2.opt, name, getattr(model.opt, name))
            except (AttributeError, TypeError):
                pass
    return m2


def _make_slot_cull(full, slot_model, distance: float) -> _Cull | None:
    """A slot-mode cull: probes on ``full`` (its own data), evaluations on ``slot_model``."""
    cull = _make_cull(full, distance)
    if cull is None:
        return None
    cull.full, cull.full_data = full, mujoco.MjData(full)
    cull.src = {name: getattr(full, name).copy() for name in _PAIR_FIELDS}
    cull.off_margin = -(full.geom_rbound[full.pair_geom1] + full.geom_rbound[full.pair_geom2]) - 1.0
    return cull


@dataclass
class _Context:
    """Per-package solver state: private model copies (with and without contact), data."""

    source: Any
    model: Any
    data: Any
    model_nc: Any
    data_nc: Any
    cmap: Any
    sec: np.ndarray  # coordinate indices of the secondary coordinates
    sec_names: tuple[str, ...]
    rot: np.ndarray  # bool per secondary: rotational
    lower: np.ndarray
    upper: np.ndarray
    lig_names: tuple[str, ...]
    lig_ids: np.ndarray  # (n, 2) tendon ids
    lig_l0: np.ndarray
    contact_pairs: list[dict[str, Any]]
    geom_mesh: np.ndarray  # geom id -> contact mesh index (-1 none)
    mesh_names: list[str]
    mesh_body: list[int]
    piece_area: np.ndarray  # per geom [m^2]
    muscles: dict[str, dict[str, Any]]
    contact_types: tuple[int, ...]
    sec_adr: np.ndarray | None = None  # qpos address of each secondary (all carriers) or None
    fast: tuple | None = None  # (base qpos, non-secondary coordinate indices, their values)
    cull: _Cull | None = None
    model_full: Any = None  # every explicit pair (probes); ``model`` may be the slot model
    ef: Any = None  # EFContacts: elastic-foundation contact on a contact-free ``model``
    data_k: Any = None  # scratch data for the elastic-foundation stiffness
    contact_model: str = "mujoco"  # "ef" or "mujoco": the contact law the residual balances
    contact_note: str = ""  # why "auto" fell back to MuJoCo's contact
    contact_src: Any = None  # the meta['contact'] object the context was built from


_CACHE: dict[tuple, _Context] = {}
BALANCE_MIN_ARM = 1e-6  # m (or m/rad): a balance group with a smaller moment arm crosses nothing


def secondary_names(meta: Mapping[str, Any]) -> tuple[str, ...]:
    """Names of the coordinates with role 'secondary', in the package's order."""
    return tuple(c["name"] for c in meta.get("coordinates", []) if c.get("role") == "secondary")


def _piece_areas(model, meta) -> np.ndarray:
    thick = {}
    for r in meta.get("report", []):
        m = re.search(r"'thickness': ([0-9.eE+-]+)", str(r.get("detail", "")))
        if m:
            thick[r.get("item")] = float(m.group(1))
    areas = np.zeros(model.ngeom)
    for mesh in meta.get("contact", {}).get("meshes", []):
        t = thick.get(mesh["name"], 0.0015)
        for g in mesh.get("geoms", []):
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g)
            if gid < 0 or model.geom_type[gid] != mujoco.mjtGeom.mjGEOM_MESH:
                continue
            mid = model.geom_dataid[gid]
            va, vn = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
            fa, fn = model.mesh_faceadr[mid], model.mesh_facenum[mid]
            v = model.mesh_vert[va : va + vn]
            f = model.mesh_face[fa : fa + fn]
            p = v[f]
            vol = abs(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum()) / 6.0
            areas[gid] = vol / t
    return areas


CONTACT_MODELS = ("auto", "ef", "mujoco")


def _context(pkg, contact: str = "auto") -> _Context:
    meta = pkg.meta
    if contact not in CONTACT_MODELS:
        raise ModelError(f"contact must be one of {CONTACT_MODELS}, found {contact!r}")
    key = (id(pkg.model), secondary_names(meta), contact)
    ctx = _CACHE.get(key)
    if ctx is not None and ctx.source is pkg.model and ctx.contact_src is meta.get("contact"):
        return ctx
    cmap = pkg.coordinate_map()
    names = secondary_names(meta)
    if not names:
        raise ModelError("the package has no secondary coordinates (meta['coordinates'][i]['role'])",
                         pkg.path)
    sec = np.array([cmap.index(n) for n in names])
    kinds = {c["name"]: c.get("motion_type", "rotational") for c in meta["coordinates"]}
    rot = np.array([kinds[n] != "translational" for n in names])
    from readysim_mj.knee.ef_forces import ef_contacts, try_ef_contacts

    cmeta = meta.get("contact", {}) or {}
    efc, why = (ef_contacts(pkg.model, cmeta, primitives=True), "") if contact == "ef" else \
        (try_ef_contacts(pkg.model, cmeta) if contact == "auto" else (None, "contact='mujoco'"))
    if contact == "ef" and efc is None:
        raise ModelError("contact='ef' needs contact pairs that name two contact meshes "
                         "(meta['contact']['pairs'][i]['target'/'casting'])", pkg.path)
    model_full = copy.deepcopy(pkg.model)
    if efc is not None:
        # the elastic foundation replaces MuJoCo's contact: no collision in the solver's model
        model_full.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    slot = _slot_model(pkg, model_full) if efc is None else None
    model = slot if slot is not None else model_full
    model_nc = copy.deepcopy(pkg.model)
    model_nc.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    ligs = [lg for lg in meta.get("ligaments", [])]
    lig_names = tuple(lg["name"] for lg in ligs)
    lig_ids = ligament_tendon_ids(model, list(lig_names)) if ligs else np.zeros((0, 2), int)
    lig_l0 = np.array([float(lg["slack_length"]) for lg in ligs])
    mesh_names = [m["name"] for m in cmeta.get("meshes", [])]
    geom_mesh = -np.ones(model.ngeom, int)
    mesh_body = []
    for k, mesh in enumerate(cmeta.get("meshes", [])):
        mesh_body.append(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, mesh["body"]))
        for g in mesh.get("geoms", []):
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g)
            if gid >= 0:
                geom_mesh[gid] = k
    ctx = _Context(
        source=pkg.model,
        model=model,
        data=mujoco.MjData(model),
        model_nc=model_nc,
        data_nc=mujoco.MjData(model_nc),
        cmap=cmap,
        sec=sec,
        sec_names=names,
        rot=rot,
        lower=cmap.ranges[sec, 0].copy(),
        upper=cmap.ranges[sec, 1].copy(),
        lig_names=lig_names,
        lig_ids=lig_ids,
        lig_l0=lig_l0,
        contact_pairs=list(cmeta.get("pairs", [])),
        geom_mesh=geom_mesh,
        mesh_names=mesh_names,
        mesh_body=mesh_body,
        piece_area=_piece_areas(model, meta),
        muscles={m["name"]: m for m in meta.get("muscles", [])},
        contact_types=(
            int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS),
            int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL),
            int(mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC),
        ),
    )
    carriers = {lk.coordinate: lk.qpos_adr for lk in cmap.links if lk.function is None}
    dependent = {lk.coordinate for lk in cmap.links if lk.function is not None}
    if all(n in carriers and n not in dependent for n in names):
        ctx.sec_adr = np.array([carriers[n] for n in names], int)
    ctx.model_full = model_full
    ctx.contact_src = meta.get("contact")
    if efc is not None:
        ctx.ef, ctx.data_k, ctx.contact_model = efc, mujoco.MjData(model), "ef"
    else:
        ctx.contact_note = why if cmeta.get("pairs") else ""
        ctx.cull = _make_slot_cull(model_full, model, CULL_DISTANCE) if slot is not None else \
            _make_cull(model, CULL_DISTANCE)
    if len(_CACHE) > 4:
        _CACHE.clear()
    _CACHE[key] = ctx
    return ctx


def without_ligaments(pkg, pattern: str | Sequence[str]):
    """A copy of ``pkg`` whose ligaments matching ``pattern`` (a regex on the name, e.g.
    ``"ACL"`` for every ACL* bundle, or a list of names) have zero stiffness."""
    from readysim_mj.mjcf.package import ModelPackage

    names = [lg["name"] for lg in pkg.meta.get("ligaments", [])]
    if isinstance(pattern, str):
        try:
            rx = re.compile(pattern)
        except re.error as e:
            raise ModelError(f"bad ligament pattern {pattern!r}: {e}") from None
        chosen = [n for n in names if rx.match(n)]
    else:
        chosen = list(pattern)
        unknown = [n for n in chosen if n not in names]
        if unknown:
            raise ModelError(f"unknown ligaments {unknown}; the package has {names}")
    if not chosen:
        raise ModelError(f"no ligament matches {pattern!r}; the package has {names}")
    model = copy.deepcopy(pkg.model)
    for n in chosen:
        for t in (n, n + LINEAR_SUFFIX):
            tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, t)
            if tid >= 0:
                model.tendon_stiffness[tid] = 0.0
                model.tendon_stiffnesspoly[tid] = 0.0
    meta = copy.deepcopy(pkg.meta)
    for lg in meta.get("ligaments", []):
        if lg["name"] in chosen:
            lg["removed"] = True
    meta["removed_ligaments"] = chosen
    return ModelPackage(path=pkg.path, model=model, spec=pkg.spec, meta=meta)


# ----------------------------------------------------------------------------- loads


@dataclass
class _ResolvedLoads:
    ext: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, bool]]
    tau_coord: np.ndarray  # over all coordinates
    mus_tids: np.ndarray
    mus_force: np.ndarray
    act: np.ndarray | None  # full act vector or None
    bal_coord: int
    bal_tids: np.ndarray
    bal_w: np.ndarray
    bal_gravity: bool
    gravity: bool
    all_tids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    bal_label: str = ""  # "coordinate (muscles)" of the balance group, for messages


def _resolve(ctx: _Context, loads: Loads) -> _ResolvedLoads:
    return _resolve_on(ctx.model, ctx.muscles, ctx.cmap, loads)


def _resolve_on(m, muscles: Mapping[str, Any], cmap, loads: Loads) -> _ResolvedLoads:
    ext = []
    for ld in loads.external:
        bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, ld.body)
        if bid < 0:
            raise ModelError(f"load on unknown body {ld.body!r}")
        if ld.frame not in ("body", "world"):
            raise ModelError(f"load frame must be 'body' or 'world', found {ld.frame!r}")
        vecs = []
        for what, v in (("force", ld.force), ("torque", ld.torque), ("point", ld.point)):
            a = np.asarray(v, float).reshape(-1)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ModelError(f"load on {ld.body!r}: {what} must be 3 finite numbers, found {v!r}")
            vecs.append(a)
        ext.append((bid, vecs[0], vecs[1], vecs[2], ld.frame == "body"))
    tau = np.zeros(len(cmap.coordinates) if cmap is not None else 0)
    for n, v in dict(loads.coordinate_forces).items():
        tau[cmap.index(n)] += float(v)

    def tendon_of(name: str) -> int:
        mm = muscles.get(name)
        tname = mm["tendon"] if mm else name
        tid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, tname)
        if tid < 0:
            raise ModelError(f"unknown muscle {name!r}")
        return tid

    mf = dict(loads.muscle_forces)
    mus_tids = np.array([tendon_of(n) for n in mf], int)
    mus_force = np.array([float(v) for v in mf.values()])
    if np.any(~np.isfinite(mus_force)):
        raise ModelError(f"muscle forces must be finite, found {mf}")
    act = None
    if loads.activations is not None:
        act = np.zeros(m.na)
        for n, a in dict(loads.activations).items():
            mm = muscles.get(n)
            aid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, mm["actuator"] if mm else n)
            if aid < 0 or m.actuator_actadr[aid] < 0:
                raise ModelError(f"no muscle actuator with activation named {n!r}")
            act[m.actuator_actadr[aid]] = float(np.clip(a, 0.0, 1.0))
    bal_coord, bal_tids, bal_w, bal_grav = -1, np.zeros(0, int), np.zeros(0), True
    if loads.balance is not None:
        b = loads.balance
        bal_coord = cmap.index(b.coordinate)
        if not b.muscles:
            raise ModelError("muscle balance needs at least one muscle")
        bal_tids = np.array([tendon_of(n) for n in b.muscles], int)
        fmax = np.array([float(muscles[n]["max_isometric_force"]) if n in muscles else 1.0
                         for n in b.muscles])
        bal_w = fmax / fmax.sum()
        bal_grav = b.include_gravity
    label = (f"{loads.balance.coordinate!r} (muscles {list(loads.balance.muscles)})"
             if loads.balance is not None else "")
    return _ResolvedLoads(ext, tau, mus_tids, mus_force, act, bal_coord, bal_tids, bal_w, bal_grav,
                          loads.gravity, np.unique(np.concatenate([mus_tids, bal_tids])).astype(int),
                          label)


def _tendon_rows(m, d, tids: np.ndarray) -> np.ndarray:
    """Rows ``tids`` of the tendon Jacobian (ntendon, nv) as a dense array (other rows 0)."""
    out = np.zeros((m.ntendon, m.nv))
    for t in tids:
        a, n = m.ten_J_rowadr[t], m.ten_J_rownnz[t]
        out[t, m.ten_J_colind[a : a + n]] = d.ten_J[a : a + n]
    return out


def _applied(ctx: _Context | None, m, d, rl: _ResolvedLoads, jmap: np.ndarray) -> tuple[np.ndarray, float]:
    """qfrc of the loads at the current kinematics of ``d`` (after mj_inverse/mj_kinematics)."""
    q = np.zeros(m.nv)
    for bid, f, t, p, local in rl.ext:
        if local:
            R = d.xmat[bid].reshape(3, 3)
            fw, tw, pw = R @ f, R @ t, d.xpos[bid] + R @ p
        else:
            fw, tw, pw = f, t, p
        mujoco.mj_applyFT(m, d, fw, tw, pw, bid, q)
    bal = 0.0
    if len(rl.mus_tids) or rl.bal_coord >= 0:
        tj = _tendon_rows(m, d, rl.all_tids)
        if len(rl.mus_tids):
            q -= tj[rl.mus_tids].T @ rl.mus_force
        if rl.bal_coord >= 0:
            col = jmap[:, rl.bal_coord]
            need = col @ q + rl.tau_coord[rl.bal_coord]
            if rl.bal_gravity and rl.gravity:
                need -= col @ d.qfrc_bias
            arm = rl.bal_w @ (tj[rl.bal_tids] @ col)
            if not abs(arm) > BALANCE_MIN_ARM:
                raise ModelError(
                    f"muscle balance of {rl.bal_label}: the muscles do not cross the coordinate "
                    f"(weighted moment arm {arm:.3g} m or m/rad, expected |arm| > "
                    f"{BALANCE_MIN_ARM:g}); their tendon length does not depend on it, e.g. "
                    "muscles inserting on a free patella: balance a coordinate they span or "
                    "give muscle_forces instead")
            bal = max(0.0, need / arm)
            q -= tj[rl.bal_tids].T @ (rl.bal_w * bal)
    if rl.act is not None and m.na:
        d.act[:] = rl.act
        d.ctrl[:] = 0.0
        mujoco.mj_fwdActuation(m, d)
        q += d.qfrc_actuator
    return q, bal


def _set_qpos(ctx: _Context, d, coords: np.ndarray) -> None:
    fast = ctx.fast
    if fast is not None and fast[0] is not None and np.array_equal(coords[fast[1]], fast[2]):
        # only carrier coordinates changed since the cached base: write them directly
        d.qpos[:] = fast[0]
        d.qpos[ctx.sec_adr] = coords[ctx.sec]
    else:
        d.qpos[:] = ctx.cmap.qpos(coords)
    d.qvel[:] = 0.0
    d.qacc[:] = 0.0


def _set_fast_base(ctx: _Context, base: np.ndarray) -> None:
    if ctx.sec_adr is None:
        ctx.fast = None
        return
    other = np.setdiff1d(np.arange(len(base)), ctx.sec)
    ctx.fast = (ctx.cmap.qpos(base), other, base[other].copy())


def _inverse(ctx: _Context, m, d) -> None:
    """mj_inverse at the state of ``d``; on the culled model, re-probe when the probe expired."""
    mujoco.mj_inverse(m, d)
    if m is ctx.model and ctx.cull is not None:
        state = _cull_update(ctx.cull, m, d)
        if state == "probe":
            _probe(ctx.cull, m, d)
        if state != "ok":
            mujoco.mj_inverse(m, d)


def _residual_on(ctx, m, d, coords, rl, jmap) -> tuple[np.ndarray, float]:
    work.tick()
    _set_qpos(ctx, d, coords)
    _inverse(ctx, m, d)
    qa, bal = _applied(ctx, m, d, rl, jmap)
    if ctx.ef is not None and m is ctx.model:
        from readysim_mj.knee.ef_forces import ef_generalized

        qa = qa + ef_generalized(ctx.ef, m, d)
    tau = jmap.T @ (d.qfrc_inverse - qa) - rl.tau_coord
    return tau[ctx.sec], bal


def _with_gravity(ctx: _Context, on: bool) -> None:
    bit = int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
    for m in {id(x): x for x in (ctx.model, ctx.model_nc, ctx.model_full) if x is not None}.values():
        if on:
            m.opt.disableflags &= ~bit
        else:
            m.opt.disableflags |= bit


def _contact_stiffness(ctx: _Context, jmap_s: np.ndarray) -> np.ndarray:
    """K_c = J_c^T diag(-df/dd) J_c over the active contact rows (after mj_inverse)."""
    m, d = ctx.model, ctx.data
    n = d.nefc
    ns = jmap_s.shape[1]
    if n == 0:
        return np.zeros((ns, ns))
    types = d.efc_type[:n]
    rows = np.flatnonzero(np.isin(types, ctx.contact_types) & (d.efc_force[:n] > 0))
    if len(rows) == 0:
        return np.zeros((ns, ns))
    if mujoco.mj_isSparse(m):
        J = np.zeros((n, m.nv))
        mujoco.mju_sparse2dense(J, d.efc_J, d.efc_J_rownnz, d.efc_J_rowadr, d.efc_J_colind)
        J = J[rows]
    else:
        J = np.asarray(d.efc_J[: n * m.nv]).reshape(n, m.nv)[rows]
    kbip = d.efc_KBIP[rows]
    k, imp, impp = kbip[:, 0], kbip[:, 2], kbip[:, 3]
    dist = d.efc_pos[rows] - d.efc_margin[rows]
    one = np.maximum(1.0 - imp, 1e-12)
    # f = -D k imp d with D = imp / ((1 - imp) A): df/dd = -k D (imp + d (2 - imp) / (1 - imp) imp')
    dfdd = -k * d.efc_D[rows] * (imp + dist * (2.0 - imp) / one * impp)
    Js = J @ jmap_s
    return Js.T @ (Js * (-dfdd)[:, None])


def load_forces(model, data, loads: Loads) -> np.ndarray:
    """qfrc [nv] of ``loads``' body loads, generalized coordinate forces are excluded, and
    muscle tensions (``muscle_forces``, by muscle or tendon name) at the kinematics of
    ``data`` (after mj_fwdPosition or mj_inverse); no balance group, no activations."""
    if loads.balance is not None or loads.activations is not None:
        raise ModelError("load_forces takes body loads and muscle forces only (no balance, no activations)")
    rl = _resolve_on(model, {}, None, Loads(external=loads.external, muscle_forces=loads.muscle_forces))
    return _applied(None, model, data, rl, np.zeros((model.nv, 0)))[0]


def evaluate_residual(pkg, coords: Mapping[str, float] | np.ndarray, loads: Loads | None = None,
                      contact: str = "auto") -> np.ndarray:
    """r (secondary coordinates' order) at the full coordinate vector/dict ``coords``;
    contact: the contact law, as in :func:`solve_secondary`."""
    ctx = _context(pkg, contact)
    loads = loads or Loads()
    rl = _resolve(ctx, loads)
    _with_gravity(ctx, loads.gravity)
    c = ctx.cmap.as_vector(coords)
    jmap = ctx.cmap.jacobian(c)
    return _residual_on(ctx, ctx.model, ctx.data, c, rl, jmap)[0]


# ----------------------------------------------------------------------------- reporting


def _pair_sides(ctx: _Context, p: Mapping[str, Any]) -> tuple[set[int], set[int], int]:
    """(target-side geom ids, casting-side geom ids, reference body id) of a contact pair.

    Two forms of ``meta['contact']['pairs']`` entries: converted packages name contact meshes
    ("target", "casting": every geom of those meshes), the built-in default model names two
    primitive geoms ("geoms": [target geom, casting geom]). The reference body is the casting
    side's (tibia, patella)."""
    m = ctx.model
    name = p.get("name", "?")
    if "target" in p and "casting" in p:
        idx = {n: i for i, n in enumerate(ctx.mesh_names)}
        a, b = idx.get(p["target"], -1), idx.get(p["casting"], -1)
        ga = {int(g) for g in np.flatnonzero(ctx.geom_mesh == a)} if a >= 0 else set()
        gb = {int(g) for g in np.flatnonzero(ctx.geom_mesh == b)} if b >= 0 else set()
        return ga, gb, (ctx.mesh_body[b] if b >= 0 else 0)
    geoms = p.get("geoms")
    if not isinstance(geoms, (list, tuple)) or len(geoms) != 2:
        raise ModelError(f"contact pair {name!r}: expected 'target' and 'casting' mesh names or "
                         f"'geoms' [target geom, casting geom], found keys {sorted(p)}")
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, str(g)) for g in geoms]
    for g, i in zip(geoms, ids, strict=True):
        if i < 0:
            raise ModelError(f"contact pair {name!r}: geom {g!r} is not in the model")
    return {ids[0]}, {ids[1]}, int(m.geom_bodyid[ids[1]])


def _ef_contact_forces(ctx: _Context) -> dict[str, ContactForce]:
    from readysim_mj.knee.ef_forces import pair_loads

    out = {}
    for name, v in pair_loads(ctx.ef, ctx.data).items():
        out[name] = ContactForce(name, v["body"], v["total"], float(np.linalg.norm(v["total"])),
                                 v["medial"], v["lateral"], v["cop"], v["area"], v["n"])
    return out


def _contacts(ctx: _Context) -> dict[str, ContactForce]:
    if ctx.ef is not None:
        return _ef_contact_forces(ctx)
    m, d = ctx.model, ctx.data
    out = {}
    res = np.zeros(6)
    sides = {str(p["name"]): _pair_sides(ctx, p) for p in ctx.contact_pairs}
    per_pair: dict[str, list] = {n: [] for n in sides}
    for i in range(d.ncon):
        c = d.contact[i]
        if c.efc_address < 0:
            continue
        g1, g2 = int(c.geom1), int(c.geom2)
        hit = None
        for pname, (ga, gb, _) in sides.items():
            if g1 in ga and g2 in gb:
                hit = (pname, True)
            elif g2 in ga and g1 in gb:
                hit = (pname, False)
            if hit is not None:
                break
        if hit is None:
            continue
        mujoco.mj_contactForce(m, d, i, res)
        fn = float(res[0])
        if fn <= 0:
            continue
        normal = np.array(c.frame[:3])
        ref_is_2 = hit[1]
        # MuJoCo's normal points from geom1 to geom2 and pushes geom2 along it
        fvec = fn * normal if ref_is_2 else -fn * normal
        piece = g2 if ref_is_2 else g1
        per_pair[hit[0]].append((fvec, fn, np.array(c.pos), piece))
    for name, (_, _, bid) in sides.items():
        bname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, bid) or ""
        R = d.xmat[bid].reshape(3, 3)
        x0 = d.xpos[bid]
        items = per_pair[name]
        if not items:
            out[name] = ContactForce(name, bname, np.zeros(3), 0.0, 0.0, 0.0, np.full(3, np.nan), 0.0, 0)
            continue
        fv = np.array([it[0] for it in items])
        fnv = np.array([it[1] for it in items])
        pos = np.array([it[2] for it in items])
        medial, lateral, cop = side_loads((pos - x0) @ R, fnv, bname)
        total = fv.sum(axis=0)
        pieces = sorted({it[3] for it in items})
        out[name] = ContactForce(
            name, bname, total, float(np.linalg.norm(total)), medial, lateral, cop,
            float(ctx.piece_area[pieces].sum()), len(items),
        )
    return out


# ----------------------------------------------------------------------------- solver


def _primary_vector(ctx: _Context, pkg, primary_pose) -> np.ndarray:
    if isinstance(primary_pose, Mapping):
        for k in primary_pose:
            ctx.cmap.index(k)
        return ctx.cmap.as_vector(dict(primary_pose))
    v = np.asarray(primary_pose, float)
    if v.shape != (len(ctx.cmap.coordinates),):
        raise ModelError(
            f"primary_pose must be a dict of coordinates or a vector of {len(ctx.cmap.coordinates)}, "
            f"found shape {v.shape}"
        )
    return v.copy()


def _init_vector(ctx: _Context, base: np.ndarray, init) -> np.ndarray:
    if init is None:
        return base[ctx.sec].copy()
    if isinstance(init, Equilibrium):
        if init.secondary_names == ctx.sec_names:
            return np.asarray(init.secondary, float).copy()
        return _init_vector(ctx, base, dict(zip(init.secondary_names, init.secondary, strict=True)))
    if isinstance(init, Mapping):
        x = base[ctx.sec].copy()
        for k, v in init.items():
            if k in ctx.sec_names:
                x[ctx.sec_names.index(k)] = float(v)
        return x
    x = np.asarray(init, float).reshape(-1)
    if x.shape == (len(ctx.cmap.coordinates),):
        return x[ctx.sec].copy()
    if x.shape != (len(ctx.sec),):
        raise ModelError(f"init must have {len(ctx.sec)} secondary values, found {x.shape}")
    return x.copy()


def solve_secondary(
    package,
    primary_pose: Mapping[str, float] | np.ndarray | None,
    loads: Loads | None = None,
    init: Equilibrium | Mapping[str, float] | np.ndarray | None = None,
    *,
    tol_force: float = DEFAULT_TOL_FORCE,
    tol_torque: float = DEFAULT_TOL_TORQUE,
    max_iter: int = 100,
    jacobian: str = "auto",
    max_step: float = 0.005,
    x_tol: float = 1e-10,
    max_restarts: int = 3,
    restart_scale: float = 2e-5,
    contact: str = "auto",
) -> Equilibrium:
    """Secondary coordinates in quasi-static equilibrium at ``primary_pose`` under ``loads``.

    package: a ModelPackage or a ``ModelView``. primary_pose: coordinate values (dict, the
    rest at their defaults, or a full vector); the secondary entries of a full vector are
    ignored unless ``init`` is None, where they are the starting guess. init: a neighbour's
    Equilibrium, a dict or vector of the secondary coordinates. Tolerances: tol_force [N]
    on translational, tol_torque [N m] on rotational residuals (defaults 0.1 N, 0.01 N m).
    jacobian: "auto" (contact analytic + the rest by cheap finite differences, full finite
    differences with Broyden updates where that model fails) or "fd". max_step: the longest
    step [m; rad x LENGTH_SCALE]. x_tol: a step shorter than this [m] ends the solve as
    stalled. A stalled solve restarts up to ``max_restarts`` times from the best point
    perturbed by ``restart_scale`` [m; rad x LENGTH_SCALE] (seeded: deterministic).
    contact: the cartilage contact law the residual balances: "ef" the elastic foundation
    of the contact meshes (smooth, see :mod:`readysim_mj.knee.ef_forces`; on pairs of
    primitive geoms, their triangulated faces on layers matched to the pairs' stiffness:
    ``ef_forces.primitive_layer``), "mujoco"
    MuJoCo's soft contact of the model's pairs, "auto" (default) "ef" where every pair
    names two readable contact meshes, else "mujoco" (primitive geoms: already smooth).
    Returns ``converged=False`` with a reason when it does not converge; raises
    SolverError when the loads pull the joint apart (a coordinate driven to its range limit
    with the residual unbalanced) or the model gives non-finite forces.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    if jacobian not in ("auto", "fd"):
        raise ModelError(f"jacobian must be 'auto' or 'fd', found {jacobian!r}")
    if not (tol_force > 0 and tol_torque > 0):
        raise ModelError(f"tolerances must be positive, found {tol_force}, {tol_torque}")
    loads = loads or Loads()
    ctx = _context(package, contact)
    base = _primary_vector(ctx, package, {} if primary_pose is None else primary_pose)
    rl = _resolve(ctx, loads)
    _with_gravity(ctx, loads.gravity)
    jmap = ctx.cmap.jacobian(base)
    jmap_s = jmap[:, ctx.sec]
    ns = len(ctx.sec)
    _set_fast_base(ctx, base)
    span = ctx.upper - ctx.lower
    lo = ctx.lower + 1e-9 * np.maximum(span, 1.0)
    hi = ctx.upper - 1e-9 * np.maximum(span, 1.0)
    x = np.clip(_init_vector(ctx, base, init), lo, hi)
    scale_r = np.where(ctx.rot, 1.0 / LENGTH_SCALE, 1.0)  # residual -> N
    scale_x = np.where(ctx.rot, LENGTH_SCALE, 1.0)  # step -> m
    tol = np.where(ctx.rot, tol_torque, tol_force)
    def _all_probes() -> int:
        if ctx.ef is not None:
            return sum(p.probes for p in ctx.ef.pairs)
        return ctx.cull.probes if ctx.cull is not None else 0

    probes0 = _all_probes()
    n_eval = 0
    at: list = [None]  # the secondary vector ctx.data holds

    def full(xs: np.ndarray) -> np.ndarray:
        c = base.copy()
        c[ctx.sec] = xs
        return c

    def res(xs: np.ndarray) -> tuple[np.ndarray, float]:
        nonlocal n_eval
        n_eval += 1
        r_, b_ = _residual_on(ctx, ctx.model, ctx.data, full(xs), rl, jmap)
        at[0] = xs.copy()
        return r_, b_

    def res_nc(xs: np.ndarray) -> np.ndarray:
        return _residual_on(ctx, ctx.model_nc, ctx.data_nc, full(xs), rl, jmap)[0]

    def fd_columns(fun, xs: np.ndarray, f0: np.ndarray) -> np.ndarray:
        J = np.zeros((ns, ns))
        for j in range(ns):
            xp = xs.copy()
            h = _FD_STEP if xp[j] + _FD_STEP <= hi[j] else -_FD_STEP
            xp[j] += h
            J[:, j] = (fun(xp) - f0) / h
        return J

    jnc: list = [None, None]  # contact-free Jacobian and where it was formed

    def jac_auto(xs: np.ndarray) -> np.ndarray:
        if at[0] is None or not np.array_equal(at[0], xs):
            res(xs)
        if ctx.ef is not None:
            from readysim_mj.knee.ef_forces import ef_stiffness

            Kc = -ef_stiffness(ctx.ef, ctx.model, ctx.data_k,
                               lambda dd, xv: _set_qpos(ctx, dd, full(xv)), xs, jmap_s)
        else:
            Kc = _contact_stiffness(ctx, jmap_s)  # from the data at xs
        # the contact-free part varies slowly: formed once per solve, again after 1 mm of travel
        if jnc[0] is None or float(np.linalg.norm((xs - jnc[1]) * scale_x)) > 0.001:
            jnc[0], jnc[1] = fd_columns(res_nc, xs, res_nc(xs)), xs.copy()
        return jnc[0] + Kc

    def jac_fd(xs: np.ndarray, r0: np.ndarray) -> np.ndarray:
        if ctx.ef is not None:
            # the elastic foundation's frozen-plane stiffness is the contact's own tangent
            # (exact but for triangles entering or leaving contact): a fresh contact-free
            # part beside it costs ~1 ms, full differences ~11 contact evaluations (~0.3 s)
            jnc[0] = None
            return jac_auto(xs)
        J = fd_columns(lambda xp: res(xp)[0], xs, r0)
        return J

    def merit(r_: np.ndarray) -> float:
        return 0.5 * float(np.sum((r_ * scale_r) ** 2))

    def lm(x, r, phi, bal, budget: int, history: list, jac_mode: str):
        """Levenberg-Marquardt from x; returns (x, r, phi, bal, converged, reason, iterations, J)."""
        mode = jac_mode  # "auto": analytic contact; "fd": finite differences (+ Broyden)
        J = None
        J_last = None
        broyden = False  # J is an FD Jacobian carried forward by Broyden updates
        lam, nu = 1e-6, 2.0
        it = 0
        phis = [phi]
        while it < budget:
            it += 1
            fresh = J is None
            if J is None:
                J = jac_auto(x) if mode == "auto" else jac_fd(x, r)
                broyden = mode == "fd"
                lam, nu = 1e-6, 2.0
            J_last = J
            Js = (J * scale_r[:, None]) / scale_x[None, :]
            g = r * scale_r
            A = Js.T @ Js
            b = Js.T @ g
            dA = np.maximum(np.diag(A), 1e-12 * max(float(np.max(np.diag(A))), 1e-30))
            accepted = False
            for _trial in range(10):
                try:
                    dz = -np.linalg.solve(A + lam * np.diag(dA), b)
                except np.linalg.LinAlgError:
                    dz = -np.linalg.lstsq(A + lam * np.diag(dA), b, rcond=None)[0]
                nz = float(np.linalg.norm(dz))
                if nz > max_step:
                    dz *= max_step / nz
                xn = np.clip(x + dz / scale_x, lo, hi)
                dzr = (xn - x) * scale_x
                rn, bn = res(xn)
                if np.all(np.isfinite(rn)):
                    phin = merit(rn)
                    if phin < phi:
                        pred = phi - 0.5 * float(np.sum((g + Js @ dzr) ** 2))
                        rho = (phi - phin) / pred if pred > 0 else 0.0
                        lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3) if rho > 0 else 2.0
                        nu = 2.0
                        accepted = True
                        break
                lam *= nu
                nu *= 2.0
            if not accepted:
                if not fresh or mode == "auto":
                    # a stale or model Jacobian: retry from x with full finite differences
                    mode = "fd"
                    J = None
                    continue
                return x, r, phi, bal, False, "stalled: no step reduces the residual", it, J_last
            step = float(np.linalg.norm(dzr))
            if broyden:
                sx = xn - x
                J = J + np.outer((rn - r) - J @ sx, sx) / float(sx @ sx)
            else:
                J = None
            x, r, phi, bal = xn, rn, phin, bn
            phis.append(phi if step < 0.99 * max_step else np.inf)  # a capped step is progress
            history.append(float(np.max(np.abs(r) / tol)))
            if bool(np.all(np.abs(r) <= tol)):
                return x, r, phi, bal, True, "converged", it, J_last
            if step < x_tol:
                return x, r, phi, bal, False, f"stalled: step below {x_tol:g} m", it, J_last
            if len(phis) > 6 and np.all(np.isfinite(phis[-7:])) and phis[-1] > 0.98 * phis[-7]:
                if mode == "fd":
                    return x, r, phi, bal, False, "stalled: under 2% progress in 6 iterations", it, J_last
                mode, J, phis = "fd", None, [phi]  # the contact model misleads: finite differences
        return x, r, phi, bal, False, f"no convergence in {max_iter} iterations", it, J_last

    r, bal = res(x)
    if not np.all(np.isfinite(r)):
        raise SolverError("the model gives non-finite generalized forces at the initial guess")
    phi = merit(r)
    history = [float(np.max(np.abs(r) / tol))]
    converged = bool(np.all(np.abs(r) <= tol))
    reason = "converged" if converged else ""
    it = 0
    J_last = None
    if not converged:
        x, r, phi, bal, converged, reason, it, J_last = lm(x, r, phi, bal, max_iter, history, jacobian)
    # a stall at a discontinuity of the contact force (a contact normal switching between two
    # faces of a convex piece): restart from small perturbations of the best point
    rng = np.random.default_rng(0)
    restarts = 0
    while not converged and reason.startswith("stalled") and restarts < max_restarts and it < max_iter:
        restarts += 1
        xp = np.clip(x + rng.standard_normal(ns) * restart_scale / scale_x, lo, hi)
        rp, bp = res(xp)
        if not np.all(np.isfinite(rp)):
            continue
        out = lm(xp, rp, merit(rp), bp, max_iter - it, history, jacobian)
        it += out[6]
        if out[4] or out[2] < phi:
            x, r, phi, bal, converged, reason = out[:6]
            J_last = out[7] if out[7] is not None else J_last
    if restarts and not converged:
        reason += f" ({restarts} perturbed restarts)"
    elif restarts:
        reason = f"converged after {restarts} perturbed restart{'s' if restarts > 1 else ''}"
    at_limit = (x <= lo + 1e-6 * np.maximum(span, 1.0)) | (x >= hi - 1e-6 * np.maximum(span, 1.0))
    if not converged and np.any(at_limit & (np.abs(r) > tol)):
        names = [ctx.sec_names[i] for i in np.flatnonzero(at_limit & (np.abs(r) > tol))]
        raise SolverError(
            f"the loads pull the joint apart: {', '.join(names)} reached the coordinate range limit "
            f"with the generalized forces unbalanced (|r| up to {np.max(np.abs(r)):.3g}); "
            f"expected an equilibrium inside the ranges"
        )
    if not np.all(np.isfinite(x)):
        raise SolverError("the solver produced non-finite coordinates")
    if at[0] is None or not np.array_equal(at[0], x):
        r, bal = res(x)
    coords = full(x)
    lig_force = np.zeros(len(ctx.lig_names))
    lig_strain = np.zeros(len(ctx.lig_names))
    if len(ctx.lig_names):
        from readysim_mj.knee.ligaments import ligament_forces, ligament_lengths

        lig_force = ligament_forces(ctx.model, ctx.data, ctx.lig_ids)
        lig_strain = ligament_lengths(ctx.model, ctx.data, ctx.lig_ids) / ctx.lig_l0 - 1.0
    cull = ctx.cull
    return Equilibrium(
        coordinate_names=tuple(ctx.cmap.coordinates),
        coordinates=coords,
        secondary_names=ctx.sec_names,
        secondary=x.copy(),
        ligament_names=ctx.lig_names,
        ligament_force=lig_force,
        ligament_strain=lig_strain,
        contacts=_contacts(ctx),
        residual=r.copy(),
        residual_norm=float(np.max(np.abs(r) / tol)),
        balance_force=float(bal),
        iterations=it,
        evaluations=n_eval,
        converged=converged,
        reason=reason,
        wall_s=time.perf_counter() - t0,
        history=tuple(history),
        tol_force=float(tol_force),
        tol_torque=float(tol_torque),
        jacobian=None if J_last is None else np.array(J_last, float),
        active_pairs=(sum(len(p.near) for p in ctx.ef.pairs if p.near is not None) if ctx.ef is not None
                      else cull.n_active if cull is not None else int(ctx.model.npair)),
        probes=_all_probes() - probes0,
        cpu_s=time.process_time() - c0,
        contact_model=ctx.contact_model,
        contact_note=ctx.contact_note,
    )


# ----------------------------------------------------------------------------- simulation


@dataclass(frozen=True)
class SimulationSettle:
    """Damped forward simulation to equilibrium: coordinates reached, residual history.

    converged: the static residual fell below the tolerances; steps, sim_time [s];
    wall_s: wall time of the simulation steps only (residual checks excluded).
    """

    secondary_names: tuple[str, ...]
    secondary: np.ndarray
    residual: np.ndarray
    converged: bool
    steps: int
    sim_time: float
    wall_s: float


def solve_continued(solve_at: Any, start: np.ndarray, *, step: float = 0.25,
                    min_step: float = 1.0 / 32, grow: float = 1.5) -> Equilibrium | None:
    """Load continuation: ``solve_at(s, init, last)`` solves the equilibrium at the homotopy
    parameter s in (0, 1] (s = 1: the target loads; ``last`` True for that final solve, whose
    options the caller may keep stricter) from ``init``; s rises from 0 in steps of ``step``,
    grown by ``grow`` after a converged solve and halved after a failed one (or a ReadySimError,
    e.g. a coordinate pulled to its range limit), each solve started at the last converged
    one's secondary coordinates (``start`` at s = 0, the state the caller knows to be in
    equilibrium there). Returns the converged Equilibrium at s = 1, or None once the step falls
    below ``min_step``: where the equilibrium branch the start lies on ends, no result."""
    from readysim_mj.errors import ReadySimError

    s, ds, x = 0.0, float(step), np.asarray(start, float)
    while ds >= min_step:
        s1 = min(1.0, s + ds)
        try:
            eq = solve_at(s1, x, s1 >= 1.0)
        except ReadySimError:
            eq = None
        if eq is not None and eq.converged:
            if s1 >= 1.0:
                return eq
            s, x, ds = s1, np.asarray(eq.secondary, float), grow * ds
        else:
            ds *= 0.5
    return None


def settle_by_simulation(
    package,
    primary_pose: Mapping[str, float] | np.ndarray | None,
    loads: Loads | None = None,
    init: Equilibrium | Mapping[str, float] | np.ndarray | None = None,
    *,
    tol_force: float = DEFAULT_TOL_FORCE,
    tol_torque: float = DEFAULT_TOL_TORQUE,
    damping_translation: float = 20.0,
    damping_rotation: float = 0.05,
    timestep: float = 0.0005,
    max_time: float = 3.0,
    check_every: int = 20,
) -> SimulationSettle:
    """Settle the secondary coordinates by forward dynamics in MuJoCo (implicitfast).

    Joint damping [N s/m, N m s/rad] on the secondary dofs; primary coordinates reset to
    ``primary_pose`` with zero velocity after every step; loads applied as qfrc_applied,
    recomputed from the current kinematics each step (between mj_step1 and mj_step2). The
    explicit pairs are culled as in ``solve_secondary`` (re-probed when a body has moved by
    0.8 x CULL_DISTANCE), so both pay the same per-collision cost. Converged: the static
    residual within tol_force [N] / tol_torque [N m], checked every ``check_every`` steps.
    """
    loads = loads or Loads()
    ctx = _context(package, "mujoco")  # the simulation integrates MuJoCo's contact
    base = _primary_vector(ctx, package, {} if primary_pose is None else primary_pose)
    rl = _resolve(ctx, loads)
    _with_gravity(ctx, loads.gravity)
    jmap = ctx.cmap.jacobian(base)
    m = copy.deepcopy(ctx.model)
    cull = None
    if ctx.cull is not None and ctx.cull.full is not None:
        cull = _make_slot_cull(ctx.model_full, m, ctx.cull.distance)
    elif ctx.cull is not None:
        m.pair_margin[:] = ctx.cull.margin0
        cull = _make_cull(m, ctx.cull.distance)
    m.opt.timestep = timestep
    m.opt.integrator = int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)
    sec_adr = np.flatnonzero(np.any(jmap[:, ctx.sec] != 0, axis=1))
    prim_adr = np.setdiff1d(np.arange(m.nv), sec_adr)
    for a in sec_adr:
        col = int(np.flatnonzero(jmap[a, ctx.sec])[0])
        m.dof_damping[a] = damping_rotation if ctx.rot[col] else damping_translation
    d = mujoco.MjData(m)
    x = np.clip(_init_vector(ctx, base, init), ctx.lower, ctx.upper)
    c = base.copy()
    c[ctx.sec] = x
    d.qpos[:] = ctx.cmap.qpos(c)
    q_prim = d.qpos[prim_adr].copy()
    d.qvel[:] = 0.0
    if cull is not None:
        mujoco.mj_kinematics(m, d)
        _probe(cull, m, d)
    tol = np.where(ctx.rot, tol_torque, tol_force)
    wall = 0.0
    steps = 0
    n_max = int(np.ceil(max_time / timestep))
    r = np.full(len(ctx.sec), np.inf)
    converged = False
    while steps < n_max:
        t0 = time.perf_counter()
        for _ in range(check_every):
            mujoco.mj_step1(m, d)
            qa, _b = _applied(ctx, m, d, rl, jmap)
            d.qfrc_applied[:] = qa + jmap @ rl.tau_coord
            mujoco.mj_step2(m, d)
            d.qpos[prim_adr] = q_prim
            d.qvel[prim_adr] = 0.0
            steps += 1
            if cull is not None and _cull_update(cull, m, d, 0.8) == "probe":
                mujoco.mj_kinematics(m, d)
                _probe(cull, m, d)
        wall += time.perf_counter() - t0
        if not np.all(np.isfinite(d.qpos)):
            break
        xs = ctx.cmap.coords_from_qpos(d.qpos)[ctx.sec]
        c[ctx.sec] = xs
        r = _residual_on(ctx, ctx.model, ctx.data, c, rl, jmap)[0]
        if np.all(np.abs(r) <= tol):
            converged = True
            break
    xs = ctx.cmap.coords_from_qpos(d.qpos)[ctx.sec]
    return SimulationSettle(ctx.sec_names, xs, r, converged, steps, steps * timestep, wall)
