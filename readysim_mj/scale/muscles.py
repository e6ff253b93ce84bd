"""Musculotendon parameters after scaling, and the dissertation's 50 % activation force check.

Rescale (OpenSim Muscle::postScale): with L and L' the musculotendon length of muscle i at the
reference pose (the default pose) before and after scaling, k_i = L'/L and the optimal fibre
length and tendon slack length both become k_i times themselves, so their ratio to L is kept.
A ligament whose attachments moved gets L0' = k L0 (OpenSim Blankevoort1991Ligament::
extendPostScale); one whose sites all lie on preserved knee bodies has k = 1 and is untouched.

Check (App. B, ApplyScaling2MSFEModel / L896): the Hill force at 50 % activation (static fibre-
tendon equilibrium, :func:`readysim_mj.muscles.hill_force`) of every muscle at the same
coordinate values in the unscaled and the scaled model; a relative change above 5 % warns.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from readysim_mj.errors import ReadySimError

__all__ = ["FORCE_CHECK_ACTIVATION", "FORCE_CHECK_LIMIT", "ForceCheck", "tendon_lengths", "rescale_paths",
           "force_check", "check_poses"]

FORCE_CHECK_ACTIVATION = 0.5
FORCE_CHECK_LIMIT = 0.05
CHECK_POSE_SPREAD = 0.1  # fraction of each primary coordinate's range around its default


@dataclass(frozen=True)
class ForceCheck:
    """Forces (N) at 50 % activation, per pose (n) and muscle (M), unscaled vs scaled.

    rel_change (n, M): |F' - F| / max(F, a F0), relative to the unscaled force, or to the nominal
    force a F0 (a = 0.5) where the muscle is slack; max_rel_change; worst: (muscle, pose index)."""

    muscles: tuple[str, ...]
    poses: np.ndarray
    force_unscaled: np.ndarray
    force_scaled: np.ndarray
    rel_change: np.ndarray
    max_rel_change: float
    worst: tuple[str, int]


def tendon_lengths(model, qpos: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """(n, len(names)) MuJoCo tendon lengths (m) at each row of ``qpos``."""
    import mujoco

    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, n) for n in names]
    if any(i < 0 for i in ids):
        bad = [n for n, i in zip(names, ids, strict=True) if i < 0]
        raise ReadySimError(f"tendons {bad[:5]} named in the package metadata are absent from the model")
    data = mujoco.MjData(model)
    qp = np.atleast_2d(qpos)
    out = np.zeros((qp.shape[0], len(ids)))
    for k, q in enumerate(qp):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_tendon(model, data)
        out[k] = data.ten_length[ids]
    return out


def rescale_paths(spec, meta: dict[str, Any], l_before: Mapping[str, float], l_after: Mapping[str, float]) -> dict[str, float]:
    """Update muscle l_opt, l_ts (meta) and lengthrange (meta and spec), and ligament slack lengths
    (meta and the two-tendon spring), by k = l_after / l_before. Returns k per path."""
    from readysim_mj.knee.ligaments import set_slack_length

    ks: dict[str, float] = {}
    for m in meta.get("muscles", []):
        t = m.get("tendon", m["name"])
        k = float(l_after[t] / l_before[t])
        ks[m["name"]] = k
        m["optimal_fiber_length"] = float(m["optimal_fiber_length"]) * k
        m["tendon_slack_length"] = float(m["tendon_slack_length"]) * k
        if m.get("lengthrange") is not None:
            m["lengthrange"] = [float(x) * k for x in m["lengthrange"]]
            act = spec.actuator(m.get("actuator", m["name"]))
            if act is not None:
                act.lengthrange = np.array(m["lengthrange"], float)
    for lg in meta.get("ligaments", []):
        tendons = lg.get("tendons") or [lg["name"]]
        k = float(l_after[tendons[0]] / l_before[tendons[0]])
        ks[lg["name"]] = k
        if abs(k - 1.0) < 1e-12:
            continue
        set_slack_length(spec, lg, float(lg["slack_length"]) * k)
    return ks


def path_tendons(meta: Mapping[str, Any]) -> list[str]:
    """Tendon names whose lengths the rescale needs (muscles' and ligaments' first tendon)."""
    names = [m.get("tendon", m["name"]) for m in meta.get("muscles", [])]
    names += [(lg.get("tendons") or [lg["name"]])[0] for lg in meta.get("ligaments", [])]
    return names


def check_poses(package, n: int = 24, seed: int = 0) -> np.ndarray:
    """(n, ncoord) coordinates: the default pose, then primary coordinates drawn within
    ``CHECK_POSE_SPREAD`` of their range around their default (clipped to the range; secondary and
    locked ones at their defaults): the standing-like poses a static trial covers."""
    cmap = package.coordinate_map()
    rng = np.random.default_rng(seed)
    roles = {c["name"]: c.get("role", "primary") for c in package.meta.get("coordinates", [])}
    q = np.tile(cmap.defaults, (n, 1))
    for i, c in enumerate(cmap.coordinates):
        lo, hi = cmap.ranges[i]
        if roles.get(c) != "primary" or cmap.locked[i] or not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
            continue
        d = cmap.defaults[i]
        half = CHECK_POSE_SPREAD * (hi - lo)
        q[1:, i] = np.clip(rng.uniform(d - half, d + half, n - 1), lo, hi)
    return q


def _hill(meta_muscles: Sequence[Mapping[str, Any]]):
    from readysim_mj.muscles.hill import params_from_osim

    shims = [
        SimpleNamespace(
            name=m["name"], type=m.get("type", "Millard2012EquilibriumMuscle"),
            max_isometric_force=m["max_isometric_force"], optimal_fiber_length=m["optimal_fiber_length"],
            tendon_slack_length=m["tendon_slack_length"],
            pennation_angle_at_optimal=m.get("pennation_angle_at_optimal", 0.0),
            max_contraction_velocity=m.get("max_contraction_velocity", 10.0),
            params=dict(m.get("params", {})), curves=m.get("curves", {}),
        )
        for m in meta_muscles
    ]
    return params_from_osim(shims)


def force_check(unscaled, scaled, coords: np.ndarray) -> ForceCheck | None:
    """Hill forces at 50 % activation at the coordinates ``coords`` (n, ncoord) in both packages
    (None when the package has no muscles)."""
    from readysim_mj.muscles.hill import hill_force

    mus_u = list(unscaled.meta.get("muscles", []))
    mus_s = list(scaled.meta.get("muscles", []))
    if not mus_u:
        return None
    names = [m["tendon"] for m in mus_u]
    lu = tendon_lengths(unscaled.model, unscaled.coordinate_map().qpos(coords), names)
    ls = tendon_lengths(scaled.model, scaled.coordinate_map().qpos(coords), names)
    pu, ps = _hill(mus_u), _hill(mus_s)
    fu = hill_force(pu, lu, 0.0, FORCE_CHECK_ACTIVATION, tendon="model").tendon_force
    fs = hill_force(ps, ls, 0.0, FORCE_CHECK_ACTIVATION, tendon="model").tendon_force
    denom = np.maximum(np.abs(fu), FORCE_CHECK_ACTIVATION * pu.max_isometric_force[None, :])
    rel = np.abs(fs - fu) / denom
    k = np.unravel_index(int(np.argmax(rel)), rel.shape)
    return ForceCheck(
        muscles=tuple(m["name"] for m in mus_u), poses=np.asarray(coords, float), force_unscaled=fu,
        force_scaled=fs, rel_change=rel, max_rel_change=float(rel.max()), worst=(mus_u[k[1]]["name"], int(k[0])),
    )
