"""MuJoCo muscle actuators tuned to the Hill-type reference (``readysim-mj muscles fit``).

MuJoCo 4.0's muscle (gain/bias type ``muscle``, prm = range(2), force, scale, lmin, lmax, vmax,
fpmax, fvmax) maps the tendon length l to a normalised length and the tendon speed v to a
normalised speed

    L0 = (lr1 - lr0) / (r1 - r0),  x = r0 + (l - lr0) / L0,  w = v / (L0 vmax)

(lr = actuator lengthrange, r = range) and pulls with tension T = F (FL(x) FV(w) act + FP(x)):

- FL: 0 outside [lmin, lmax]; with a = (lmin + 1)/2, b = (1 + lmax)/2 it is 0.5 s^2 on
  [lmin, a] (s = (x - lmin)/(a - lmin)), 1 - 0.5 s^2 on [a, 1] (s = (1 - x)/(1 - a)) and on
  [1, b] (s = (x - 1)/(b - 1)), 0.5 s^2 on [b, lmax] (s = (lmax - x)/(lmax - b));
- FV: 0 for w <= -1, (w + 1)^2 for w <= 0, fvmax - (y - w)^2 / y for w <= y = fvmax - 1, then
  fvmax;
- FP (measured on MuJoCo 4.0.1, not the cubic of older releases): 0 for x <= 1,
  0.5 fpmax ((x - 1)/(b - 1))^2 on [1, b], 0.5 fpmax (1 + 2 (x - b)/(b - 1)) above b.

The gain (FL FV, from ``gainprm``) and the bias (FP, from ``biasprm``) are separate MuJoCo
functions (mju_muscleGain, mju_muscleBias) with separate parameter vectors that share only the
actuator's lengthrange. MJCF's ``<muscle>`` writes one vector into both, which ties the passive
curve's onset to the active curve's peak (x = 1) and its width to lmax; Millard's passive fibre
curve starts near the fibre's optimal length, but along the tendon (compliant tendon, pennation)
it does not start at the active peak, and its stiffness is not tied to the active curve's width.
The fit therefore gives the bias its own range and lmax (``MujocoMuscleParams.passive_onset``:
the tendon length where FP starts, ``passive_width``: the tendon lengthening over which it rises
to fpmax / 2) while the actuator stays a MuJoCo muscle (dyntype, gaintype and biastype muscle;
written as ``<general ... gaintype="muscle" biastype="muscle">``). ``passive="coupled"`` keeps
biasprm = gainprm (what ``<muscle>`` can write).

``mujoco_tension`` evaluates this vectorised; ``verify_against_mj_forward`` checks it against
``mj_forward`` on the package model (agreement ~1e-13 F0). The actuator's ``damping`` (MuJoCo
4.0: a viscous force -d v on its tendon, in qfrc_passive) stands in for Millard's fibre damping,
so the tension compared with the Hill model is T + d v.

The fit, per muscle: least squares of (T_mujoco - F_hill) / F0 over a full-factorial grid of the
coordinates the muscle crosses (primary rotational coordinates whose change moves the tendon;
everything else at its default) x activations {0.05, 0.5, 1} x tendon speeds {0, +-0.25 v_max
l_opt}, Hill force along the tendon from ``hill_force`` (compliant tendon by default: OpenSim's
Millard default; at nonzero speed the fibre takes OpenSim's stiffness share of the speed). Free:
L_T and L0 of the mapping (stored as ``range`` with lengthrange = the tendon's min/max over the
grid: only the affine map matters), force, lmin, lmax, vmax, fpmax, fvmax, damping and the passive
curve's onset and width. One bounded least squares (scipy ``least_squares``, trust-region
reflective) over all of them and all activations and speeds at once; the zero-speed rows weigh
``STATIC_WEIGHT`` times a moving row (the zero-speed error is what ``validate muscle-fit``
scores; the speeds keep vmax, fvmax and the damping determined). It starts from the coupled fit's
optimum (the same curve: onset at x = 1, width (lmax - 1)/2 L0; where that lies inside the free
fit's bounds the result is no worse on the fitting grid) and from the Hill fibre's own passive
onset. Errors are measured on a second grid midway between the fitting grid's nodes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Literal

import numpy as np

from readysim_mj.errors import ModelError, ReadySimError

__all__ = [
    "ACTIVATIONS",
    "SPEED_FRACTION",
    "STATIC_WEIGHT",
    "MujocoMuscleParams",
    "MuscleSamples",
    "MuscleFit",
    "FitResult",
    "mujoco_tension",
    "hill_params_from_meta",
    "crossed_coordinates",
    "muscle_samples",
    "fit_muscle",
    "fit_model",
    "apply_fit",
    "fit_package",
    "verify_against_mj_forward",
]

_dc = dataclass(frozen=True)
_MINVAL = 1e-15  # mjMINVAL
ACTIVATIONS = (0.05, 0.5, 1.0)
SPEED_FRACTION = 0.25  # moderate tendon speed, in v_max l_opt
#: residual weight of a zero-speed sample relative to a moving one (cost weight: its square)
STATIC_WEIGHT = 2.0
PassiveMode = Literal["free", "coupled"]
SECONDARY_HALF_RANGE = 0.6  # rad, sampling half-width of a secondary coordinate (fallback only)
#: grid nodes per crossed coordinate, by the number of coordinates crossed
_NODES = {1: 41, 2: 21, 3: 11, 4: 7, 5: 5}
_NODES_QUICK = {1: 15, 2: 9, 3: 5, 4: 4, 5: 3}
TendonMode = Literal["rigid", "compliant", "model"]


@_dc
class MujocoMuscleParams:
    """One MuJoCo muscle: range (L0 units), force F (N), lmin, lmax, vmax (L0/s), fpmax, fvmax,
    lengthrange (m, the tendon lengths mapped to ``range``), actuator damping (N s/m), and the
    passive curve's own onset (m, tendon length where FP starts) and width (m, tendon lengthening
    from the onset to FP = fpmax / 2); onset/width None: biasprm = gainprm (MJCF ``<muscle>``)."""

    range: tuple[float, float]
    force: float
    lmin: float
    lmax: float
    vmax: float
    fpmax: float
    fvmax: float
    lengthrange: tuple[float, float]
    damping: float = 0.0
    passive_onset: float | None = None
    passive_width: float | None = None

    @property
    def prm(self) -> np.ndarray:
        """gainprm[:9] (scale 200, unused while force > 0); also biasprm when coupled."""
        return np.array([self.range[0], self.range[1], self.force, 200.0, self.lmin, self.lmax,
                         self.vmax, self.fpmax, self.fvmax], float)

    @property
    def bias_prm(self) -> np.ndarray:
        """biasprm[:9]: the gain's vector with range and lmax moved so that x_bias = 1 at
        ``passive_onset`` and b_bias = (1 + lmax_bias)/2 at onset + width (same L0)."""
        p = self.prm
        if self.passive_onset is None or self.passive_width is None:
            return p
        L0 = self.L0
        lt = self.passive_onset - L0
        p[0] = (self.lengthrange[0] - lt) / L0
        p[1] = (self.lengthrange[1] - lt) / L0
        p[5] = 1.0 + 2.0 * self.passive_width / L0
        return p

    @property
    def L0(self) -> float:
        return (self.lengthrange[1] - self.lengthrange[0]) / max(_MINVAL, self.range[1] - self.range[0])

    @property
    def LT(self) -> float:
        return self.lengthrange[0] - self.range[0] * self.L0

    def as_dict(self) -> dict[str, Any]:
        return {"range": list(self.range), "force": self.force, "lmin": self.lmin, "lmax": self.lmax,
                "vmax": self.vmax, "fpmax": self.fpmax, "fvmax": self.fvmax,
                "lengthrange": list(self.lengthrange), "damping": self.damping,
                "L0": self.L0, "LT": self.LT, "passive_onset": self.passive_onset,
                "passive_width": self.passive_width, "biasprm": self.bias_prm.tolist()}


@_dc
class MuscleSamples:
    """Tendon lengths (m) of one muscle over its pose grid, shape (N,), and the grid itself."""

    name: str
    coordinates: tuple[str, ...]
    poses: np.ndarray  # (N, ncoord), all coordinates of the package
    lengths: np.ndarray  # (N,)


@_dc
class MuscleFit:
    """Fit of one muscle. ``rms``/``max_abs``: (T_mujoco - F_hill)/F0 on the validation grid at
    zero speed (activations 0.05/0.5/1); ``rms_dynamic``: also at +-0.25 v_max l_opt;
    ``rms_by_activation``: zero speed, per activation; ``rms_vs_rigid``: the same fit against the
    rigid-tendon Hill model; ``rms_rigid_fit``: a fit to the rigid-tendon Hill model (how much of
    the error the tendon's compliance causes); ``rms_before``: the package's parameters before."""

    name: str
    params: MujocoMuscleParams
    tendon: str
    coordinates: tuple[str, ...]
    n_poses: int
    rms: float
    max_abs: float
    rms_dynamic: float
    rms_by_activation: tuple[float, ...]
    rms_vs_rigid: float
    rms_rigid_fit: float
    rms_before: float
    matched: bool
    reason: str
    cost_evaluations: int

    def as_dict(self) -> dict[str, Any]:
        return {"params": self.params.as_dict(), "tendon": self.tendon,
                "coordinates": list(self.coordinates), "n_poses": self.n_poses,
                "force_rms_norm": self.rms, "force_max_abs_norm": self.max_abs,
                "force_rms_norm_with_speed": self.rms_dynamic,
                "force_rms_norm_by_activation": dict(zip((str(a) for a in ACTIVATIONS),
                                                         self.rms_by_activation, strict=True)),
                "force_rms_norm_vs_rigid_hill": self.rms_vs_rigid,
                "force_rms_norm_rigid_fit": self.rms_rigid_fit,
                "force_rms_norm_before": self.rms_before, "matched": self.matched,
                "reason": self.reason, "activations": list(ACTIVATIONS),
                "speed_fraction": SPEED_FRACTION,
                "tension": "T = -actuator_force + damping * actuator_velocity"}


@_dc
class FitResult:
    """All fits; ``verify_max_err`` = max |formula - mj_forward| / F0 on sampled poses."""

    package_path: Path | None
    fits: tuple[MuscleFit, ...]
    verify_max_err: float
    wall_s: float

    @property
    def rms(self) -> np.ndarray:
        return np.array([f.rms for f in self.fits])

    @property
    def median(self) -> float:
        return float(np.median(self.rms)) if self.fits else math.nan

    @property
    def max(self) -> float:
        return float(np.max(self.rms)) if self.fits else math.nan

    def fit(self, name: str) -> MuscleFit:
        for f in self.fits:
            if f.name == name:
                return f
        raise ModelError(f"no muscle {name!r} in the fit result")


# ---------------------------------------------------------------------------------------------
# MuJoCo's muscle, vectorised


def _norm_length(prm: np.ndarray, lr: np.ndarray, length: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(x, L0) of MuJoCo's muscle: L0 = (lr1 - lr0)/(r1 - r0), x = r0 + (l - lr0)/L0."""
    L0 = (lr[..., 1] - lr[..., 0]) / np.maximum(_MINVAL, prm[..., 1] - prm[..., 0])
    return prm[..., 0] + (np.asarray(length, float) - lr[..., 0]) / np.maximum(_MINVAL, L0), L0


def mujoco_tension(prm: np.ndarray, lengthrange: np.ndarray, length: np.ndarray,
                   velocity: np.ndarray, act: np.ndarray, damping: np.ndarray | float = 0.0,
                   bias_prm: np.ndarray | None = None) -> np.ndarray:
    """Tension T = F (FL FV act + FP) + damping v (N, >= 0 pulls) of MuJoCo muscles.

    ``prm``: (..., 9) gainprm layout, ``lengthrange``: (..., 2); the rest broadcast.
    ``bias_prm``: biasprm (FP's range, force, lmax, fpmax); default ``prm``."""
    prm = np.asarray(prm, float)
    bprm = prm if bias_prm is None else np.asarray(bias_prm, float)
    lr = np.asarray(lengthrange, float)
    f, lmin, lmax, vmax, fvmax = (prm[..., i] for i in (2, 4, 5, 6, 8))
    x, L0 = _norm_length(prm, lr, length)
    w = np.asarray(velocity, float) / np.maximum(_MINVAL, L0 * vmax)
    a = 0.5 * (lmin + 1.0)
    b = 0.5 * (1.0 + lmax)
    s1 = (x - lmin) / np.maximum(_MINVAL, a - lmin)
    s2 = (1.0 - x) / np.maximum(_MINVAL, 1.0 - a)
    s3 = (x - 1.0) / np.maximum(_MINVAL, b - 1.0)
    s4 = (lmax - x) / np.maximum(_MINVAL, lmax - b)
    fl = np.where(x <= a, 0.5 * s1 * s1, np.where(x <= 1.0, 1.0 - 0.5 * s2 * s2,
                  np.where(x <= b, 1.0 - 0.5 * s3 * s3, 0.5 * s4 * s4)))
    fl = np.where((x < lmin) | (x > lmax), 0.0, fl)
    y = fvmax - 1.0
    fv = np.where(w <= -1.0, 0.0, np.where(w <= 0.0, (w + 1.0) ** 2,
                  np.where(w <= y, fvmax - (y - w) ** 2 / np.maximum(_MINVAL, y), fvmax)))
    # FP from the bias vector: 0.5 fpmax s^2 on [1, b], 0.5 fpmax (1 + 2 (s - 1)) above b
    xb, _ = _norm_length(bprm, lr, length)
    fb, fpmax = bprm[..., 2], bprm[..., 7]
    sb = (xb - 1.0) / np.maximum(_MINVAL, 0.5 * (1.0 + bprm[..., 5]) - 1.0)
    fp = np.where(xb <= 1.0, 0.0, np.where(sb <= 1.0, 0.5 * fpmax * sb * sb,
                  0.5 * fpmax * (2.0 * sb - 1.0)))
    return f * fl * fv * np.asarray(act, float) + fb * fp + np.asarray(damping, float) * np.asarray(
        velocity, float)


def _params_from_vector(th: np.ndarray, lr: tuple[float, float]) -> MujocoMuscleParams:
    """theta (9: coupled, 11: with passive onset and width) -> MujocoMuscleParams."""
    lt, l0, f, lmin, lmax, vmax, fpmax, fvmax, damp = (float(v) for v in th[:9])
    onset, width = (float(th[9]), float(th[10])) if len(th) == 11 else (None, None)
    return MujocoMuscleParams(((lr[0] - lt) / l0, (lr[1] - lt) / l0), f, lmin, lmax, vmax, fpmax,
                              fvmax, (float(lr[0]), float(lr[1])), damp, onset, width)


def _tension_theta(th: np.ndarray, L: np.ndarray, V: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Tension for theta = (L_T, L0, F, lmin, lmax, vmax, fpmax, fvmax, d[, onset, width]),
    x = (l - L_T)/L0; with onset/width the passive curve has x_p = (l - onset)/L0 + 1 and
    b_p = 1 + width/L0 (9 entries: coupled, x_p = x)."""
    lt, l0, f, lmin, lmax, vmax, fpmax, fvmax, damp = th[:9]
    prm = np.array([0.0, 1.0, f, 200.0, lmin, lmax, vmax, fpmax, fvmax])
    bias = None
    if len(th) == 11:
        bias = prm.copy()
        bias[0] = 1.0 - (th[9] - lt) / l0  # x_p = r0 + (l - lt)/l0 = 1 at the onset
        bias[1] = bias[0] + 1.0  # same L0
        bias[5] = 1.0 + 2.0 * th[10] / l0
    return mujoco_tension(prm, np.array([lt, lt + l0]), L, V, a, damp, bias)


# ---------------------------------------------------------------------------------------------
# Hill reference from package metadata


def hill_params_from_meta(entries: Sequence[dict[str, Any]]):
    """HillParams from ``meta["muscles"]`` entries (Millard2012EquilibriumMuscle; any other type
    is taken as Millard with its curves and defaults)."""
    from readysim_mj.muscles.hill import params_from_osim

    objs = []
    for e in entries:
        try:
            objs.append(SimpleNamespace(
                name=e["name"], type="Millard2012EquilibriumMuscle",
                max_isometric_force=e["max_isometric_force"],
                optimal_fiber_length=e["optimal_fiber_length"],
                tendon_slack_length=e["tendon_slack_length"],
                pennation_angle_at_optimal=e.get("pennation_angle_at_optimal", 0.0),
                max_contraction_velocity=e.get("max_contraction_velocity", 10.0),
                params=dict(e.get("params", {})), curves=dict(e.get("curves", {}) or {})))
        except (KeyError, TypeError) as err:
            raise ModelError(f"muscle metadata entry lacks {err}; expected the Hill parameters "
                             "the converter writes", element=str(e.get("name", "?"))) from None
    return params_from_osim(objs)


def _speeds(hp, i: int, with_speed: bool = True) -> tuple[float, ...]:
    vref = float(hp.max_contraction_velocity[i] * hp.optimal_fiber_length[i])
    return (0.0, -SPEED_FRACTION * vref, SPEED_FRACTION * vref) if with_speed else (0.0,)


def _design(hp, i: int, L: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stacked samples (L, V, a) of muscle i: every length x activation x speed."""
    Ls, Vs, As = [], [], []
    for v in _speeds(hp, i):
        for a in ACTIVATIONS:
            Ls.append(L)
            Vs.append(np.full(L.shape, v))
            As.append(np.full(L.shape, a))
    return np.concatenate(Ls), np.concatenate(Vs), np.concatenate(As)


def hill_tension_batch(hp, samples: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                       tendon: TendonMode) -> list[np.ndarray]:
    """Hill tendon force of every muscle of ``hp`` at its own samples (L, V, a) in one vectorised
    call (columns padded to a common length); at nonzero speed a compliant fibre takes OpenSim's
    stiffness share of the speed."""
    from readysim_mj.muscles.hill import hill_force

    k = max(len(s[0]) for s in samples)
    cols = []
    for j in range(3):
        m = np.empty((k, len(samples)))
        for i, s in enumerate(samples):
            m[:len(s[j]), i] = s[j]
            m[len(s[j]):, i] = s[j][-1] if len(s[j]) else (1.0 if j == 0 else 0.0)
        cols.append(m)
    force = np.empty(cols[0].shape)
    moving = np.any(cols[1] != 0, axis=1)  # rows with a speed: OpenSim's stiffness share
    for rows, share in ((~moving, None), (moving, "stiffness")):
        if np.any(rows):
            force[rows] = hill_force(hp, cols[0][rows], cols[1][rows], cols[2][rows], tendon=tendon,
                                     fiber_velocity_share=share).tendon_force
    return [force[:len(s[0]), i].copy() for i, s in enumerate(samples)]


# ---------------------------------------------------------------------------------------------
# poses


def _sampleable(meta: dict[str, Any], role: str = "primary") -> list[int]:
    out = []
    for i, c in enumerate(meta.get("coordinates", [])):
        lo, hi = (float(v) for v in c.get("range", [0.0, 0.0]))
        if (c.get("role") == role and not c.get("locked", False)
                and c.get("motion_type", "rotational") == "rotational"
                and np.isfinite([lo, hi]).all() and 0 < hi - lo <= 2 * np.pi + 1e-9):
            out.append(i)
    return out


def _tendon_lengths(model, data, cmap, q: np.ndarray, tids: np.ndarray) -> np.ndarray:
    import mujoco

    qp = cmap.qpos(np.atleast_2d(q))
    out = np.empty((len(qp), len(tids)))
    for k, row in enumerate(qp):
        data.qpos[:] = row
        mujoco.mj_kinematics(model, data)
        mujoco.mj_tendon(model, data)
        out[k] = data.ten_length[tids]
    return out


def _tendon_ids(model, names: Sequence[str]) -> np.ndarray:
    import mujoco

    ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, n) for n in names], int)
    if np.any(ids < 0):
        raise ModelError(f"package has no tendon {names[int(np.argmin(ids))]!r} for its muscle")
    return ids


def crossed_coordinates(pkg, tendons: Sequence[str], tol: float = 1e-6, seed: int = 0
                        ) -> list[tuple[str, ...]]:
    """Per tendon, the sampleable coordinates (primary, rotational, bounded) it crosses: those whose
    change moves the tendon by more than ``tol`` m per rad at the default pose or 4 random ones.
    A tendon that crosses none (lenhart2015's vasti end on the patella, moved only by the
    secondary patellofemoral coordinates) gets the secondary rotational coordinates that move it
    (sampled over default +- SECONDARY_HALF_RANGE by ``muscle_samples``)."""
    prim = _crossed(pkg, tendons, _sampleable(pkg.meta), tol, seed)
    if all(prim):
        return prim
    sec = _crossed(pkg, tendons, _sampleable(pkg.meta, "secondary"), tol, seed)
    return [p if p else s for p, s in zip(prim, sec, strict=True)]


def _crossed(pkg, tendons: Sequence[str], cand: list[int], tol: float, seed: int
             ) -> list[tuple[str, ...]]:
    import mujoco

    model = pkg.model
    cmap = pkg.coordinate_map()
    if not cand:
        return [() for _ in tendons]
    names = cmap.coordinates
    rng = np.random.default_rng(seed)
    base = [cmap.defaults.copy()]
    for _ in range(4):
        q = cmap.defaults.copy()
        for i in cand:
            q[i] = rng.uniform(*cmap.ranges[i])
        base.append(q)
    data = mujoco.MjData(model)
    tids = _tendon_ids(model, tendons)
    h = 1e-4
    slope = np.zeros((len(cand), len(tendons)))
    for q in base:
        qs = []
        for i in cand:
            lo, hi = cmap.ranges[i]
            qa, qb = q.copy(), q.copy()
            qa[i] = max(lo, q[i] - h)
            qb[i] = min(hi, q[i] + h)
            qs += [qa, qb]
        ln = _tendon_lengths(model, data, cmap, np.array(qs), tids)
        step = np.array([[qs[2 * k + 1][i] - qs[2 * k][i]] for k, i in enumerate(cand)])
        d = np.abs(ln[1::2] - ln[0::2]) / step
        slope = np.maximum(slope, d)
    return [tuple(names[cand[k]] for k in range(len(cand)) if slope[k, j] > tol)
            for j in range(len(tendons))]


def _grid(cmap, meta: dict[str, Any], coords: tuple[str, ...], n: int, midpoints: bool
          ) -> np.ndarray:
    axes = []
    roles = {c["name"]: c.get("role") for c in meta.get("coordinates", [])}
    for c in coords:
        lo, hi = cmap.ranges[cmap.index(c)]
        if roles.get(c) == "secondary":
            d = cmap.defaults[cmap.index(c)]
            lo, hi = max(lo, d - SECONDARY_HALF_RANGE), min(hi, d + SECONDARY_HALF_RANGE)
        nodes = np.linspace(lo, hi, n)
        axes.append(0.5 * (nodes[1:] + nodes[:-1]) if midpoints else nodes)
    q = np.tile(cmap.defaults, (int(np.prod([len(a) for a in axes])) if axes else 1, 1))
    if axes:
        mesh = np.meshgrid(*axes, indexing="ij")
        for c, m in zip(coords, mesh, strict=True):
            q[:, cmap.index(c)] = m.ravel()
    return q


def muscle_samples(pkg, names: Sequence[str] | None = None, *, quick: bool = False,
                   midpoints: bool = False) -> list[MuscleSamples]:
    """Pose grids and tendon lengths of the package's muscles (all by default): a full-factorial
    grid over each muscle's crossed coordinates (nodes per axis from the number crossed; with
    ``midpoints`` the cell centres of that grid), every other coordinate at its default."""
    import mujoco

    entries = _entries(pkg.meta, names)
    tendons = [e.get("tendon", e["name"]) for e in entries]
    crossed = crossed_coordinates(pkg, tendons)
    cmap = pkg.coordinate_map()
    data = mujoco.MjData(pkg.model)
    table = _NODES_QUICK if quick else _NODES
    groups: dict[tuple[str, ...], list[int]] = {}
    for j, c in enumerate(crossed):
        groups.setdefault(c, []).append(j)
    out: list[MuscleSamples | None] = [None] * len(entries)
    for coords, js in groups.items():
        n = table.get(len(coords), 3)
        q = _grid(cmap, pkg.meta, coords, n, midpoints)
        ln = _tendon_lengths(pkg.model, data, cmap, q, _tendon_ids(pkg.model, [tendons[j] for j in js]))
        for k, j in enumerate(js):
            out[j] = MuscleSamples(entries[j]["name"], coords, q, ln[:, k])
    return [o for o in out if o is not None]


def _entries(meta: dict[str, Any], names: Sequence[str] | None) -> list[dict[str, Any]]:
    mus = meta.get("muscles", [])
    if not mus:
        raise ModelError("the package has no muscles (meta['muscles'] is empty)")
    if names is None:
        return list(mus)
    by = {m["name"]: m for m in mus}
    missing = [n for n in names if n not in by]
    if missing:
        raise ModelError(f"unknown muscle(s) {', '.join(missing)}; the package has "
                         f"{', '.join(by)}")
    return [by[n] for n in names]


# ---------------------------------------------------------------------------------------------
# fit


def _starts(hp, i: int, L: np.ndarray) -> list[np.ndarray]:
    f0 = float(hp.max_isometric_force[i])
    lo = float(hp.optimal_fiber_length[i])
    lts = float(hp.tendon_slack_length[i])
    cos = math.cos(float(hp.pennation_angle_at_optimal[i]))
    vmax = float(hp.max_contraction_velocity[i])
    beta = float(hp.fiber_damping[i])
    l0 = lo * cos
    base = np.array([lts, l0, f0 * cos, 0.44, 1.75, vmax * lo / l0, 1.0, 1.4,
                     f0 * beta * cos * cos / (vmax * lo)])
    alt = base.copy()
    alt[0] = lts + 0.05 * lo  # a slightly stretched tendon (compliant)
    alt[4], alt[6] = 1.6, 0.7
    mid = base.copy()
    mid[1] = (float(L.max()) - float(L.min())) / 0.6 if L.max() > L.min() else l0
    mid[0] = float(L.min()) - 0.7 * mid[1]
    return [base, alt, mid]


def _free_starts(hp, i: int, th: np.ndarray) -> list[np.ndarray]:
    """11-parameter starts from a coupled optimum ``th``: the same curve (onset at x = 1, width
    (lmax - 1)/2 L0) and the Hill fibre's own passive onset (l_ts + l_opt cos(alpha))."""
    lo = float(hp.optimal_fiber_length[i])
    lts = float(hp.tendon_slack_length[i])
    cos = math.cos(float(hp.pennation_angle_at_optimal[i]))
    same = np.r_[th, th[0] + th[1], 0.5 * (th[4] - 1.0) * th[1]]
    hill = np.r_[th, lts + lo * cos, 0.4 * lo * cos]
    hill[6] = max(float(th[6]), 0.5)
    return [same, hill]


def _bounds(hp, i: int, L: np.ndarray, n: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of theta (9 coupled, 11 with the passive onset and width)."""
    f0 = float(hp.max_isometric_force[i])
    lo = float(hp.optimal_fiber_length[i])
    vmax = float(hp.max_contraction_velocity[i])
    lower = np.array([float(L.min()) - 6 * lo, 0.1 * lo, 0.05 * f0, 0.0, 1.05, 0.1, 0.0, 1.001, 0.0,
                      float(L.min()) - 3 * lo, 0.02 * lo])
    upper = np.array([float(L.max()), 6 * lo, 5 * f0, 0.95, 3.0, 20 * vmax, 20.0, 3.0,
                      10 * f0 / (vmax * lo), float(L.max()) + 2 * lo, 6 * lo])
    return lower[:n], upper[:n]


def _fit_one(hp, i: int, L: np.ndarray, V: np.ndarray, a: np.ndarray, F: np.ndarray,
             x0: Sequence[np.ndarray], static_weight: float = 1.0) -> tuple[np.ndarray, int]:
    """Bounded least squares of w (T(theta) - F)/F0 from each start (all of one length: 9 or
    11), w = ``static_weight`` at zero speed and 1 elsewhere; the best optimum and the count of
    function evaluations."""
    from scipy.optimize import least_squares

    f0 = float(hp.max_isometric_force[i])
    lb, ub = _bounds(hp, i, L, len(x0[0]))
    w = np.where(np.asarray(V) == 0, static_weight, 1.0) / f0

    def res(th: np.ndarray) -> np.ndarray:
        return w * (_tension_theta(th, L, V, a) - F)

    best, best_cost, nfev = None, math.inf, 0
    for s in x0:
        s = np.clip(s, lb + 1e-9 * (ub - lb), ub - 1e-9 * (ub - lb))
        try:
            r = least_squares(res, s, bounds=(lb, ub), x_scale="jac", method="trf",
                              tr_solver="lsmr", diff_step=1e-6, max_nfev=400)
        except ValueError as e:
            raise ReadySimError(f"muscle fit of {hp.names[i]} failed: {e}") from None
        nfev += int(r.nfev)
        if r.cost < best_cost:
            best, best_cost = r.x, float(r.cost)
    assert best is not None
    return best, nfev


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def _reason(hp, i: int, fit_rms: float, rigid_fit_rms: float, ok: bool) -> str:
    lts = float(hp.tendon_slack_length[i])
    lo = float(hp.optimal_fiber_length[i])
    pen = float(hp.pennation_angle_at_optimal[i])
    if ok:
        return ""
    why = []
    if rigid_fit_rms < 0.6 * fit_rms:
        why.append(f"compliant tendon (l_ts/l_opt = {lts / lo:.2f}): the fibre length at a given "
                   "musculotendon length changes with activation, which MuJoCo's single "
                   "length mapping cannot follow")
    if pen > 0.25:
        why.append(f"pennation {math.degrees(pen):.0f} deg at l_opt bends the force-length curve")
    if not why:
        why.append("MuJoCo's piecewise-quadratic force-length/passive curves differ from Millard's "
                   "over this muscle's operating range")
    return "; ".join(why) + f" (RMS {fit_rms:.3f} F0; fitted to a rigid tendon: {rigid_fit_rms:.3f})"


@_dc
class _Targets:
    fit: tuple[np.ndarray, np.ndarray, np.ndarray]
    check: tuple[np.ndarray, np.ndarray, np.ndarray]
    F_fit: np.ndarray
    F_fit_rigid: np.ndarray
    F_check: np.ndarray
    F_check_rigid: np.ndarray


def _targets(hp, fit_s: Sequence[MuscleSamples], chk_s: Sequence[MuscleSamples],
             tendon: TendonMode) -> list[_Targets]:
    fit = [_design(hp, i, s.lengths) for i, s in enumerate(fit_s)]
    chk = [_design(hp, i, s.lengths) for i, s in enumerate(chk_s)]
    both = [tuple(np.concatenate([f[j], c[j]]) for j in range(3)) for f, c in zip(fit, chk, strict=True)]
    F = hill_tension_batch(hp, both, tendon)
    Fr = F if tendon == "rigid" else hill_tension_batch(hp, both, "rigid")
    out = []
    for i, f in enumerate(fit):
        n = len(f[0])
        out.append(_Targets(f, chk[i], F[i][:n], Fr[i][:n], F[i][n:], Fr[i][n:]))
    return out


def _fit_theta(hp, i: int, L, V, a, F, passive: PassiveMode, static_weight: float,
               warm: Sequence[np.ndarray] = ()) -> tuple[np.ndarray, int]:
    """Coupled fit from the Hill-derived starts (and ``warm`` 9-vectors); with ``passive='free'``
    then the 11-parameter fit from that optimum and the Hill passive onset."""
    th, nfev = _fit_one(hp, i, L, V, a, F, [*(w[:9] for w in warm), *_starts(hp, i, L)],
                        static_weight)
    if passive == "free":
        th, n2 = _fit_one(hp, i, L, V, a, F, _free_starts(hp, i, th), static_weight)
        nfev += n2
    return th, nfev


def _fit_targets(hp, i: int, fit_samples: MuscleSamples, t: _Targets, tendon: TendonMode,
                 before: MujocoMuscleParams | None, limit: float,
                 passive: PassiveMode = "free", static_weight: float = STATIC_WEIGHT) -> MuscleFit:
    L = fit_samples.lengths
    lr = (float(L.min()), float(max(L.max(), L.min() * 1.001 + 1e-6)))
    th, nfev = _fit_theta(hp, i, *t.fit, t.F_fit, passive, static_weight)
    if tendon != "rigid":
        th_r, n2 = _fit_theta(hp, i, *t.fit, t.F_fit_rigid, passive, static_weight, [th])
        nfev += n2
    else:
        th_r = th
    f0 = float(hp.max_isometric_force[i])
    Lc, Vc, ac = t.check
    Tc = _tension_theta(th, Lc, Vc, ac)
    e = (Tc - t.F_check) / f0
    static = Vc == 0
    by_a = tuple(_rms(e[static & (ac == a)]) for a in ACTIVATIONS)
    vs_rigid = _rms(((Tc - t.F_check_rigid) / f0)[static])
    rigid_fit = _rms(((_tension_theta(th_r, Lc, Vc, ac) - t.F_check_rigid) / f0)[static])
    if before is not None:
        T0 = mujoco_tension(before.prm, np.array(before.lengthrange), Lc, Vc, ac, before.damping,
                            before.bias_prm)
        rms_before = _rms(((T0 - t.F_check) / f0)[static])
    else:
        rms_before = math.nan
    rms = _rms(e[static])
    ok = bool(rms <= limit)
    used = tendon if tendon != "model" else ("rigid" if bool(hp.rigid_tendon[i]) else "compliant")
    return MuscleFit(hp.names[i], _params_from_vector(th, lr), used, fit_samples.coordinates,
                     int(len(Lc) // (3 * len(ACTIVATIONS))), rms, float(np.max(np.abs(e[static]))),
                     _rms(e), by_a, vs_rigid, rigid_fit, rms_before, ok,
                     _reason(hp, i, rms, rigid_fit, ok), nfev)


def fit_muscle(hp, fit_samples: MuscleSamples, check_samples: MuscleSamples | None = None, *,
               tendon: TendonMode = "compliant", before: MujocoMuscleParams | None = None,
               limit: float = 0.08, passive: PassiveMode = "free",
               static_weight: float = STATIC_WEIGHT) -> MuscleFit:
    """Fit one muscle (``hp``: its HillParams alone) on ``fit_samples``' lengths; errors on
    ``check_samples`` (default: the same). ``limit``: RMS (F0) above which it is 'not matched';
    ``passive``: 'free' (own passive onset/width) or 'coupled' (biasprm = gainprm);
    ``static_weight``: residual weight of the zero-speed rows."""
    if hp.n != 1:
        raise ModelError(f"fit_muscle takes the HillParams of one muscle, got {hp.n}")
    _check_options(passive, static_weight)
    t = _targets(hp, [fit_samples], [check_samples or fit_samples], tendon)[0]
    return _fit_targets(hp, 0, fit_samples, t, tendon, before, limit, passive, static_weight)


def _check_options(passive: str, static_weight: float) -> None:
    if passive not in ("free", "coupled"):
        raise ModelError(f"passive must be 'free' or 'coupled', got {passive!r}")
    if not (math.isfinite(static_weight) and static_weight > 0):
        raise ModelError(f"static_weight must be a positive number, got {static_weight!r}")


def _current_params(pkg, actuator: str) -> MujocoMuscleParams | None:
    import mujoco

    m = pkg.model
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, actuator)
    if i < 0:
        return None
    p = m.actuator_gainprm[i]
    damp = float(np.atleast_1d(m.actuator_damping[i])[0]) if hasattr(m, "actuator_damping") else 0.0
    force = float(p[2]) if p[2] > 0 else float(p[3] / max(_MINVAL, m.actuator_acc0[i]))
    lr = (float(m.actuator_lengthrange[i, 0]), float(m.actuator_lengthrange[i, 1]))
    out = MujocoMuscleParams((float(p[0]), float(p[1])), force, *(float(v) for v in p[4:9]), lr,
                             damp)
    b = np.asarray(m.actuator_biasprm[i, :9], float)
    L0b = (lr[1] - lr[0]) / max(_MINVAL, float(b[1] - b[0]))
    if not np.array_equal(b, np.asarray(p[:9], float)) and math.isclose(L0b, out.L0, rel_tol=1e-9) \
            and math.isclose(float(b[2]), force, rel_tol=1e-12) and math.isclose(
                float(b[7]), out.fpmax, rel_tol=1e-12):
        # a separate passive curve of the kind apply_fit writes (same L0, force and fpmax)
        out = MujocoMuscleParams(out.range, force, out.lmin, out.lmax, out.vmax, out.fpmax,
                                 out.fvmax, lr, damp, lr[0] + (1.0 - float(b[0])) * L0b,
                                 0.5 * (float(b[5]) - 1.0) * L0b)
    return out


def fit_model(pkg, names: Sequence[str] | None = None, *, tendon: TendonMode = "model",
              quick: bool = False, limit: float = 0.08, verify: bool = True,
              passive: PassiveMode = "free", static_weight: float = STATIC_WEIGHT) -> FitResult:
    """Fit every muscle of a loaded ModelPackage (no writing); see the module docstring."""
    _check_options(passive, static_weight)
    t0 = time.perf_counter()
    entries = _entries(pkg.meta, names)
    hp_all = hill_params_from_meta(entries)
    fit_s = muscle_samples(pkg, [e["name"] for e in entries], quick=quick)
    chk_s = muscle_samples(pkg, [e["name"] for e in entries], quick=quick, midpoints=True)
    targets = _targets(hp_all, fit_s, chk_s, tendon)
    fits = [_fit_targets(hp_all, i, fit_s[i], targets[i], tendon,
                         _current_params(pkg, e.get("actuator", e["name"])), limit, passive,
                         static_weight)
            for i, e in enumerate(entries)]
    res = FitResult(pkg.path, tuple(fits), math.nan, 0.0)
    err = math.nan
    if verify:
        spec, _ = apply_fit(pkg, res)
        err = verify_against_mj_forward(spec.compile(), pkg, entries, chk_s,
                                        n_per_muscle=4 if quick else 12)
    return FitResult(pkg.path, tuple(fits), err, time.perf_counter() - t0)


def apply_fit(pkg, result: FitResult):
    """(spec, meta): a copy of the package's spec with the fitted actuator parameters, and meta
    with ``muscles[i]['mujoco_fit']``."""
    spec = pkg.spec.copy()
    by = {f.name: f for f in result.fits}
    meta = {k: v for k, v in pkg.meta.items() if k not in ("format", "format_version", "mujoco")}
    muscles = []
    for e in meta.get("muscles", []):
        f = by.get(e["name"])
        if f is None:
            muscles.append(e)
            continue
        try:
            a = spec.actuator(e.get("actuator", e["name"]))
        except Exception:  # noqa: BLE001 - MjSpec raises its own error for unknown names
            a = None
        if a is None:
            raise ModelError(f"package has no actuator {e.get('actuator', e['name'])!r}")
        prm = f.params.prm
        g = np.array(a.gainprm, float)
        g[:9] = prm
        a.gainprm = g
        b = np.array(a.biasprm, float)
        b[:9] = f.params.bias_prm
        a.biasprm = b
        a.lengthrange = list(f.params.lengthrange)
        a.damping = [f.params.damping, 0.0, 0.0]
        muscles.append({**e, "lengthrange": list(f.params.lengthrange), "mujoco_fit": f.as_dict()})
    meta["muscles"] = muscles
    return spec, meta


def verify_against_mj_forward(model, pkg, entries: Sequence[dict[str, Any]],
                              samples: Sequence[MuscleSamples], n_per_muscle: int = 12,
                              seed: int = 0) -> float:
    """max |mujoco_tension - (-actuator_force + damping v)| / F over sampled poses, activations
    and tendon speeds, with MuJoCo's own mj_forward on ``model`` (the fitted one)."""
    import mujoco

    from readysim_mj.knee.ligaments import tendon_jacobian

    rng = np.random.default_rng(seed)
    cmap = pkg.coordinate_map()
    d = mujoco.MjData(model)
    worst = 0.0
    for e, s in zip(entries, samples, strict=True):
        ai = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, e.get("actuator", e["name"]))
        ti = int(model.actuator_trnid[ai, 0])
        adr = int(model.actuator_actadr[ai])
        f = float(model.actuator_gainprm[ai, 2])
        damp = float(np.atleast_1d(model.actuator_damping[ai])[0])
        for k in rng.choice(len(s.poses), size=min(n_per_muscle, len(s.poses)), replace=False):
            d.qpos[:] = cmap.qpos(s.poses[k])
            d.qvel[:] = 0.0
            mujoco.mj_fwdPosition(model, d)
            J = tendon_jacobian(model, d)[ti]
            v = rng.uniform(-0.5, 0.5)
            d.qvel[:] = J * (v / max(_MINVAL, float(J @ J)))
            act = rng.choice(ACTIVATIONS)
            if adr >= 0:
                d.act[adr] = act
            mujoco.mj_forward(model, d)
            T_mj = -float(d.actuator_force[ai]) + damp * float(d.actuator_velocity[ai])
            T_f = float(mujoco_tension(model.actuator_gainprm[ai, :9], model.actuator_lengthrange[ai],
                                       d.actuator_length[ai], d.actuator_velocity[ai], act, damp,
                                       model.actuator_biasprm[ai, :9]))
            worst = max(worst, abs(T_mj - T_f) / max(f, _MINVAL))
    return worst


def _package_meshes(path: Path) -> dict[str, bytes]:
    from readysim_mj.mjcf.package import MESH_DIR

    root = path / MESH_DIR
    if not root.is_dir():
        return {}
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def fit_package(package_path: str | Path, out_path: str | Path | None = None, *,
                names: Sequence[str] | None = None, tendon: TendonMode = "model",
                quick: bool = False, limit: float = 0.08, passive: PassiveMode = "free"
                ) -> FitResult:
    """Fit the package's muscles and write the fitted actuators (gain/bias prm, lengthrange,
    damping) and ``meta['muscles'][i]['mujoco_fit']`` atomically to ``out_path`` (default: in
    place)."""
    from readysim_mj.mjcf.package import load_package, write_package

    package_path = Path(package_path)
    pkg = load_package(package_path)
    res = fit_model(pkg, names, tendon=tendon, quick=quick, limit=limit, passive=passive)
    spec, meta = apply_fit(pkg, res)
    meta["muscle_fit"] = {"median_force_rms_norm": res.median, "max_force_rms_norm": res.max,
                          "verify_max_err_norm": res.verify_max_err, "tendon": tendon,
                          "passive": passive, "static_weight": STATIC_WEIGHT,
                          "quick": quick, "wall_s": res.wall_s}
    out = write_package(spec, meta, out_path or package_path, _package_meshes(package_path))
    return FitResult(Path(out), res.fits, res.verify_max_err, res.wall_s)
