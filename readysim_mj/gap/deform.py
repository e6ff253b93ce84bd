"""Knee deformability for the gap pipeline: the secondary knee coordinates settled per frame.

The baseline pipeline prescribes the secondary coordinates q_s by a cubic spline of knee
flexion (the knee table, settled once under a standard load). Here each frame i is settled
under its own loads, primary coordinates held at the frame's pose:

    r(q_s) = 0  (ligaments + cartilage contact + muscle tensions F_i + plate loads + gravity)

with :func:`readysim_mj.knee.equilibrium.solve_secondary` (the run's
:func:`~readysim_mj.gap.pipeline.contact_law`, by default ``'auto'``: the elastic foundation
where every contact pair names two meshes, else MuJoCo's soft contact of the model's pairs;
on the built-in model, primitive geoms: MuJoCo contact; ``'ef'`` in a twin's truth whose
withheld effects include a contact effect). Quasi-static: the
segments' inertial loads are left out. Frames are settled in time order, each warm-started
from the previous one; with ``step`` > 1 every step-th frame (and the last) is settled and the
offsets in between are a cubic spline in time. The result is the offset
``settled - prescribed`` (n, nc) (zero on primary coordinates), which the pipeline adds,
scaled by the effect's share, to the prescribed coordinates. Results are cached per model,
poses, forces and loads (the diagnosis evaluates the same offsets at many shares).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from readysim_mj.errors import ModelError, SolverError
from readysim_mj.gap.pipeline import contact_law

__all__ = ["KneeSettle", "settle_frames", "can_settle", "SETTLE_STEP"]

SETTLE_STEP = 2  # frames: settle every 2nd frame, a spline in time in between
TOL_FORCE = 0.5  # N
TOL_TORQUE = 0.05  # N m
RETRY_NORM = 10.0  # a warm-started solve ending above this residual norm is retried cold
_CACHE: dict[str, KneeSettle] = {}
_CACHE_MAX = 8


@dataclass(frozen=True)
class KneeSettle:
    """Per-frame settled secondary knee coordinates.

    offsets (n, nc): settled - prescribed coordinates [rad, m] (primary columns zero);
    secondary: the settled coordinate names; frames (k,): the frames solved; converged (k,),
    residual_norm (k,) (max |r| / tolerance, <= 1: converged); tol_force [N], tol_torque
    [N m]; contact_model: 'ef' or 'mujoco' (what the equilibrium balanced), contact_note;
    cpu_s: process CPU time of the solves."""

    offsets: np.ndarray
    secondary: tuple[str, ...]
    frames: np.ndarray
    converged: np.ndarray
    residual_norm: np.ndarray
    tol_force: float
    tol_torque: float
    contact_model: str
    contact_note: str
    cpu_s: float

    def summary(self) -> dict[str, Any]:
        return {"solver": "readysim_mj.knee.equilibrium.solve_secondary",
                "contact_model": self.contact_model, "contact_note": self.contact_note,
                "secondary": list(self.secondary), "frames_settled": int(self.frames.size),
                "frames_converged": int(self.converged.sum()),
                "max_residual_norm": float(np.max(self.residual_norm)) if self.residual_norm.size else 0.0,
                "tol_force_n": self.tol_force, "tol_torque_nm": self.tol_torque,
                "quasi_static": True, "cpu_s": round(self.cpu_s, 2)}


def _secondary(inp: Any) -> tuple[str, ...]:
    from readysim_mj.knee.equilibrium import secondary_names

    return secondary_names(inp.meta)


def can_settle(inp: Any) -> bool:
    """True when the run's model has secondary coordinates, ligaments and contact pairs."""
    return bool(_secondary(inp)) and bool(inp.meta.get("ligaments")) and inp.model.npair > 0


def _body_loads(inp: Any, i: int, data: Any) -> tuple:
    """The frame's plate loads (COP correction applied) as equilibrium BodyLoads."""
    from readysim_mj.gap.pipeline import _loads
    from readysim_mj.knee.equilibrium import BodyLoad

    ld = _loads(inp)
    out = []
    for k in range(ld.k):
        f, p, tq = ld.force[i, k], ld.point[i, k], ld.torque[i, k]
        if not np.any(f) and not np.any(tq):
            continue
        body, ff, pf = ld.bodies[k], ld.force_frame[k], ld.point_frame[k]
        if ff == "ground" and pf == "ground":
            if not ld.has_point[k]:
                bid = mujoco.mj_name2id(inp.model, mujoco.mjtObj.mjOBJ_BODY, body)
                p = data.xpos[bid]
            out.append(BodyLoad(body, tuple(f), tuple(tq), tuple(p), frame="world"))
        elif ff == body and pf == body:
            out.append(BodyLoad(body, tuple(f), tuple(tq), tuple(p) if ld.has_point[k] else (0.0, 0.0, 0.0),
                                frame="body"))
        else:
            raise ModelError(f"load {ld.names[k]!r}: knee settling takes forces and points both in "
                             f"'ground' or both in the body's frame, found {ff!r} / {pf!r}")
    return tuple(out)


def _key(inp: Any, q: np.ndarray, force: np.ndarray, step: int) -> str:
    h = hashlib.sha1()
    m = inp.model
    for arr in (m.tendon_stiffnesspoly, m.tendon_lengthspring, m.pair_solref, m.pair_solimp,
                m.body_mass, m.site_pos, np.asarray(q), np.asarray(force), inp.loads.force,
                inp.loads.point, inp.cop_offset):
        h.update(np.ascontiguousarray(arr, float).tobytes())
    h.update(repr((step, inp.hill.names, TOL_FORCE, TOL_TORQUE, contact_law(inp),
                   (inp.meta.get("contact") or {}).get("ef_modulus_scale", 1.0))).encode())
    return h.hexdigest()


def settle_frames(inp: Any, q: np.ndarray, muscle_force: np.ndarray,
                  step: int = SETTLE_STEP) -> KneeSettle:
    """Settle the secondary coordinates of every ``step``-th frame of ``q`` (n, nc) under the
    frame's muscle tensions ``muscle_force`` (n, M, of ``inp.hill.names``), plate loads and
    gravity; offsets from ``q``'s (prescribed) secondary coordinates, splined in time between
    settled frames. Raises ModelError when the model cannot be settled, SolverError when no
    frame reaches an equilibrium."""
    from scipy.interpolate import CubicSpline

    from readysim_mj.knee.equilibrium import Loads, ModelView, solve_secondary

    if not can_settle(inp):
        raise ModelError("knee settling needs secondary knee coordinates (meta['coordinates'] "
                         "roles), ligaments and contact pairs; this model lacks them")
    q = np.asarray(q, float)
    force = np.asarray(muscle_force, float)
    n = q.shape[0]
    if force.shape != (n, inp.hill.n) or step < 1:
        raise ModelError(f"settle_frames: expected muscle forces ({n}, {inp.hill.n}) and step >= 1, "
                         f"found {force.shape} and {step}")
    key = _key(inp, q, force, step)
    if key in _CACHE:
        return _CACHE[key]
    c0 = time.process_time()
    cmap = inp.cmap
    names = _secondary(inp)
    sec = np.array([cmap.index(s) for s in names])
    view = ModelView(model=inp.model, cmap=cmap, meta=inp.meta)
    frames = np.unique(np.r_[np.arange(0, n, step), n - 1])
    data = mujoco.MjData(inp.model)
    settled = np.full((frames.size, sec.size), np.nan)
    conv = np.zeros(frames.size, bool)
    norm = np.full(frames.size, np.inf)
    prev, contact, note = None, "", ""
    for j, i in enumerate(frames):
        data.qpos[:] = cmap.qpos(q[i])
        mujoco.mj_kinematics(inp.model, data)
        loads = Loads(external=_body_loads(inp, int(i), data),
                      muscle_forces={m: float(f) for m, f in zip(inp.hill.names, force[i], strict=True)},
                      gravity=True)
        best = None
        for init in ((prev, None) if prev is not None else (None,)):
            try:
                e = solve_secondary(view, q[i], loads, init=init, tol_force=TOL_FORCE,
                                    tol_torque=TOL_TORQUE, max_iter=60, contact=contact_law(inp))
            except SolverError:
                continue
            if best is None or e.residual_norm < best.residual_norm:
                best = e
            if best.residual_norm <= RETRY_NORM:
                break
        if best is None:
            continue
        prev = best
        settled[j] = best.coordinates[sec]
        conv[j], norm[j] = best.converged, best.residual_norm
        contact, note = best.contact_model, best.contact_note
    ok = np.all(np.isfinite(settled), axis=1)
    if not ok.any():
        raise SolverError("knee settling: no frame reached a quasi-static equilibrium")
    delta = settled[ok] - q[frames[ok]][:, sec]
    off = np.zeros_like(q)
    if ok.sum() >= 2:
        off[:, sec] = CubicSpline(frames[ok], delta, axis=0)(np.arange(n))
    else:
        off[:, sec] = delta[0]
    out = KneeSettle(offsets=off, secondary=names, frames=frames[ok], converged=conv[ok],
                     residual_norm=norm[ok], tol_force=TOL_FORCE, tol_torque=TOL_TORQUE,
                     contact_model=contact, contact_note=note, cpu_s=time.process_time() - c0)
    if len(_CACHE) >= _CACHE_MAX:
        _CACHE.pop(next(iter(_CACHE)))
    _CACHE[key] = out
    return out
