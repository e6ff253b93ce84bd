"""Knee experiments on the quasi-static equilibrium: passive flexion, laxity, dynamic MRI.

- ``passive_flexion``: knee flexion swept (default 0..120 deg in 5 deg steps), each frame
  warm-started from the previous one; secondary kinematics, ligament and contact forces.
- ``laxity``: anterior/posterior drawer (force on the tibia along its x axis at its origin),
  varus/valgus (generalized force on knee_add_r) and internal/external rotation (on
  knee_rot_r) at fixed flexion angles, intact or with a ligament group removed.
- ``dynamic_mri``: lenhart2015's dynamic-MRI protocol (shared data README, section
  lenhart2015/dynamic_mri): supine (pelvis_tilt 90 deg, hip_flex_r 20 deg, ankle_flex_r
  -30 deg), gravity on, knee flexion from the measured frames; "passive": the leg's own
  weight; "inertia": plus F_x = (15 cos(pi t) - 3) / 0.35 N on tibia_r along its x axis at
  (0, -0.35, 0), with cos(pi t) = 1 - (flex - 5 deg) / 20 deg from the protocol's flexion
  5 + 20 (1 - cos(pi t)). In both, a quadriceps total shared by max isometric force (=
  PCSA x a common specific tension) balances the knee flexion torque (``solve_quad_balanced``:
  secant on the force, since the JAM quadriceps act on the patella, not across the knee).
  Measured and predicted TF/PF kinematics both come from body transforms through
  ``kinematics.knee_coordinates`` (the knee_r / pf_r CustomJoint convention).

The patella is held only by its ligaments and contact unless a muscle pulls it, so
``quad_tone`` [N] (shared over the quadriceps by max isometric force) keeps it seated in
passive flexion and laxity; it is stated in every result.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from readysim_mj.errors import MissingFileError, ModelError, ReadySimError
from readysim_mj.knee.equilibrium import (
    BodyLoad,
    Equilibrium,
    Loads,
    evaluate_residual,
    solve_secondary,
    without_ligaments,
)
from readysim_mj.knee.kinematics import (
    KNEE_BODIES,
    KNEE_NAMES,
    PF_NAMES,
    knee_coordinates,
    model_knee_coordinates,
)

QUADRICEPS = ("recfem_r", "vasint_r", "vaslat_r", "vasmed_r")
DEFAULT_QUAD_TONE = 20.0  # N, total
QUAD_ARM_GUESS = 0.045  # m: first guess of d(knee torque)/d(quadriceps force), secant-updated
QUAD_ARM_RANGE = (0.015, 0.08)  # m: secant slopes kept in this range (noisy solves)
DMRI_FIRST_QUAD_FORCE = 150.0  # N: first guess of the balancing force at the first dMRI frame

__all__ = [
    "FlexionSweep",
    "LaxityResult",
    "DmriResult",
    "passive_flexion",
    "laxity",
    "dynamic_mri",
    "quad_tone_forces",
    "QuadBalance",
    "solve_quad_balanced",
    "knee_torque",
    "measured_transforms",
    "measured_dmri",
    "frame_check",
    "inertia_force",
    "predicted_coordinates",
    "contact_gaps",
    "dmri_gaps",
    "DMRI_BASE_POSE",
]


def quad_tone_forces(pkg, total: float, muscles: Sequence[str] = QUADRICEPS) -> dict[str, float]:
    """``total`` [N] shared over ``muscles`` by max isometric force (those the package has).

    A name the package lacks stands for its multi-unit parts: ``vasmed_r`` -> ``vasmed_s_r``,
    ``vasmed_m_r``, ``vasmed_i_r`` (the built-in model's Table 3.1 units)."""
    mus = {m["name"]: m for m in pkg.meta.get("muscles", [])}
    names: list[str] = []
    for n in muscles:
        if n in mus:
            names.append(n)
        elif "_" in n:
            stem, side = n.rsplit("_", 1)
            names += [m for m in mus if m.startswith(stem + "_") and m.endswith("_" + side)
                      and m not in names]
    if not names or total <= 0:
        return {}
    f = np.array([float(mus[n]["max_isometric_force"]) for n in names])
    return {n: float(total * w) for n, w in zip(names, f / f.sum(), strict=True)}


@dataclass(frozen=True)
class FlexionSweep:
    """angles_deg (n,); secondary (n, ns) in secondary_names order [rad, m];
    ligament_force (n, nlig) [N]; tf_force, pf_force, tf_medial, tf_lateral (n,) [N];
    converged (n,) bool; iterations (n,); solve_s (n,) wall and solve_cpu_s (n,) process CPU
    time per solve [s]; quad_tone [N]; reasons: the solver's reason per frame."""

    angles_deg: np.ndarray
    secondary_names: tuple[str, ...]
    secondary: np.ndarray
    ligament_names: tuple[str, ...]
    ligament_force: np.ndarray
    tf_force: np.ndarray
    pf_force: np.ndarray
    tf_medial: np.ndarray
    tf_lateral: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    solve_s: np.ndarray
    quad_tone: float
    reasons: tuple[str, ...]
    solve_cpu_s: np.ndarray | None = None


def _predict(hist: list[tuple[np.ndarray, Equilibrium]], pose_vec: np.ndarray):
    """Warm start for the next pose: the last solution, extrapolated along the secant of the
    last two when the primary pose moves on along the same line."""
    if not hist:
        return None
    p1, e1 = hist[-1]
    if len(hist) < 2:
        return e1
    p0, e0 = hist[-2]
    d_prev, d_next = p1 - p0, pose_vec - p1
    n_prev = float(d_prev @ d_prev)
    if n_prev == 0:
        return e1
    t = float(d_next @ d_prev) / n_prev
    if not 0.0 < t <= 1.5 or np.linalg.norm(d_next - t * d_prev) > 1e-9 + 1e-6 * np.linalg.norm(d_next):
        return e1
    return dict(zip(e1.secondary_names, e1.secondary + t * (e1.secondary - e0.secondary), strict=True))


def _sweep(pkg, poses: list[dict[str, float]], loads_of, init=None) -> list[Equilibrium | None]:
    """Solve each pose warm-started from the last solved ones (secant predictor); None where
    the solver raised. Without ``init``, the first pose is reached by a knee-flexion ramp in
    5 deg steps from full extension (the default secondary coordinates belong there)."""
    out: list[Equilibrium | None] = []
    cmap = pkg.coordinate_map()
    hist: list[tuple[np.ndarray, Equilibrium]] = []
    if init is None and poses:
        ki = cmap.index("knee_flex_r") if "knee_flex_r" in cmap.coordinates else None
        target = float(poses[0].get("knee_flex_r", 0.0)) if ki is not None else 0.0
        if ki is not None and abs(target) > np.radians(5.0):
            for f in np.linspace(0.0, target, int(np.ceil(abs(target) / np.radians(5.0))) + 1)[:-1]:
                pose = {**poses[0], "knee_flex_r": float(f)}
                try:
                    e = solve_secondary(pkg, pose, loads_of(0), init=_predict(hist, cmap.as_vector(pose)))
                except ReadySimError:
                    break
                hist.append((cmap.as_vector(pose), e))
    elif init is not None:
        hist = [(cmap.as_vector(dict(zip(init.coordinate_names, init.coordinates, strict=True))), init)] \
            if isinstance(init, Equilibrium) else []
    for i, pose in enumerate(poses):
        pv = cmap.as_vector(pose)
        guess = _predict(hist, pv) if hist else init
        try:
            e = solve_secondary(pkg, pose, loads_of(i), init=guess)
        except ReadySimError:
            out.append(None)
            continue
        out.append(e)
        hist.append((pv, e))
    return out


def _contact(e: Equilibrium, name: str, attr: str) -> float:
    """One contact's ``attr``; a model without ``tf_contact``/``pf_contact`` (the built-in
    model's per-compartment pairs ``tf_medial``, ``pf_condyle_lateral`` ...) sums its pairs
    with the same prefix (``magnitude``: of the summed force vector)."""
    c = e.contacts.get(name)
    if c is not None:
        return float(getattr(c, attr))
    prefix = name.split("_", 1)[0] + "_"
    parts = [v for k, v in e.contacts.items() if k.startswith(prefix)]
    if not parts:
        return float("nan")
    if attr == "magnitude":
        return float(np.linalg.norm(np.sum([p.total for p in parts], axis=0)))
    return float(sum(float(getattr(p, attr)) for p in parts))


def passive_flexion(
    pkg,
    angles_deg: Sequence[float] | None = None,
    *,
    quad_tone: float = DEFAULT_QUAD_TONE,
    pose: dict[str, float] | None = None,
    gravity: bool = True,
) -> FlexionSweep:
    """Secondary kinematics, ligament and contact forces over knee flexion (default
    0..120 deg in 5 deg steps), other coordinates at ``pose`` or their defaults."""
    ang = np.arange(0.0, 121.0, 5.0) if angles_deg is None else np.asarray(angles_deg, float)
    loads = Loads(muscle_forces=quad_tone_forces(pkg, quad_tone), gravity=gravity)
    poses = [{**(pose or {}), "knee_flex_r": float(np.radians(a))} for a in ang]
    eqs = _sweep(pkg, poses, lambda i: loads)
    ok = [e for e in eqs if e is not None]
    if not ok:
        raise ReadySimError("passive flexion: the solver failed at every angle")
    ns, nl = len(ok[0].secondary), len(ok[0].ligament_force)

    def col(f, n=None):
        return np.array([f(e) if e is not None else (np.full(n, np.nan) if n else np.nan) for e in eqs])

    return FlexionSweep(
        angles_deg=ang,
        secondary_names=ok[0].secondary_names,
        secondary=col(lambda e: e.secondary, ns),
        ligament_names=ok[0].ligament_names,
        ligament_force=col(lambda e: e.ligament_force, nl),
        tf_force=col(lambda e: _contact(e, "tf_contact", "magnitude")),
        pf_force=col(lambda e: _contact(e, "pf_contact", "magnitude")),
        tf_medial=col(lambda e: _contact(e, "tf_contact", "medial")),
        tf_lateral=col(lambda e: _contact(e, "tf_contact", "lateral")),
        converged=np.array([e is not None and e.converged for e in eqs]),
        iterations=np.array([e.iterations if e is not None else -1 for e in eqs]),
        solve_s=col(lambda e: e.wall_s),
        quad_tone=quad_tone,
        reasons=tuple(e.reason if e is not None else "solver error" for e in eqs),
        solve_cpu_s=col(lambda e: e.cpu_s),
    )


@dataclass(frozen=True)
class LaxityResult:
    """One row per (flexion, test, load): test in {"drawer", "varus_valgus", "int_ext"};
    load [N or N m, + anterior / varus(+knee_add) / internal(+knee_rot)]; displacement
    relative to the unloaded state at that flexion: drawer in m along the tibia's x axis
    (anterior +), rotations in rad of knee_add_r / knee_rot_r; converged per row (the
    loaded and the unloaded solve); reasons: the loaded solve's reason (and the unloaded
    one's when that failed); residual_norm: the loaded solve's max |r| / tolerance."""

    flexion_deg: np.ndarray
    test: tuple[str, ...]
    load: np.ndarray
    displacement: np.ndarray
    converged: np.ndarray
    removed: tuple[str, ...]
    quad_tone: float
    reasons: tuple[str, ...] = ()
    residual_norm: np.ndarray | None = None

    def row(self, flexion_deg: float, test: str, load: float) -> int:
        for i in range(len(self.test)):
            if self.test[i] == test and abs(self.flexion_deg[i] - flexion_deg) < 1e-9 and abs(self.load[i] - load) < 1e-9:
                return i
        raise ReadySimError(f"no laxity row for {test} {load} at {flexion_deg} deg")

    def value(self, flexion_deg: float, test: str, load: float) -> float:
        return float(self.displacement[self.row(flexion_deg, test, load)])

    def envelope(self, flexion_deg: float, test: str) -> float:
        """Displacement under +load minus under -load (the total laxity range) at one angle."""
        loads = sorted({float(v) for t, v, f in zip(self.test, self.load, self.flexion_deg, strict=True)
                        if t == test and abs(f - flexion_deg) < 1e-9})
        if len(loads) < 2:
            raise ReadySimError(f"no +- {test} rows at {flexion_deg} deg")
        return self.value(flexion_deg, test, loads[-1]) - self.value(flexion_deg, test, loads[0])


def _ramped(pkg, pose, loads: Loads, e0: Equilibrium, n: int = 4) -> Equilibrium:
    """Solve under ``loads`` reached in ``n`` equal increments from the unloaded ``e0``."""
    from dataclasses import replace

    e = e0
    for k in range(1, n + 1):
        f = k / n
        ext = tuple(replace(b, force=tuple(np.asarray(b.force) * f), torque=tuple(np.asarray(b.torque) * f))
                    for b in loads.external)
        cf = {c: v * f for c, v in dict(loads.coordinate_forces).items()}
        e = solve_secondary(pkg, pose, replace(loads, external=ext, coordinate_forces=cf), init=e)
    return e


def laxity(
    pkg,
    angles_deg: Sequence[float] = (0.0, 30.0, 60.0, 90.0),
    *,
    drawer: float = 100.0,
    varus: float = 10.0,
    int_ext: float = 5.0,
    remove: str | Sequence[str] | None = None,
    quad_tone: float = DEFAULT_QUAD_TONE,
    tibia_body: str = "tibia_proximal_r",
) -> LaxityResult:
    """Laxity envelopes (+-drawer N, +-varus N m, +-int_ext N m) at each flexion angle;
    ``remove``: a ligament regex (e.g. "ACL") or names whose stiffness is set to 0."""
    p = without_ligaments(pkg, remove) if remove else pkg
    base_mus = quad_tone_forces(p, quad_tone)
    rows = ([], [], [], [], [], [], [])
    # unloaded states by flexion continuation in 5 deg steps from full extension
    steps = np.arange(0.0, max(angles_deg) + 5.0, 5.0)
    grid = sorted(set(np.round(np.concatenate([steps, np.asarray(angles_deg, float)]), 9)))
    neutral = dict(zip(grid, _sweep(p, [{"knee_flex_r": float(np.radians(a))} for a in grid],
                                    lambda i: Loads(muscle_forces=base_mus)), strict=True))
    for a in angles_deg:
        pose = {"knee_flex_r": float(np.radians(a))}
        e0 = neutral[round(float(a), 9)]
        if e0 is None:
            e0 = solve_secondary(p, pose, Loads(muscle_forces=base_mus))
        i_tx = e0.coordinate_names.index("knee_tx_r")
        from readysim_mj.knee.kinematics import compose_zxy

        c0 = np.array([e0.coordinate(n) for n in KNEE_NAMES])
        ax = compose_zxy(c0)[:3, 0]  # tibia x axis in the femur frame
        cases = [("drawer", s * drawer) for s in (1, -1)]
        cases += [("varus_valgus", s * varus) for s in (1, -1)]
        cases += [("int_ext", s * int_ext) for s in (1, -1)]
        for test, ld in cases:
            if test == "drawer":
                loads = Loads(external=(BodyLoad(tibia_body, force=(ld, 0.0, 0.0)),), muscle_forces=base_mus)
            elif test == "varus_valgus":
                loads = Loads(coordinate_forces={"knee_add_r": ld}, muscle_forces=base_mus)
            else:
                loads = Loads(coordinate_forces={"knee_rot_r": ld}, muscle_forces=base_mus)
            try:
                e = _ramped(p, pose, loads, e0)
                ok = e.converged
            except ReadySimError as err:
                for k, v in enumerate((a, test, ld, float("nan"), False, f"solver error: {err}",
                                       float("nan"))):
                    rows[k].append(v)
                continue
            if test == "drawer":
                dt = e.coordinates[i_tx : i_tx + 3] - e0.coordinates[i_tx : i_tx + 3]
                disp = float(ax @ dt)
            elif test == "varus_valgus":
                disp = e.coordinate("knee_add_r") - e0.coordinate("knee_add_r")
            else:
                disp = e.coordinate("knee_rot_r") - e0.coordinate("knee_rot_r")
            rows[0].append(a)
            rows[1].append(test)
            rows[2].append(ld)
            rows[3].append(disp)
            rows[4].append(bool(ok and e0.converged))
            why = e.reason if e0.converged else f"{e.reason}; unloaded state: {e0.reason}"
            rows[5].append(why)
            rows[6].append(float(e.residual_norm))
    removed = tuple(p.meta.get("removed_ligaments", ())) if remove else ()
    return LaxityResult(np.array(rows[0], float), tuple(rows[1]), np.array(rows[2], float),
                        np.array(rows[3], float), np.array(rows[4], bool), removed, quad_tone,
                        tuple(rows[5]), np.array(rows[6], float))


@dataclass(frozen=True)
class QuadBalance:
    """A secondary equilibrium whose quadriceps force balances the primary knee flexion.

    equilibrium: the solution at the balancing force; force: the quadriceps total [N]
    (shares: by max isometric force, i.e. by PCSA at a common specific tension);
    knee_torque: the knee_flex_r generalized force still needed there [N m] (|.| <= tol
    when balanced; left over when the balance needs a pull below 0 N, ``clipped``);
    solves: equilibrium solves used; balanced: |knee_torque| <= tol or clipped; slope:
    the last d knee_torque / dF [m]; history: (F [N], knee_torque [N m], converged,
    iterations) of each solve.
    """

    equilibrium: Equilibrium
    force: float
    knee_torque: float
    solves: int
    balanced: bool
    clipped: bool
    slope: float
    history: tuple[tuple[float, float, bool, int], ...] = ()


_VIEWS: dict[int, tuple] = {}


def _flexion_view(pkg, coordinate: str = "knee_flex_r"):
    """A ModelView of ``pkg`` in which ``coordinate`` is also solved, so evaluate_residual
    returns its generalized-force residual (the torque a prescribed knee still needs)."""
    import copy

    from readysim_mj.knee.equilibrium import ModelView

    hit = _VIEWS.get(id(pkg))
    if hit is not None and hit[0] is pkg:
        return hit[1]
    meta = copy.deepcopy(pkg.meta)
    found = False
    for c in meta.get("coordinates", []):
        if c["name"] == coordinate:
            c["role"] = "secondary"
            found = True
    if not found:
        raise ModelError(f"the package has no coordinate {coordinate!r}")
    view = ModelView(model=pkg.model, cmap=pkg.coordinate_map(), meta=meta, path=pkg.path)
    if len(_VIEWS) > 4:
        _VIEWS.clear()
    _VIEWS[id(pkg)] = (pkg, view)
    return view


def knee_torque(pkg, e: Equilibrium, loads: Loads, coordinate: str = "knee_flex_r") -> float:
    """Generalized force [N m] the prescribed ``coordinate`` still needs at the equilibrium
    ``e`` under ``loads`` (positive: along +coordinate): r = J^T (qfrc_inverse - qfrc_loads)."""
    view = _flexion_view(pkg, coordinate)
    r = evaluate_residual(view, dict(zip(e.coordinate_names, e.coordinates, strict=True)), loads)
    names = [c["name"] for c in view.meta["coordinates"] if c.get("role") == "secondary"]
    return float(r[names.index(coordinate)])


def solve_quad_balanced(
    pkg,
    pose: dict[str, float],
    loads: Loads,
    init=None,
    *,
    force0: float = 0.0,
    slope0: float | None = None,
    muscles: Sequence[str] = QUADRICEPS,
    tol: float = 0.05,
    max_solves: int = 8,
) -> QuadBalance:
    """Secondary equilibrium with the quadriceps total F chosen so the knee flexion needs
    no torque: knee_torque(F) = 0, solved by the secant method over equilibrium solves
    (each warm-started from the last), F >= 0; ``loads``' own muscle forces are kept.

    The JAM knee's quadriceps insert on the patella, so their lengths do not depend on
    knee_flex_r: their knee torque exists only through the patella's equilibrium (patellar
    tendon), which is why F is found outside the secondary solve. ``slope0`` [N m / N]:
    d knee_torque / dF from a neighbour (default ``QUAD_ARM_GUESS``, updated by the secant)."""
    from dataclasses import replace

    base = dict(loads.muscle_forces)

    def at(F: float, guess):
        mf = dict(base)
        for n, v in quad_tone_forces(pkg, F, muscles).items():
            mf[n] = mf.get(n, 0.0) + v
        ld = replace(loads, muscle_forces=mf)
        e = solve_secondary(pkg, pose, ld, init=guess)
        r = knee_torque(pkg, e, ld)
        hist.append((float(F), r, bool(e.converged), int(e.iterations)))
        return e, r

    hist: list[tuple[float, float, bool, int]] = []
    F0 = max(0.0, float(force0))
    e0, r0 = at(F0, init)
    n = 1
    slope = slope0 if slope0 is not None and np.isfinite(slope0) and slope0 > 0 else QUAD_ARM_GUESS
    slope = float(np.clip(slope, *QUAD_ARM_RANGE))
    best = (abs(r0), F0, e0, r0)
    clipped = False
    while abs(r0) > tol and n < max_solves:
        if slope == 0 or not np.isfinite(slope):
            break
        F1 = F0 - r0 / slope
        if F1 < 0.0:
            if F0 == 0.0:
                clipped = True
                break
            F1 = 0.0
        e1, r1 = at(F1, e0)
        n += 1
        if F1 != F0 and np.isfinite(r1):
            s_new = (r1 - r0) / (F1 - F0)
            if np.isfinite(s_new) and s_new > 0:
                slope = float(np.clip(s_new, *QUAD_ARM_RANGE))
        F0, e0, r0 = F1, e1, r1
        if abs(r0) < best[0]:
            best = (abs(r0), F0, e0, r0)
    if F0 == 0.0 and abs(r0) > tol and slope != 0 and -r0 / slope < 0:
        clipped = True
    _, F0, e0, r0 = best if not clipped else (abs(r0), F0, e0, r0)
    return QuadBalance(e0, F0, r0, n, bool(abs(r0) <= tol or clipped), clipped, float(slope),
                       tuple(hist))


@dataclass(frozen=True)
class DmriResult:
    """Per frame: flexion_deg (measured knee_flex_r), measured and predicted (n, 12) in
    names order (KNEE_NAMES + PF_NAMES) [rad, m], both by ``knee_coordinates`` from body
    transforms (measured: the MRI's; predicted: the model's at the solution); converged
    (n,): the secondary solve converged and the knee flexion is balanced; pf_force,
    tf_force [N]; quad_force [N] (the balancing quadriceps total); knee_torque [N m] left
    on the prescribed flexion; external_fx [N]; solve_s (n,) wall and solve_cpu_s CPU [s]
    per frame (all its solves); frame_check: the measured transforms' rigidity errors;
    coordinate_err (n,): max |predicted from body transforms - the solver's own knee_r /
    pf_r coordinates| [rad or m] (0 up to round-off: the shared function is the model's
    convention)."""

    condition: str
    names: tuple[str, ...]
    flexion_deg: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray
    converged: np.ndarray
    pf_force: np.ndarray
    tf_force: np.ndarray
    quad_force: np.ndarray
    external_fx: np.ndarray
    solve_s: np.ndarray
    knee_torque: np.ndarray | None = None
    solve_cpu_s: np.ndarray | None = None
    frame_check: dict | None = None
    coordinate_err: np.ndarray | None = None


DMRI_BASE_POSE = {"pelvis_tilt": np.radians(90.0), "hip_flex_r": np.radians(20.0),
                  "ankle_flex_r": np.radians(-30.0)}


def measured_transforms(data_dir: str | Path, condition: str) -> dict[str, np.ndarray]:
    """{body: (n, 4, 4)} of the dynamic-MRI file of ``condition`` (femur_distal_r,
    tibia_proximal_r, patella_r required)."""
    from readysim_mj.io.table import body_transforms, read_table

    path = Path(data_dir) / "lenhart2015" / "dynamic_mri" / f"{condition}_body_transformations.sto"
    if not path.is_file():
        raise MissingFileError(f"dynamic-MRI file for condition {condition!r} not found", path)
    bt = body_transforms(read_table(path))
    for b in KNEE_BODIES:
        if b not in bt:
            raise MissingFileError(f"no transforms of body {b!r} in the file", path)
    return {b: bt[b] for b in KNEE_BODIES}


def frame_check(T: dict[str, np.ndarray]) -> dict[str, float]:
    """Rigidity of measured transforms: max |R^T R - I|, max |det R - 1|, max |last row -
    (0 0 0 1)| over bodies and frames, and the femur-patella origin distance range [m]."""
    orth = det = row = 0.0
    for M in T.values():
        R = M[:, :3, :3]
        orth = max(orth, float(np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max()))
        det = max(det, float(np.abs(np.linalg.det(R) - 1).max()))
        row = max(row, float(np.abs(M[:, 3] - [0, 0, 0, 1]).max()))
    dp = np.linalg.norm(T["patella_r"][:, :3, 3] - T["femur_distal_r"][:, :3, 3], axis=1)
    return {"orthonormality_err": orth, "det_err": det, "last_row_err": row,
            "femur_patella_dist_min_m": float(dp.min()), "femur_patella_dist_max_m": float(dp.max())}


def measured_dmri(data_dir: str | Path, condition: str) -> dict[str, np.ndarray]:
    """knee_r and pf_r coordinates of the dynamic-MRI frames of ``condition``."""
    T = measured_transforms(data_dir, condition)
    return knee_coordinates(*(T[b] for b in KNEE_BODIES))


def inertia_force(flexion_deg: np.ndarray) -> np.ndarray:
    """F_x [N] of the protocol at the phase whose flexion is ``flexion_deg``: flexion =
    5 + 20 (1 - cos(pi t)) deg, so cos(pi t) = 1 - (flexion - 5) / 20, clipped to [-1, 1]
    (the measured flexion overshoots the nominal 5..45 deg a little)."""
    cos_pt = np.clip(1.0 - (np.asarray(flexion_deg, float) - 5.0) / 20.0, -1.0, 1.0)
    return (15.0 * cos_pt - 3.0) / 0.35


def contact_gaps(pkg, T_pf: np.ndarray, T_tf: np.ndarray, near: float = 0.004) -> np.ndarray:
    """Approximate signed gap [m] between the femoral cartilage and the patellar / tibial
    cartilage at relative poses T_pf, T_tf ((n, 4, 4): patella_r, tibia_proximal_r in
    femur_distal_r): for each casting triangle centre, the nearest femoral triangle centre
    and the offset along that triangle's normal; the minimum over centres within ``near``
    (NaN: none that close). Negative: the undeformed surfaces overlap. (n, 2) [pf, tf]."""
    from scipy.spatial import cKDTree

    from readysim_mj.knee.contact_ef import load_ef_mesh

    meshes = {m["name"]: m for m in pkg.meta.get("contact", {}).get("meshes", [])}
    by_body = {m["body"]: load_ef_mesh(m) for m in meshes.values()}
    need = ("femur_distal_r", "patella_r", "tibia_proximal_r")
    if any(b not in by_body for b in need):
        raise ModelError(f"contact meshes on {need} needed, the package has {sorted(by_body)}")
    fem = by_body["femur_distal_r"]
    tree = cKDTree(fem.centres)
    out = np.full((len(T_pf), 2), np.nan)
    for k, (mesh, Ts) in enumerate(((by_body["patella_r"], T_pf), (by_body["tibia_proximal_r"], T_tf))):
        for i, T in enumerate(np.asarray(Ts, float)):
            if not np.all(np.isfinite(T)):
                continue
            c = mesh.centres @ T[:3, :3].T + T[:3, 3]
            d, j = tree.query(c, distance_upper_bound=near)
            ok = np.isfinite(d)
            if ok.any():
                out[i, k] = float(np.min(np.einsum("ij,ij->i", c[ok] - fem.centres[j[ok]], fem.normals[j[ok]])))
    return out


def dmri_gaps(pkg, r) -> dict[str, np.ndarray]:
    """``contact_gaps`` of a DmriResult's measured and predicted poses: {"measured",
    "predicted"}: (n, 2) [m] (columns: patellofemoral, tibiofemoral)."""
    from readysim_mj.knee.kinematics import compose_zxy

    out = {}
    for what, X in (("measured", r.measured), ("predicted", r.predicted)):
        tf = np.stack([compose_zxy(x[:6]) if np.all(np.isfinite(x)) else np.full((4, 4), np.nan) for x in X])
        pf = np.stack([compose_zxy(x[6:]) if np.all(np.isfinite(x)) else np.full((4, 4), np.nan) for x in X])
        out[what] = contact_gaps(pkg, pf, tf)
    return out


def predicted_coordinates(pkg, e: Equilibrium, _cache: dict = {}) -> dict[str, float]:  # noqa: B006
    """``knee_coordinates`` of the model's body transforms at the solution ``e``."""
    import mujoco

    hit = _cache.get(id(pkg.model))
    if hit is None or hit[0] is not pkg.model:
        _cache.clear()
        hit = (pkg.model, mujoco.MjData(pkg.model), pkg.coordinate_map())
        _cache[id(pkg.model)] = hit
    m, d, cmap = hit
    c = dict(zip(e.coordinate_names, e.coordinates, strict=True))
    d.qpos[:] = cmap.qpos(c)
    mujoco.mj_kinematics(m, d)
    return model_knee_coordinates(m, d)


def dynamic_mri(
    pkg,
    data_dir: str | Path,
    condition: str,
    *,
    frames: Sequence[int] | None = None,
    balance: bool = True,
    tol_knee_torque: float = 0.05,
) -> DmriResult:
    """Predicted vs measured knee kinematics for the dynamic-MRI ``condition``
    ("passive" or "inertia"); ``frames`` selects frame indices (default: all).

    Supine pose (DMRI_BASE_POSE), knee flexion the measured one, gravity on. Both
    conditions: a quadriceps total (by PCSA) balances the knee flexion torque (the leg's
    own weight; plus, for "inertia", F_x on tibia_r at (0, -0.35, 0) along its x axis);
    ``balance=False``: no muscle force at all (the old behaviour)."""
    if condition not in ("passive", "inertia"):
        raise ReadySimError(f"condition must be 'passive' or 'inertia', found {condition!r}")
    T = measured_transforms(data_dir, condition)
    fcheck = frame_check(T)
    meas = knee_coordinates(*(T[b] for b in KNEE_BODIES))
    names = KNEE_NAMES + PF_NAMES
    M = np.stack([meas[n] for n in names], axis=1)
    idx = np.arange(M.shape[0]) if frames is None else np.asarray(frames, int)
    if idx.size and (idx.min() < 0 or idx.max() >= M.shape[0]):
        raise ReadySimError(f"frames must be in 0..{M.shape[0] - 1}, found {idx.min()}..{idx.max()}")
    M = M[idx]
    n = len(idx)
    flex = np.degrees(M[:, 0])
    fx = inertia_force(flex) if condition == "inertia" else np.zeros(n)
    order = np.argsort(flex)  # frames in order of flexion so each warm start is a neighbour
    pred = np.full((n, len(names)), np.nan)
    conv = np.zeros(n, bool)
    pf, tf, quad, tq, ts, tc, cerr = (np.full(n, np.nan) for _ in range(7))
    prev, F, slope = None, 0.0, None
    for i in order:
        pose = {**DMRI_BASE_POSE, "knee_flex_r": float(M[i, 0])}
        ext = ((BodyLoad("tibia_r", force=(float(fx[i]), 0.0, 0.0), point=(0.0, -0.35, 0.0)),)
               if condition == "inertia" else ())
        loads = Loads(external=ext)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            if balance:
                qb = solve_quad_balanced(pkg, pose, loads, init=prev,
                                         force0=F if prev is not None else DMRI_FIRST_QUAD_FORCE,
                                         slope0=slope,
                                         tol=tol_knee_torque)
                e, ok = qb.equilibrium, qb.balanced
                F, slope = qb.force, qb.slope
                quad[i], tq[i] = qb.force, qb.knee_torque
            else:
                e = solve_secondary(pkg, pose, loads, init=prev)
                ok = True
                quad[i], tq[i] = 0.0, knee_torque(pkg, e, loads)
        except ReadySimError:
            continue
        ts[i], tc[i] = time.perf_counter() - t0, time.process_time() - c0
        pc = predicted_coordinates(pkg, e)
        pred[i] = [pc[k] for k in names]
        cerr[i] = max(abs(pc[k] - e.coordinate(k)) for k in names)
        conv[i] = e.converged and ok
        pf[i] = _contact(e, "pf_contact", "magnitude")
        tf[i] = _contact(e, "tf_contact", "magnitude")
        if e.converged:
            prev = e
    return DmriResult(condition, names, flex, M, pred, conv, pf, tf, quad, fx, ts, tq, tc, fcheck,
                      cerr)
