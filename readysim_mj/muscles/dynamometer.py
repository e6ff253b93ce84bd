"""The dissertation's chapter 3 dynamometer protocol: maximum isometric knee extension and flexion.

Protocol (3.3.4-3.3.7): seated, hip flexion fixed at 60 deg, knee at fixed flexion angles
(5 to 120 deg), no gravity, activations uniform per group: agonists 1.0, antagonists 0.05,
gastrocnemii 0.05 in extension and 0.30 in flexion (Gravel et al. 1987). Groups (3.3.3):
extensors RF, VM, VL, VI (every unit of them), flexors SM, ST, BFS, BFL; other muscles of the
package carry no force in this protocol. Passive flexion (3.3.5): all three groups at 0.05.

Muscle forces: the Hill reference (:func:`readysim_mj.muscles.hill.hill_force`, each muscle's
tendon as the package says: compliant unless ``ignore_tendon_compliance``) at the
musculotendon length L_i (the MuJoCo tendon's length) of the pose, at zero speed.

Two knees:

- ``"prescribed"`` (3.3.7): the secondary coordinates s follow the passive-flexion path s_p(theta)
  (solved once per package and Hill parameters with
  :func:`readysim_mj.knee.equilibrium.solve_secondary` under the passive activations, 0 to 130
  deg in 5 deg steps, a degree-5 least-squares polynomial in theta through them). The knee is then a
  one-degree-of-freedom joint and, by virtual work, the torque the muscles produce about knee
  flexion is tau = sum_i F_i r_i with r_i = -dL_i/dtheta the tendon excursion along the path
  (chain-ruled through the coupled secondary coordinates: dL/dtheta = J_L (e_flex + ds_p/dtheta)).
- ``"deformable"`` (3.3.6): a strap at the distal tibia (90% of the way from the knee joint
  centre to the ankle centre, pushing perpendicular to the shank in the flexion plane) holds
  the flexion angle; the secondary coordinates (all but internal-external rotation, which is
  held at its passive-flexion value as in the dissertation, unless ``fix_rotation=False``)
  settle under the muscle forces, ligaments, contact and the strap force. Force <-> pose is
  iterated to a fixed point: F = Hill(L(q_k)); strap force S_k from the knee-flexion balance at
  q_k (linear in S); q_{k+1} = solve_secondary(F, S_k). The torque is the strap's moment about
  the knee flexion axis through the knee joint centre, S x arm, which equals the generalised
  force the strap applies to the knee flexion coordinate (both are computed; their agreement
  is a test). Moment arms there are the tendon excursions along the quasi-static path at
  fixed loads: ds/dtheta = -J_s^-1 dr/dtheta from the solver's Jacobian.

Sign convention: knee flexion positive; ``torque_nm`` is the magnitude in the task's direction
(extension task: the extending torque; flexion task: the flexing torque; negative only if the
muscles turn the other way). ``moment_arm_m`` = -dL/dtheta (positive for a knee flexor).
"""

from __future__ import annotations

import copy
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import mujoco
import numpy as np

from readysim_mj.errors import ModelError, ReadySimError, SolverError

__all__ = [
    "IsometricResult",
    "PassivePath",
    "PROTOCOL_ANGLES_DEG",
    "DEFAULT_HIP_FLEXION_DEG",
    "muscle_groups",
    "protocol_activations",
    "passive_path",
    "isometric_torques",
    "hill_params_for",
    "strap_geometry",
]

#: Angles of the protocol's simulation (3.3.4: 5 to 120 deg; "nine positions", not listed):
#: nine angles spanning the range, the subjects' 15/45/60/75/90 deg among them.
PROTOCOL_ANGLES_DEG = (5.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0, 105.0, 120.0)
DEFAULT_HIP_FLEXION_DEG = 60.0
PASSIVE_GRID_DEG = tuple(float(a) for a in range(0, 135, 5))
PATH_DEGREE = 5  # polynomial degree of the passive path s_p(theta)
STRAP_FRACTION = 0.9  # strap position: fraction of the knee-centre -> ankle-centre distance
PASSIVE_ACTIVATION = 0.05
# load fractions of the continuation when a deformable state's solve stalls (_solve_continued)
CONTINUATION_STEPS = (0.25, 0.5, 0.75)
MAX_CONTINUATIONS = 2  # per state: the fixed point's solves that may use it
FORCE_RTOL = 2e-3  # fixed point: tendon forces settled to force_tol or this fraction of the largest
ANTAGONIST_ACTIVATION = 0.05
GASTROC_ACTIVATION = {"extension": 0.05, "flexion": 0.30}

_GROUP_PATTERNS = {
    "extensor": r"^(recfem|rect_fem|rf|vasmed|vas_med|vm|vaslat|vas_lat|vl|vasint|vas_int|vi)"
                r"(_[a-z]{1,2})?_(?P<side>[rl])$",
    "flexor": r"^(semimem|semiten|bfsh|bflh|bifemsh|bifemlh|bf_sh|bf_lh|sm|st)(_[a-z]{1,2})?"
              r"_(?P<side>[rl])$",
    "gastrocnemius": r"^(gasmed|gaslat|med_gas|lat_gas|gastroc|mg|lg)(_[a-z]{1,2})?_(?P<side>[rl])$",
}

Direction = Literal["extension", "flexion"]
Knee = Literal["prescribed", "deformable"]


@dataclass(frozen=True)
class IsometricResult:
    """Maximum isometric knee torque over flexion angles (one task, one knee).

    flexion_deg (n,) [deg]; torque_nm (n,) [N m], the magnitude in the task's direction
    (see the module docstring); muscle_names (m,), activation (m,); muscle_force_n (n, m) [N]
    tendon tensions; moment_arm_m (n, m) [m] = -dL/dtheta, tendon excursion at the pose (along
    the passive path for the prescribed knee, along the loaded quasi-static path for the
    deformable one); tibia_ap_mm (n,) [mm]: knee_tx (tibia origin along the femur's anterior
    axis, the knee joint's parent frame) minus its passive-flexion value, anterior positive
    (0 for the prescribed knee); converged (n,); secondary_names, secondary (n, ns) [rad, m];
    strap_force_n (n,) [N] (deformable; signed along the strap direction; NaN prescribed);
    strap_arm_m (n,) [m]; iterations (n,) force<->pose iterations; torque_generalized_nm (n,):
    the same torque as the generalised force on the knee flexion coordinate (deformable: the
    strap's; prescribed: sum F r); passive_torque_nm (n,): ligament and contact part of the
    flexion balance (deformable; 0 prescribed), in the task's direction: with the quadriceps
    inserting on the patella this includes what the patellar ligament passes on to the tibia;
    mt_length_m (n, m) [m]: musculotendon lengths at the pose; fiber_length_norm (n, m): the
    Hill fibre length / optimal fibre length there."""

    direction: str
    knee: str
    side: str
    hip_flexion_deg: float
    flexion_deg: np.ndarray
    torque_nm: np.ndarray
    muscle_names: tuple[str, ...]
    activation: np.ndarray
    muscle_force_n: np.ndarray
    moment_arm_m: np.ndarray
    tibia_ap_mm: np.ndarray
    converged: np.ndarray
    secondary_names: tuple[str, ...]
    secondary: np.ndarray
    strap_force_n: np.ndarray
    strap_arm_m: np.ndarray
    iterations: np.ndarray
    torque_generalized_nm: np.ndarray
    passive_torque_nm: np.ndarray
    mt_length_m: np.ndarray
    fiber_length_norm: np.ndarray

    def peak(self) -> tuple[float, float]:
        """(peak torque [N m], its angle [deg]) over the sampled angles."""
        i = int(np.nanargmax(self.torque_nm))
        return float(self.torque_nm[i]), float(self.flexion_deg[i])


@dataclass(frozen=True)
class PassivePath:
    """Passive-flexion secondary kinematics: angles_deg (n,), secondary (n, ns) [rad, m] in
    secondary_names order, converged (n,), at hip flexion hip_flexion_deg, all protocol
    muscles at activation 0.05, no gravity."""

    side: str
    hip_flexion_deg: float
    angles_deg: np.ndarray
    secondary_names: tuple[str, ...]
    secondary: np.ndarray
    converged: np.ndarray

    def at(self, flexion_deg: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, ds/dtheta per rad): a least-squares polynomial in theta (degree PATH_DEGREE)
        through the converged angles, which smooths the solver's tolerance-level noise that an
        interpolating spline would turn into moment-arm wiggles."""
        ok = self.converged & np.all(np.isfinite(self.secondary), axis=1)
        if ok.sum() < 3:
            raise SolverError("passive flexion converged at fewer than 3 angles")
        th = np.radians(self.angles_deg[ok])
        deg = int(min(PATH_DEGREE, ok.sum() - 1))
        coef = np.polynomial.polynomial.polyfit(th, self.secondary[ok], deg)
        x = np.radians(np.asarray(flexion_deg, float))
        val = np.polynomial.polynomial.polyval(x, coef)
        der = np.polynomial.polynomial.polyval(x, np.polynomial.polynomial.polyder(coef))
        return np.moveaxis(val, 0, -1), np.moveaxis(der, 0, -1)


# ----------------------------------------------------------------------------- muscles


def muscle_groups(pkg, side: str | None = None) -> dict[str, str]:
    """Protocol group of each of the package's muscles on ``side``: 'extensor', 'flexor' or
    'gastrocnemius' (others are left out), by name (lenhart2015/gait2392/default names)."""
    side = _side(pkg, side)
    out = {}
    for m in pkg.meta.get("muscles", []):
        n = str(m["name"])
        for g, pat in _GROUP_PATTERNS.items():
            mt = re.match(pat, n)
            if mt and mt.group("side") == side:
                out[n] = g
                break
    return out


def protocol_activations(pkg, direction: str, side: str | None = None) -> dict[str, float]:
    """Activations of the protocol's muscles for ``direction`` ('extension', 'flexion' or
    'passive')."""
    if direction not in ("extension", "flexion", "passive"):
        raise ModelError(f"direction must be 'extension' or 'flexion', found {direction!r}")
    out = {}
    for n, g in muscle_groups(pkg, side).items():
        if direction == "passive":
            out[n] = PASSIVE_ACTIVATION
        elif g == "gastrocnemius":
            out[n] = GASTROC_ACTIVATION[direction]
        elif (g == "extensor") == (direction == "extension"):
            out[n] = 1.0
        else:
            out[n] = ANTAGONIST_ACTIVATION
    return out


def hill_params_for(pkg, names: Sequence[str],
                    hill_overrides: Mapping[str, Mapping[str, float]] | None = None):
    """HillParams of ``names`` from the package metadata, with per-muscle overrides of
    ``max_isometric_force`` / ``tendon_slack_length`` (or any other Hill entry)."""
    from readysim_mj.muscles.fit import hill_params_from_meta

    by = {m["name"]: m for m in pkg.meta.get("muscles", [])}
    missing = [n for n in names if n not in by]
    if missing:
        raise ModelError(f"the package has no muscles {missing}")
    over = dict(hill_overrides or {})
    unknown = [n for n in over if n not in by]
    if unknown:
        raise ModelError(f"hill_overrides name muscles the package lacks: {unknown}")
    entries = []
    for n in names:
        e = dict(by[n])
        for k, v in dict(over.get(n, {})).items():
            if k not in ("max_isometric_force", "tendon_slack_length", "optimal_fiber_length",
                         "pennation_angle_at_optimal", "max_contraction_velocity"):
                raise ModelError(f"hill_overrides[{n!r}] has an unknown entry {k!r}")
            e[k] = float(v)
        entries.append(e)
    return hill_params_from_meta(entries)


def _side(pkg, side: str | None) -> str:
    coords = {c["name"] for c in pkg.meta.get("coordinates", [])}
    if side is None:
        side = "r" if "knee_flex_r" in coords else "l"
    side = str(side).lower().lstrip("_")
    if side not in ("r", "l"):
        raise ModelError(f"side must be 'r' or 'l', found {side!r}")
    if f"knee_flex_{side}" not in coords:
        raise ModelError(f"the package has no coordinate knee_flex_{side}")
    return side


# ----------------------------------------------------------------------------- model plumbing


@dataclass
class _Setup:
    pkg: Any
    view: Any  # ModelView solved (secondaries of the knee)
    model: Any  # own copy, gravity off
    data: Any
    cmap: Any
    side: str
    coords: tuple[str, ...]
    i_flex: int
    i_hip: int
    sec_names: tuple[str, ...]
    sec_idx: np.ndarray
    base: np.ndarray  # full coordinate vector at the protocol's primary pose (knee 0)


_SETUPS: dict[tuple, _Setup] = {}
_PASSIVE: dict[tuple, PassivePath] = {}


def _solver_meta(meta: dict[str, Any], secondary: Sequence[str]) -> dict[str, Any]:
    """Metadata for the solver: coordinates with ``secondary`` as the solved ones; contact
    pairs the solver cannot report on (no target/casting meshes: primitive surfaces) dropped
    from the report (they still collide: they are MJCF pairs)."""
    coords = []
    for c in meta.get("coordinates", []):
        c = dict(c)
        c["role"] = "secondary" if c["name"] in secondary else "primary"
        coords.append(c)
    order = {n: k for k, n in enumerate(secondary)}
    sec = sorted((c for c in coords if c["role"] == "secondary"), key=lambda c: order[c["name"]])
    prim = [c for c in coords if c["role"] != "secondary"]
    out = {k: v for k, v in meta.items() if k not in ("coordinates", "contact")}
    out["coordinates"] = prim + sec
    contact = meta.get("contact")
    if isinstance(contact, dict):
        pairs = [p for p in contact.get("pairs", []) if "target" in p and "casting" in p]
        out["contact"] = {**contact, "pairs": pairs} if pairs else {}
    return out


def _setup(pkg, side: str, hip_deg: float, fix_rotation: bool) -> _Setup:
    from readysim_mj.knee.equilibrium import ModelView

    key = (id(pkg.model), side, round(hip_deg, 9), fix_rotation)
    s = _SETUPS.get(key)
    if s is not None and s.pkg is pkg:
        return s
    cmap = pkg.coordinate_map()
    coords = cmap.coordinates
    sec_all = [c["name"] for c in pkg.meta.get("coordinates", [])
               if c.get("role") == "secondary" and c["name"].endswith(f"_{side}")]
    if not sec_all:
        raise ModelError("the package has no secondary knee coordinates: the dynamometer protocol "
                         "needs a deformable knee (meta['coordinates'][i]['role'] == 'secondary')",
                         pkg.path)
    sec = [n for n in sec_all if not (fix_rotation and n == f"knee_rot_{side}")]
    hip = f"hip_flex_{side}"
    if hip not in coords:
        raise ModelError(f"the package has no coordinate {hip}")
    view = ModelView(pkg.model, cmap, _solver_meta(pkg.meta, sec), pkg.path)
    model = copy.deepcopy(pkg.model)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
    base = cmap.as_vector({hip: np.radians(hip_deg), f"knee_flex_{side}": 0.0})
    s = _Setup(pkg, view, model, mujoco.MjData(model), cmap, side, coords,
               cmap.index(f"knee_flex_{side}"), cmap.index(hip), tuple(sec_all),
               np.array([cmap.index(n) for n in sec_all]), base)
    if len(_SETUPS) > 8:
        _SETUPS.clear()
    _SETUPS[key] = s
    return s


def _tendon_ids(model, pkg, names: Sequence[str]) -> np.ndarray:
    by = {m["name"]: m for m in pkg.meta.get("muscles", [])}
    out = []
    for n in names:
        t = by.get(n, {}).get("tendon", n)
        tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, t)
        if tid < 0:
            raise ModelError(f"muscle {n!r}: no MuJoCo tendon {t!r} in the model", pkg.path)
        out.append(tid)
    return np.array(out, int)


def _lengths_and_jac(st: _Setup, q: np.ndarray, tids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tendon lengths L (m,) [m] and dL/dq (m, ncoord) at coordinates ``q``."""
    from readysim_mj.knee.ligaments import tendon_jacobian

    m, d = st.model, st.data
    d.qpos[:] = st.cmap.qpos(q)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    mujoco.mj_tendon(m, d)
    J = tendon_jacobian(m, d)[tids] @ st.cmap.jacobian(q)
    return d.ten_length[tids].copy(), J


def _hill(hp, L: np.ndarray, a: np.ndarray) -> np.ndarray:
    return _hill_state(hp, L, a).tendon_force


def _hill_state(hp, L: np.ndarray, a: np.ndarray):
    from readysim_mj.muscles.hill import hill_force

    return hill_force(hp, L, 0.0, a, tendon="model")


def strap_geometry(pkg, q: np.ndarray, side: str | None = None) -> dict[str, Any]:
    """The strap at coordinates ``q``: world point and unit direction, knee centre, flexion
    axis, and the point/direction in the tibia body's frame (the body carrying the ankle
    joint's parent). Direction: perpendicular to the shank in the plane normal to the flexion
    axis, pointing to where it resists extension (its moment about the flexion axis is
    positive, i.e. flexing)."""
    side = _side(pkg, side)
    st = _setup(pkg, side, 0.0, True)
    return _strap(st, np.asarray(q, float))


def _joint_of(st: _Setup, coord: str) -> int:
    for lk in st.cmap.links:
        if lk.coordinate == coord and lk.function is None:
            return mujoco.mj_name2id(st.model, mujoco.mjtObj.mjOBJ_JOINT, lk.joint)
    raise ModelError(f"coordinate {coord!r} has no carrier joint")


def _strap(st: _Setup, q: np.ndarray) -> dict[str, Any]:
    m, d = st.model, st.data
    d.qpos[:] = st.cmap.qpos(q)
    mujoco.mj_kinematics(m, d)
    jk = _joint_of(st, f"knee_flex_{st.side}")
    ja = _joint_of(st, f"ankle_flex_{st.side}") if f"ankle_flex_{st.side}" in st.coords else -1
    knee_body = int(m.jnt_bodyid[jk])
    mujoco.mj_comPos(m, d)
    axis = d.xaxis[jk].copy()
    centre = d.xanchor[jk].copy()
    if ja >= 0:
        ankle_body = int(m.jnt_bodyid[ja])
        tib = int(m.body_parentid[ankle_body])
        ankle = d.xanchor[ja].copy()
    else:  # no ankle: the deepest descendant of the knee body
        tib = knee_body
        ankle = d.xpos[knee_body] + d.xmat[knee_body].reshape(3, 3) @ np.array([0.0, -0.35, 0.0])
    shank = ankle - centre
    if np.linalg.norm(shank) < 1e-3:
        raise ModelError("knee and ankle centres coincide: cannot place the dynamometer strap")
    p = centre + STRAP_FRACTION * shank
    u = np.cross(axis, shank)
    u /= np.linalg.norm(u)
    # moment of a unit force along u about the flexion axis must be positive (resists extension
    # = pushes toward flexion); flexion is positive about ``axis`` (the hinge axis)
    if np.dot(np.cross(p - centre, u), axis) < 0:
        u = -u
    R = d.xmat[tib].reshape(3, 3)
    return {"point": p, "direction": u, "centre": centre, "axis": axis, "body": tib,
            "body_name": mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, tib),
            "point_local": R.T @ (p - d.xpos[tib]), "direction_local": R.T @ u,
            "arm": float(np.linalg.norm(np.cross(p - centre, u) - 0.0)),
            "knee_sign": _hinge_sign(st, jk)}


def _hinge_sign(st: _Setup, jk: int) -> float:
    """+1 when increasing the knee flexion coordinate turns the carrier hinge positively."""
    q = st.cmap.as_vector(None)
    J = st.cmap.jacobian(q)
    adr = int(st.model.jnt_qposadr[jk])
    v = J[adr, st.i_flex]
    return 1.0 if v >= 0 else -1.0


def _flex_balance(st: _Setup, q: np.ndarray, tids: np.ndarray, F: np.ndarray, strap: dict,
                  ) -> tuple[float, float, float]:
    """At coordinates q (after the secondaries settled): (tau_need, g_strap, tau_muscle):
    tau_need = generalised force on knee flexion the outside must apply with no strap
    (J^T (qfrc_inverse - qfrc_muscles)), g_strap = generalised force per newton of strap,
    tau_muscle = the muscles' generalised force on knee flexion."""
    from readysim_mj.knee.ligaments import tendon_jacobian

    m, d = st.model, st.data
    d.qpos[:] = st.cmap.qpos(q)
    d.qvel[:] = 0.0
    d.qacc[:] = 0.0
    mujoco.mj_inverse(m, d)
    jmap = st.cmap.jacobian(q)
    Jt = tendon_jacobian(m, d)[tids]
    q_mus = -Jt.T @ F
    tau_need = float((jmap.T @ (d.qfrc_inverse - q_mus))[st.i_flex])
    tau_mus = float((jmap.T @ q_mus)[st.i_flex])
    bid = strap["body"]
    R = d.xmat[bid].reshape(3, 3)
    qs = np.zeros(m.nv)
    mujoco.mj_applyFT(m, d, R @ strap["direction_local"], np.zeros(3),
                      d.xpos[bid] + R @ strap["point_local"], bid, qs)
    g = float((jmap.T @ qs)[st.i_flex])
    return tau_need, g, tau_mus


# ----------------------------------------------------------------------------- passive path


def passive_path(pkg, *, hip_flexion_deg: float = DEFAULT_HIP_FLEXION_DEG, side: str | None = None,
                 angles_deg: Sequence[float] = PASSIVE_GRID_DEG, max_fixed_point: int = 8,
                 hill_overrides: Mapping[str, Mapping[str, float]] | None = None) -> PassivePath:
    """Passive-flexion secondary kinematics (3.3.5): knee flexion prescribed, the secondary
    coordinates settled under the protocol muscles at activation 0.05 (Hill forces at the
    settled pose, iterated to a fixed point), no gravity; warm-started angle to angle from full
    extension. ``hill_overrides`` as in :func:`isometric_torques`. Cached per package model
    and overrides."""
    from readysim_mj.knee.equilibrium import Loads, solve_secondary

    side = _side(pkg, side)
    ang = tuple(float(a) for a in angles_deg)
    ov_key = tuple(sorted((n, tuple(sorted((k, round(float(v), 12)) for k, v in dict(d).items())))
                          for n, d in dict(hill_overrides or {}).items()))
    key = (id(pkg.model), side, round(float(hip_flexion_deg), 9), ang, ov_key)
    hit = _PASSIVE.get(key)
    if hit is not None:
        return hit
    st = _setup(pkg, side, hip_flexion_deg, False)
    acts = protocol_activations(pkg, "passive", side)
    names = tuple(acts)
    hp = hill_params_for(pkg, names, {n: v for n, v in dict(hill_overrides or {}).items() if n in acts})
    a = np.array([acts[n] for n in names])
    tids = _tendon_ids(st.model, pkg, names)
    view = st.view
    sec = np.zeros((len(ang), len(st.sec_names)))
    conv = np.zeros(len(ang), bool)
    prev = None
    for k, th in enumerate(ang):
        q = st.base.copy()
        q[st.i_flex] = np.radians(th)
        if prev is not None:
            q[st.sec_idx] = prev
        F_old = None
        ok = False
        for _ in range(max_fixed_point):
            L, _J = _lengths_and_jac(st, q, tids)
            F = _hill(hp, L, a)
            if F_old is not None and np.max(np.abs(F - F_old)) <= 0.5:
                ok = True
                break
            try:
                e = solve_secondary(view, q, Loads(muscle_forces=dict(zip(names, F, strict=True)),
                                                   gravity=False), init=q[st.sec_idx])
            except ReadySimError:
                break
            q[st.sec_idx] = e.secondary
            F_old = F
            ok = e.converged
        sec[k] = q[st.sec_idx]
        conv[k] = ok
        prev = q[st.sec_idx].copy()
    out = PassivePath(side, float(hip_flexion_deg), np.array(ang), st.sec_names, sec, conv)
    if len(_PASSIVE) > 16:
        _PASSIVE.clear()
    _PASSIVE[key] = out
    return out


# ----------------------------------------------------------------------------- protocol


# the contact model of the deformable max-isometric states (and chapter 3's moment arms)
ISOMETRIC_CONTACT = "mujoco"


def isometric_torques(
    pkg,
    knee_flexion_deg: Sequence[float] | np.ndarray | float,
    direction: str,
    *,
    knee: str = "prescribed",
    hip_flexion_deg: float = DEFAULT_HIP_FLEXION_DEG,
    activations: Mapping[str, float] | None = None,
    hill_overrides: Mapping[str, Mapping[str, float]] | None = None,
    side: str | None = None,
    fix_rotation: bool = True,
    max_fixed_point: int = 25,
    force_tol: float = 0.5,
    contact: str = ISOMETRIC_CONTACT,
) -> IsometricResult:
    """Maximum isometric knee torque of the chapter 3 protocol (see the module docstring).

    ``activations`` replaces the protocol's entries it names (a muscle at 0 is left out; a
    muscle outside the protocol groups may be added); ``hill_overrides`` per muscle
    {"max_isometric_force": N, "tendon_slack_length": m}. ``knee``: "prescribed" or
    "deformable"; ``fix_rotation`` (deformable): internal-external rotation held at its
    passive value (3.3.6). Fixed point: until the tendon forces change by <= max(``force_tol``
    [N], FORCE_RTOL x the largest force) between iterations (at most ``max_fixed_point``
    solves; the update is relaxed by half after a change grows); a state that does not converge
    from the passive pose is tried again from the last converged angle's state, and after the
    sweep from the next converged angle's (continuation in angle; ``iterations`` counts every
    try). ``contact``: the deformable
    state's contact model (``solve_secondary``): MuJoCo's calibrated soft contact by default,
    ISOMETRIC_CONTACT; the elastic foundation ("auto" on mesh pairs) does not converge under
    the protocol's loads (lenhart2015, 60 deg extension: -8404 N m unconverged, against
    110 N m converged with "mujoco")."""
    if direction not in ("extension", "flexion"):
        raise ModelError(f"direction must be 'extension' or 'flexion', found {direction!r}")
    if knee not in ("prescribed", "deformable"):
        raise ModelError(f"knee must be 'prescribed' or 'deformable', found {knee!r}")
    ang = np.atleast_1d(np.asarray(knee_flexion_deg, float))
    if ang.ndim != 1 or ang.size == 0 or not np.all(np.isfinite(ang)):
        raise ModelError(f"knee_flexion_deg must be finite angles in degrees, found {knee_flexion_deg!r}")
    side = _side(pkg, side)
    acts = protocol_activations(pkg, direction, side)
    for n, v in dict(activations or {}).items():
        v = float(v)
        if not 0.0 <= v <= 1.0:
            raise ModelError(f"activation of {n!r} is {v}, expected 0..1")
        acts[str(n)] = v
    names = tuple(n for n, v in acts.items() if v > 0)
    if not names:
        raise ModelError("no muscle has a positive activation in this protocol")
    a = np.array([acts[n] for n in names])
    hp = hill_params_for(pkg, names, hill_overrides)
    path = passive_path(pkg, hip_flexion_deg=hip_flexion_deg, side=side, hill_overrides=hill_overrides)
    s_p, ds_p = path.at(ang)
    st = _setup(pkg, side, hip_flexion_deg, fix_rotation if knee == "deformable" else False)
    tids = _tendon_ids(st.model, pkg, names)
    sign = 1.0 if direction == "flexion" else -1.0
    n, m = len(ang), len(names)
    F_all = np.zeros((n, m))
    r_all = np.zeros((n, m))
    sec = np.zeros((n, len(st.sec_names)))
    torque = np.zeros(n)
    tau_gen = np.zeros(n)
    passive_t = np.zeros(n)
    conv = np.zeros(n, bool)
    iters = np.zeros(n, int)
    strap_f = np.full(n, np.nan)
    strap_arm = np.full(n, np.nan)
    i_tx = st.sec_names.index(f"knee_tx_{side}") if f"knee_tx_{side}" in st.sec_names else -1
    ap = np.zeros(n)
    L_all = np.zeros((n, m))
    ln_all = np.zeros((n, m))
    states: dict[int, dict[str, Any]] = {}  # converged deformable states by angle index

    def passive_pose(k: int) -> np.ndarray:
        q = st.base.copy()
        q[st.i_flex] = np.radians(ang[k])
        q[st.sec_idx] = s_p[k]
        return q

    def from_neighbour(k: int, j: int) -> dict[str, Any]:
        """The fixed point at angle k started from the converged state j, shifted by the
        passive path between the two angles (continuation in angle)."""
        q = passive_pose(k)
        start = q.copy()
        start[st.sec_idx] = states[j]["q"][st.sec_idx] + (s_p[k] - s_p[j])
        return _deformable_point(st, q, names, tids, hp, a, max_fixed_point, force_tol, contact,
                                 start=start)

    def store(k: int, res: dict[str, Any]) -> None:
        F_all[k], r_all[k], sec[k] = res["F"], res["r"], res["q"][st.sec_idx]
        conv[k] = res["converged"]
        L_all[k] = _lengths_and_jac(st, res["q"], tids)[0]
        ln_all[k] = _hill_state(hp, L_all[k], a).norm_fiber_length
        strap_f[k], strap_arm[k] = res["S"], res["arm"]
        torque[k] = -sign * res["S"] * res["arm"]
        tau_gen[k] = -sign * res["S"] * res["g"]
        passive_t[k] = sign * res["tau_passive"]
        if i_tx >= 0:
            ap[k] = 1000.0 * (res["q"][st.sec_idx[i_tx]] - s_p[k][i_tx])
        if res["converged"]:
            states[k] = res

    for k in range(n):
        q = passive_pose(k)
        if knee == "prescribed":
            L, J = _lengths_and_jac(st, q, tids)
            hs = _hill_state(hp, L, a)
            F, ln_all[k] = hs.tendon_force, hs.norm_fiber_length
            tangent = np.zeros(len(st.coords))
            tangent[st.i_flex] = 1.0
            tangent[st.sec_idx] = ds_p[k]
            r = -(J @ tangent)
            F_all[k], r_all[k], sec[k], L_all[k] = F, r, q[st.sec_idx], L
            tau_gen[k] = float(F @ r)
            torque[k] = sign * tau_gen[k]
            conv[k] = bool(path.converged[np.argmin(np.abs(path.angles_deg - ang[k]))])
            continue
        res = _deformable_point(st, q, names, tids, hp, a, max_fixed_point, force_tol, contact)
        iters[k] = res["iterations"]
        if not res["converged"] and states:
            again = from_neighbour(k, max(states))  # the last converged angle before this one
            iters[k] += again["iterations"]
            res = again if again["converged"] else res
        store(k, res)
    if knee == "deformable":
        # backward: an angle still unconverged before a converged one, from its next neighbour
        for k in range(n - 1, -1, -1):
            later = [j for j in states if j > k]
            if conv[k] or not later:
                continue
            again = from_neighbour(k, min(later))
            iters[k] += again["iterations"]
            if again["converged"]:
                store(k, again)
    return IsometricResult(
        direction=direction, knee=knee, side=side, hip_flexion_deg=float(hip_flexion_deg),
        flexion_deg=ang, torque_nm=torque, muscle_names=names, activation=a,
        muscle_force_n=F_all, moment_arm_m=r_all, tibia_ap_mm=ap, converged=conv,
        secondary_names=st.sec_names, secondary=sec, strap_force_n=strap_f,
        strap_arm_m=strap_arm, iterations=iters, torque_generalized_nm=tau_gen,
        passive_torque_nm=passive_t, mt_length_m=L_all, fiber_length_norm=ln_all,
    )


def _deformable_point(st: _Setup, q0: np.ndarray, names, tids, hp, a, max_it: int,
                      force_tol: float, contact: str = ISOMETRIC_CONTACT,
                      start: np.ndarray | None = None) -> dict[str, Any]:
    """The fixed point at the passive pose ``q0`` (the strap is fixed to the tibia there);
    ``start``: coordinates whose solved secondary values start the iteration instead of q0's."""
    from readysim_mj.knee.equilibrium import BodyLoad, Loads

    view_sec = [c["name"] for c in st.view.meta["coordinates"] if c["role"] == "secondary"]
    vidx = np.array([st.cmap.index(nm) for nm in view_sec])
    strap = _strap(st, q0)  # fixed in the tibia's frame at the passive pose
    q = q0.copy()
    if start is not None:
        q[vidx] = np.asarray(start, float)[vidx]
    F_prev = None
    relax = 1.0
    last_change = np.inf
    ok = False
    it = 0
    e = None
    S = 0.0
    continuations = MAX_CONTINUATIONS  # a state that stalls even so is not retried each iteration
    while it < max_it:
        it += 1
        L, _ = _lengths_and_jac(st, q, tids)
        F = _hill(hp, L, a)
        if F_prev is not None:
            change = float(np.max(np.abs(F - F_prev)))
            tol = max(force_tol, FORCE_RTOL * float(np.max(np.abs(F))))
            if change <= tol and e is not None and e.converged:
                ok = True
                break
            if change > last_change:
                relax = max(0.25, 0.5 * relax)
            last_change = change
            F = F_prev + relax * (F - F_prev)
        tau_need, g, _ = _flex_balance(st, q, tids, F, strap)
        if abs(g) < 1e-9:
            raise SolverError("the dynamometer strap has no moment about knee flexion")
        S = tau_need / g
        loads = Loads(external=(BodyLoad(strap["body_name"], force=tuple(S * strap["direction_local"]),
                                         point=tuple(strap["point_local"])),),
                      muscle_forces=dict(zip(names, F, strict=True)), gravity=False)
        try:
            e = _solve_continued(st.view, q, loads, q[vidx], contact, steps=continuations > 0)
            if not e.converged:
                continuations -= 1
        except ReadySimError:
            e = None
            break
        q[vidx] = e.secondary
        F_prev = F
    # final balance at the settled pose with the last forces
    F_use = F_prev if F_prev is not None else F
    tau_need, g, tau_mus = _flex_balance(st, q, tids, F_use, strap)
    S = tau_need / g
    geo = _strap(st, q)
    # arm of the strap at the settled pose: moment about the flexion axis per newton
    R_arm = float(np.dot(np.cross(geo["point"] - geo["centre"], _world_dir(st, q, strap)), geo["axis"]))
    r = _path_moment_arms(st, q, tids, names, F_use, S, strap, e) if e is not None else \
        np.full(len(names), np.nan)
    return {"F": F_use, "q": q, "S": S, "g": g, "arm": R_arm * _hinge_sign(st, _joint_of(st, f"knee_flex_{st.side}")),
            "converged": ok, "iterations": it, "r": r,
            "tau_passive": -tau_need - tau_mus}


def _solve_continued(view, q: np.ndarray, loads, init: np.ndarray, contact: str, steps: bool = True):
    """``solve_secondary`` at ``loads``; where that does not converge from ``init`` (the full
    max-isometric load applied at once from the passive pose can stall Levenberg-Marquardt on
    the rough contact) or raises, continuation: the muscle and strap forces raised in
    ``CONTINUATION_STEPS`` fractions, each solve warm-started from the last converged one,
    then the full loads again; the better of the two final solves (converged, else the lower
    residual) is returned; ``steps`` False: the plain solve only."""
    import dataclasses

    from readysim_mj.knee.equilibrium import solve_secondary

    err: ReadySimError | None = None
    try:
        e = solve_secondary(view, q, loads, init=init, contact=contact)
    except ReadySimError as exc:  # e.g. pulled to a coordinate's range limit
        e, err = None, exc
    if e is not None and (e.converged or not steps):
        return e
    if not steps:
        raise err
    x = np.asarray(init, float)
    for f in CONTINUATION_STEPS:
        part = dataclasses.replace(
            loads, muscle_forces={k: f * v for k, v in loads.muscle_forces.items()},
            external=tuple(dataclasses.replace(b, force=tuple(f * np.asarray(b.force, float)),
                                               torque=tuple(f * np.asarray(b.torque, float)))
                           for b in loads.external))
        try:
            r = solve_secondary(view, q, part, init=x, contact=contact)
        except ReadySimError:
            break
        if r.converged:
            x = r.secondary
    try:
        e2 = solve_secondary(view, q, loads, init=x, contact=contact)
    except ReadySimError:
        if e is None:
            raise err from None
        return e
    if e is None:
        return e2
    return e2 if e2.converged or e2.residual_norm < e.residual_norm else e


def _world_dir(st: _Setup, q: np.ndarray, strap: dict) -> np.ndarray:
    d = st.data
    st.data.qpos[:] = st.cmap.qpos(q)
    mujoco.mj_kinematics(st.model, d)
    return d.xmat[strap["body"]].reshape(3, 3) @ strap["direction_local"]


def _path_moment_arms(st: _Setup, q: np.ndarray, tids, names, F, S, strap, e) -> np.ndarray:
    """-dL/dtheta along the quasi-static path at fixed loads: ds/dtheta = -J_s^-1 dr/dtheta."""
    from readysim_mj.knee.equilibrium import BodyLoad, Loads, evaluate_residual

    view_sec = [c["name"] for c in st.view.meta["coordinates"] if c["role"] == "secondary"]
    vidx = np.array([st.cmap.index(nm) for nm in view_sec])
    loads = Loads(external=(BodyLoad(strap["body_name"], force=tuple(S * strap["direction_local"]),
                                     point=tuple(strap["point_local"])),),
                  muscle_forces=dict(zip(names, F, strict=True)), gravity=False)
    h = 1e-4
    qp, qm = q.copy(), q.copy()
    qp[st.i_flex] += h
    qm[st.i_flex] -= h
    dr = (evaluate_residual(st.view, qp, loads) - evaluate_residual(st.view, qm, loads)) / (2 * h)
    tangent = np.zeros(len(st.coords))
    tangent[st.i_flex] = 1.0
    ds = _solve_tangent(e.jacobian, dr, len(vidx))
    if ds is None:  # the solver's last Jacobian is missing or gives an absurd tangent: own FD
        Js = np.zeros((len(vidx), len(vidx)))
        for j, c in enumerate(vidx):
            hs = 1e-6
            qp, qm = q.copy(), q.copy()
            qp[c] += hs
            qm[c] -= hs
            Js[:, j] = (evaluate_residual(st.view, qp, loads) - evaluate_residual(st.view, qm, loads)) / (2 * hs)
        ds = _solve_tangent(Js, dr, len(vidx))
    if ds is None:
        return np.full(len(names), np.nan)
    tangent[vidx] = ds
    _, J = _lengths_and_jac(st, q, tids)
    return -(J @ tangent)


def _solve_tangent(Js, dr: np.ndarray, n: int) -> np.ndarray | None:
    """ds/dtheta = -Js^-1 dr/dtheta, or None when Js is missing, singular or the tangent is
    beyond 1 m or 1 rad per rad of flexion (no knee moves like that)."""
    if Js is None or np.shape(Js) != (n, n):
        return None
    try:
        ds = -np.linalg.solve(np.asarray(Js, float), dr)
    except np.linalg.LinAlgError:
        return None
    return ds if np.all(np.isfinite(ds)) and np.max(np.abs(ds)) <= 1.0 else None
