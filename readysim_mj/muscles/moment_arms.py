"""Muscle moment arms: tendon excursion and the effective moment arm of a deformable knee.

Two definitions, both in metres, both with OpenSim's sign (positive: the muscle's tension
drives the coordinate in its positive direction, e.g. a knee flexor about ``knee_flex_r``):

- **Tendon (excursion) moment arm** ``r = -dL/dq``: L the muscle's path length, q one
  coordinate, every other coordinate held. MuJoCo gives ``dL/dqpos`` (the tendon Jacobian);
  the coordinate map gives ``dqpos/dq`` exactly (OpenSim's coupling functions), so
  ``dL/dq = J_ten @ J_map`` chain-rules through coupled coordinates (gait2392's knee
  translations, which follow knee flexion).

- **Effective moment arm** ``r_eff = -d tau / dF`` (chapter 3 of the dissertation, 3.3.4:
  "the partial derivative of knee torque with respect to force by applying small
  perturbations to muscle forces"). tau is the generalized force on the coordinate (knee
  flexion) that holds the pose, the knee's secondary coordinates (5 TF + 6 PF) free and
  re-solved to quasi-static equilibrium (``solve_secondary``) after the muscle's tension is
  changed by +-dF from a base load state. The muscle's own torque is -tau, hence the minus
  sign. On a rigid joint r_eff equals the tendon moment arm (tau = dL/dq F + const). With a
  deformable knee it adds the change of the secondary pose under the force (the tibia's AP
  translation under hamstring pull; the patella's motion under quadriceps pull, through
  which the quadriceps, whose path ends on the patella, act on the tibia at all):
  ``r_eff = -dL/dq + K_qs K_ss^-1 dL/dq_s`` to first order.

  "Passive" moment arms: the base state is passive flexion (minimal activations), so only
  the perturbed muscle's small force is added. "Active": the base state is a maximal
  isometric contraction (the other muscles at their max-isometric forces), so the knee is
  already displaced and stiffened by them. Base loads given as tensions
  (``Loads.muscle_forces``, e.g. Hill forces of the state, as chapter 3 does) stay fixed while
  the knee deforms; loads given as activations (MuJoCo muscle actuators) follow the muscle
  lengths, so they are only as good as the actuators' fit (an unfitted actuator whose
  lengthrange spans a few mm makes the slope meaningless).

  By reciprocity (Maxwell-Betti: the equilibrium's stiffness matrix is symmetric for
  conservative forces), -d tau/dF at fixed pose equals the tendon excursion -dL/dtheta along
  the quasi-static path at fixed loads; the tests check the two against each other.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import mujoco
import numpy as np

from readysim_mj.errors import ModelError, ReadySimError, SolverError

__all__ = [
    "MomentArms",
    "EffectiveMomentArms",
    "tendon_moment_arms",
    "tendon_lengths",
    "effective_moment_arms",
    "holding_force",
    "with_roles",
]

DEFAULT_DF = 10.0  # N: force perturbation of the effective moment arm
TOL_FORCE = 1e-2  # N: equilibrium tolerance of the solves (r_eff error ~ 0.05 m x tol / dF ~ 0.05 mm)
TOL_TORQUE = 1e-3  # N m


# ----------------------------------------------------------------------------- tendon moment arms


@dataclass(frozen=True)
class MomentArms:
    """Tendon moment arms over a pose sweep.

    poses (n, ncoord): the full coordinate vectors [rad, m] in ``pose_coordinates`` order;
    muscle_names (m,), coordinate_names (k,); length (n, m): path lengths [m];
    moment_arm (n, m, k): -dL/dq [m for rotational q; dimensionless for translational q].
    """

    pose_coordinates: tuple[str, ...]
    poses: np.ndarray
    muscle_names: tuple[str, ...]
    coordinate_names: tuple[str, ...]
    length: np.ndarray
    moment_arm: np.ndarray

    def of(self, muscle: str, coordinate: str) -> np.ndarray:
        """(n,) moment arm of ``muscle`` about ``coordinate`` over the poses."""
        try:
            i, j = self.muscle_names.index(muscle), self.coordinate_names.index(coordinate)
        except ValueError:
            raise ModelError(f"no moment arm of {muscle!r} about {coordinate!r}; muscles "
                             f"{list(self.muscle_names)}, coordinates {list(self.coordinate_names)}") from None
        return self.moment_arm[:, i, j]


def _tendon_ids(pkg, muscles: Sequence[str] | None) -> tuple[tuple[str, ...], np.ndarray]:
    """Muscle names and their tendon ids; a name may be a package muscle or any tendon."""
    by_name = {m["name"]: m for m in pkg.meta.get("muscles", [])}
    names = tuple(by_name) if muscles is None else tuple(muscles)
    if not names:
        raise ModelError("no muscles to compute moment arms of (the package lists none)", pkg.path)
    ids = []
    for n in names:
        tname = by_name[n].get("tendon", n) if n in by_name else n
        tid = mujoco.mj_name2id(pkg.model, mujoco.mjtObj.mjOBJ_TENDON, str(tname))
        if tid < 0:
            raise ModelError(f"unknown muscle {n!r}: neither a package muscle nor a tendon of the model",
                             pkg.path)
        ids.append(tid)
    return names, np.array(ids, int)


def _pose_matrix(cmap, poses: Any) -> np.ndarray:
    """(n, ncoord) coordinate vectors from a dict, a list of dicts, a vector or a matrix."""
    if isinstance(poses, Mapping):
        return cmap.as_vector(dict(poses))[None, :]
    if isinstance(poses, np.ndarray) or (isinstance(poses, Sequence) and poses and
                                         not isinstance(poses[0], Mapping)):
        try:
            v = np.asarray(poses, float)
        except (TypeError, ValueError):
            raise ModelError("poses must be dicts of coordinates or numeric vectors") from None
        v = np.atleast_2d(v)
        if v.ndim != 2 or v.shape[1] != len(cmap.coordinates):
            raise ModelError(f"poses must have {len(cmap.coordinates)} coordinates per row, found shape "
                             f"{np.shape(poses)}")
        return v
    if isinstance(poses, Sequence):
        if not poses:
            raise ModelError("no poses given")
        return np.stack([cmap.as_vector(dict(p)) for p in poses])
    raise ModelError(f"poses must be a dict, a list of dicts or an array, found {type(poses).__name__}")


def _at_pose(m, d, qpos: np.ndarray) -> None:
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    mujoco.mj_tendon(m, d)


def tendon_lengths(pkg, poses: Any, muscles: Sequence[str] | None = None) -> np.ndarray:
    """(n, m) path lengths [m] of ``muscles`` at ``poses`` (kinematics and wrapping only)."""
    cmap = pkg.coordinate_map()
    Q = _pose_matrix(cmap, poses)
    _, tids = _tendon_ids(pkg, muscles)
    m = pkg.model
    d = mujoco.MjData(m)
    out = np.zeros((len(Q), len(tids)))
    for i, q in enumerate(Q):
        _at_pose(m, d, cmap.qpos(q))
        out[i] = d.ten_length[tids]
    return out


def tendon_moment_arms(pkg, poses: Any, muscles: Sequence[str] | None = None,
                       coordinates: Sequence[str] | None = None) -> MomentArms:
    """Tendon moment arms -dL/dq of ``muscles`` (default: all the package's) about
    ``coordinates`` (default: every unlocked coordinate) at each of ``poses`` (a dict, a list
    of dicts or an (n, ncoord) array): ``dL/dq = J_ten(qpos) @ dqpos/dq``, exact through the
    coordinate map's couplings."""
    from readysim_mj.knee.ligaments import tendon_jacobian

    cmap = pkg.coordinate_map()
    m = pkg.model
    if m.nq != m.nv:
        raise ModelError(f"moment arms need a model of hinges and slides (nq == nv), found nq={m.nq}, "
                         f"nv={m.nv}", pkg.path)
    Q = _pose_matrix(cmap, poses)
    names, tids = _tendon_ids(pkg, muscles)
    if coordinates is None:
        cidx = np.flatnonzero(~cmap.locked)
    else:
        cidx = np.array([cmap.index(c) for c in coordinates], int)
    d = mujoco.MjData(m)
    L = np.zeros((len(Q), len(tids)))
    R = np.zeros((len(Q), len(tids), len(cidx)))
    for i, q in enumerate(Q):
        _at_pose(m, d, cmap.qpos(q))
        L[i] = d.ten_length[tids]
        R[i] = -tendon_jacobian(m, d)[tids] @ cmap.jacobian(q)[:, cidx]
    return MomentArms(tuple(cmap.coordinates), Q, names, tuple(cmap.coordinates[j] for j in cidx), L, R)


# ----------------------------------------------------------------------------- effective moment arms


def with_roles(pkg, *, secondary: Sequence[str] = (), primary: Sequence[str] = ()):
    """``pkg`` with the coordinates ``secondary`` made secondary (solved) and ``primary`` made
    primary (held), every other role unchanged: a ``ModelView`` sharing the compiled model."""
    from readysim_mj.knee.equilibrium import ModelView

    cmap = pkg.coordinate_map()
    for n in (*secondary, *primary):
        cmap.index(n)
    meta = dict(pkg.meta)
    coords = copy.deepcopy(pkg.meta.get("coordinates", []))
    for c in coords:
        if c["name"] in secondary:
            c["role"] = "secondary"
        elif c["name"] in primary:
            c["role"] = "primary"
    meta["coordinates"] = coords
    return ModelView(model=pkg.model, cmap=cmap, meta=meta, path=getattr(pkg, "path", None))


def holding_force(pkg, coordinates: np.ndarray, loads, coordinate: str = "knee_flex_r",
                  contact: str = "auto") -> float:
    """Generalized force [N m or N] on ``coordinate`` that holds the full coordinate vector
    ``coordinates`` under ``loads`` (zero velocity): ``J_map^T (qfrc_inverse - qfrc_loads)``
    along the coordinate, i.e. what a dynamometer applies; the muscles' torque is its negative
    where the rest of the system is in equilibrium. ``contact``: the contact law, the one the
    pose was solved with (``solve_secondary``): the two laws' contact forces differ at a pose."""
    from readysim_mj.knee.equilibrium import evaluate_residual, secondary_names

    view = pkg if coordinate in secondary_names(pkg.meta) else with_roles(pkg, secondary=(coordinate,))
    r = evaluate_residual(view, np.asarray(coordinates, float), loads, contact=contact)
    return float(r[secondary_names(view.meta).index(coordinate)])


@dataclass(frozen=True)
class EffectiveMomentArms:
    """Effective moment arms r_eff = -d tau / dF over an angle sweep (see the module docstring).

    angles_deg (n,): the coordinate's angles; muscle_names (m,); moment_arm (n, m) [m];
    tendon_moment_arm (n, m) [m]: -dL/dq at the base equilibrium (secondary held), for
    comparison; base_torque (n,) [N m]: the holding generalized force of the base state;
    secondary_names, base_secondary (n, ns): the base equilibrium's secondary coordinates
    [rad, m]; converged (n, m): base and perturbed solves all converged; dF [N]; scheme (see
    ``effective_moment_arms``); held: secondary coordinates held
    at the pose's values; solves: equilibrium solves run; cpu_s: process CPU time [s].
    """

    coordinate: str
    angles_deg: np.ndarray
    muscle_names: tuple[str, ...]
    moment_arm: np.ndarray
    tendon_moment_arm: np.ndarray
    base_torque: np.ndarray
    secondary_names: tuple[str, ...]
    base_secondary: np.ndarray
    converged: np.ndarray
    dF: float
    scheme: str
    held: tuple[str, ...]
    solves: int
    cpu_s: float

    def of(self, muscle: str) -> np.ndarray:
        try:
            return self.moment_arm[:, self.muscle_names.index(muscle)]
        except ValueError:
            raise ModelError(f"no moment arm of {muscle!r}; muscles {list(self.muscle_names)}") from None


def _per_angle(value: Any, n: int, what: str) -> list:
    if value is None or isinstance(value, Mapping) or not isinstance(value, Sequence) or isinstance(value, str):
        return [value] * n
    if len(value) != n:
        raise ModelError(f"{what}: expected one per angle ({n}), found {len(value)}")
    return list(value)


def _loads_per_angle(base_loads: Any, n: int) -> list:
    from readysim_mj.knee.equilibrium import Loads

    if base_loads is None:
        return [Loads(gravity=False)] * n
    if isinstance(base_loads, Loads):
        return [base_loads] * n
    out = _per_angle(list(base_loads), n, "base_loads")
    if not all(isinstance(x, Loads) for x in out):
        raise ModelError("base_loads must be a Loads or one Loads per angle")
    return out


SCHEMES = ("robust", "forward", "central")


def _slope(f: np.ndarray, tau: np.ndarray, scheme: str) -> float:
    """d tau / dF from the base point (f = 0) and the perturbed ones: "forward": the first
    step's secant; "central": (tau(+dF) - tau(-dF)) / 2dF; "robust": the median of all
    pairwise secants (Theil-Sen), which ignores one solve that landed in a neighbouring
    equilibrium (the patella's contact on convex pieces has several within tolerance)."""
    if scheme == "forward":
        return float((tau[1] - tau[0]) / (f[1] - f[0]))
    if scheme == "central":
        return float((tau[1] - tau[2]) / (f[1] - f[2]))
    i, j = np.triu_indices(len(f), 1)
    return float(np.median((tau[j] - tau[i]) / (f[j] - f[i])))


def effective_moment_arms(
    pkg,
    flexion_deg: Sequence[float] | float,
    muscles: Sequence[str] | None = None,
    *,
    base_loads: Any = None,
    dF: float = DEFAULT_DF,
    coordinate: str = "knee_flex_r",
    pose: Mapping[str, float] | Sequence[Mapping[str, float]] | None = None,
    hold: Sequence[str] = (),
    init: Any = None,
    scheme: str = "robust",
    levels: int = 3,
    tol_force: float = TOL_FORCE,
    tol_torque: float = TOL_TORQUE,
    contact: str = "auto",
) -> EffectiveMomentArms:
    """Effective moment arms -d tau/dF of ``muscles`` about ``coordinate`` at each angle of
    ``flexion_deg`` [deg], the secondary coordinates free (except ``hold``, kept at the pose's
    values, e.g. ``("knee_rot_r",)`` with the pose giving the passive-flexion IE rotation).

    base_loads: a ``Loads`` or one per angle (default: no loads, no gravity); each muscle's
    tension is changed by dF steps [N] on top of it (``Loads.muscle_forces``) and the secondary
    coordinates re-solved from the base equilibrium to ``tol_force`` / ``tol_torque``.
    scheme: "robust" (default: tensions +dF, +2dF, ... +levels dF, Theil-Sen slope over them
    and the base), "forward" (+dF only) or "central" (+-dF).
    pose: the other coordinates (a dict or one per angle). init: warm start of the first base
    solve (an Equilibrium) or one per angle; without it, each angle starts from the last.
    contact: the solves' contact model (``solve_secondary``).
    """
    from readysim_mj.knee.equilibrium import Equilibrium, secondary_names, solve_secondary

    c0 = time.process_time()
    if not (np.isfinite(dF) and dF > 0):
        raise ModelError(f"dF must be a positive force [N], found {dF!r}")
    if scheme not in SCHEMES:
        raise ModelError(f"scheme must be one of {SCHEMES}, found {scheme!r}")
    if (scheme == "robust" and levels < 2) or levels < 1:
        raise ModelError(f"levels must be >= 1 (>= 2 for the robust scheme), found {levels!r}")
    ang = np.atleast_1d(np.asarray(flexion_deg, float))
    if ang.ndim != 1 or not np.all(np.isfinite(ang)):
        raise ModelError(f"flexion_deg must be finite angles, found {flexion_deg!r}")
    n = len(ang)
    names, _ = _tendon_ids(pkg, muscles)
    view = with_roles(pkg, primary=tuple(hold)) if hold else pkg
    sec = secondary_names(view.meta)
    if coordinate in sec:
        raise ModelError(f"{coordinate!r} is a secondary coordinate; its moment arm needs it held")
    loads = _loads_per_angle(base_loads, n)
    cmap = pkg.coordinate_map()
    poses = _per_angle(pose, n, "pose")
    inits = _per_angle(init, n, "init") if isinstance(init, Sequence) and not isinstance(init, Mapping) \
        else [init] + [None] * (n - 1)
    R = np.full((n, len(names)), np.nan)
    R0 = np.full((n, len(names)), np.nan)
    tau0 = np.full(n, np.nan)
    X0 = np.full((n, len(sec)), np.nan)
    ok = np.zeros((n, len(names)), bool)
    steps = {"central": (1.0, -1.0), "forward": (1.0,)}.get(scheme) or tuple(float(k) for k in range(1, levels + 1))
    prev: Equilibrium | None = None
    solves = 0

    def solve(p: dict[str, float], ld, guess) -> tuple[np.ndarray, Equilibrium | None, bool]:
        """Full coordinates at equilibrium (the pose itself when nothing is free)."""
        if not sec:
            return cmap.as_vector(p), None, True
        e = solve_secondary(view, p, ld, init=guess, tol_force=tol_force, tol_torque=tol_torque,
                            contact=contact)
        return e.coordinates, e, e.converged

    for i, a in enumerate(ang):
        p = {**dict(poses[i] or {}), coordinate: float(np.radians(a))}
        guess = inits[i] if inits[i] is not None else prev
        try:
            q0, e0, ok0 = solve(p, loads[i], guess)
        except ReadySimError:
            continue
        solves += 1
        prev = e0
        if e0 is not None:
            X0[i] = e0.secondary
        t0 = holding_force(view, q0, loads[i], coordinate, contact=contact)
        tau0[i] = t0
        R0[i] = tendon_moment_arms(pkg, q0[None, :], names, (coordinate,)).moment_arm[0, :, 0]
        for j, mname in enumerate(names):
            fs, taus = [0.0], [t0]
            good = ok0
            for k in steps:
                mf = dict(loads[i].muscle_forces)
                mf[mname] = float(mf.get(mname, 0.0)) + k * dF
                lp = replace(loads[i], muscle_forces=mf)
                try:
                    qk, _, okk = solve(p, lp, e0)
                except SolverError:
                    good = False
                    continue
                solves += 1
                good = good and okk
                fs.append(k * dF)
                taus.append(holding_force(view, qk, lp, coordinate, contact=contact))
            if len(fs) < 2 or (scheme == "central" and len(fs) < 3):
                continue
            R[i, j] = -_slope(np.array(fs), np.array(taus), scheme)
            ok[i, j] = good
    if not np.isfinite(tau0).any():
        raise SolverError(f"effective moment arms: the base equilibrium failed at every angle of {coordinate}")
    return EffectiveMomentArms(coordinate, ang, names, R, R0, tau0, tuple(sec), X0, ok, float(dF), scheme,
                               tuple(hold), solves, time.process_time() - c0)
