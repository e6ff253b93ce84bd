"""Per-frame static optimization: rigid mode (all coordinates prescribed) here; deformable mode
(the knee's secondary coordinates solved with the activations) in ``readysim_mj.so.deformable``.

Unknowns per frame: muscle activations a (M,) in [0, 1] and reserve controls x (R,) in their
control range. Muscle i pulls with tension F_i = a_i F1_i + P_i along its path, with
F1_i = F0 f_act(l~) f_v(v~) cos(alpha) the rigid-tendon active force at full activation and
P_i the passive (elastic + damping) fibre force along the tendon (``include_passive``; OpenSim's
StaticOptimization overrides each muscle's whole force with a_i F1_i, i.e. no passive force).
Reserve r produces x_r times its optimal force along its generalized-force vector g_r(q)
(CoordinateActuator: a unit on its coordinate; PointActuator/TorqueActuator: J^T of the force or
torque on its body). Constraints: the coordinates' torques balance the inverse dynamics,

    sum_i r_i(q) F_i + sum_r g_r x_r f_r = tau_ID,      r_i = -dL_i/dq (moment arms),

for every unlocked coordinate. Cost (p = ``exponent``):

- 'activation' (OpenSim's): sum a_i^p + sum w_r |x_r|^p;
- 'stress': sum (F_i / (PCSA_i sigma))^p + sum w_r |x_r|^p, PCSA = F0 / sigma (so each term is
  the muscle's stress relative to the specific tension sigma).

For p = 2 the problem is a QP (linear force in a): solved with DAQP, warm-started from the
previous frame's active set. Other p: SLSQP with exact gradients, warm-started likewise.
``solve_frame`` is a pure function of (SOModel, frame inputs) so frames can run in a pool.
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import mujoco
import numpy as np

from readysim_mj import work
from readysim_mj.errors import FormatError, ModelError, ReadySimError
from readysim_mj.so.inputs import Kinematics
from readysim_mj.so.inverse_dynamics import IDModel, IDResult, id_model, map_state

__all__ = [
    "Reserve",
    "SOSettings",
    "SOModel",
    "FrameSolution",
    "SOResult",
    "read_reserve_actuators",
    "coordinate_reserves",
    "declared_activation_floor",
    "so_model",
    "frame_matrices",
    "solve_frame",
    "solve_qp",
    "static_optimization",
    "write_so_result",
]

_BIG = 1e20


@dataclass(frozen=True)
class Reserve:
    """A reserve/residual actuator. kind: 'coordinate' (``coordinate``), 'point' (force along
    ``direction`` at ``point`` on ``body``; global flags as OpenSim's) or 'torque' (about
    ``axis`` on ``body``, opposite on ``body_b``). Force = control x optimal_force."""

    name: str
    kind: str
    optimal_force: float
    coordinate: str = ""
    body: str = ""
    body_b: str = "ground"
    point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    point_is_global: bool = False
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    force_is_global: bool = False
    min_control: float = -math.inf
    max_control: float = math.inf
    weight: float = 1.0


def coordinate_reserves(coordinates: Sequence[str], optimal_force: float = 1.0) -> tuple[Reserve, ...]:
    """One CoordinateActuator reserve per coordinate."""
    return tuple(Reserve(f"{c}_reserve", "coordinate", optimal_force, coordinate=c)
                 for c in coordinates)


def read_reserve_actuators(path: str | Path) -> tuple[Reserve, ...]:
    """Reserves of an OpenSim ForceSet XML: CoordinateActuator, PointActuator, TorqueActuator
    (other force types raise FormatError; disabled ones are skipped)."""
    from readysim_mj.io.xml import (
        child_bool,
        child_float,
        child_floats,
        child_text,
        line_of,
        parse_xml,
    )

    path = Path(path)
    root = parse_xml(path)
    fs = root if root.tag == "ForceSet" else root.find("ForceSet")
    if fs is None:
        raise FormatError(f"root <{root.tag}> holds no <ForceSet>, expected a reserve actuator "
                          "ForceSet file", path, line=line_of(root))
    objs = fs.find("objects")
    out = []
    for el in [] if objs is None else list(objs):
        if not isinstance(el.tag, str):
            continue
        name = el.get("name") or el.tag
        if child_bool(el, "isDisabled", path, False) or not child_bool(el, "appliesForce", path, True):
            continue
        lo = child_float(el, "min_control", path, -math.inf)
        hi = child_float(el, "max_control", path, math.inf)
        fopt = child_float(el, "optimal_force", path, 1.0)
        common = dict(name=name, optimal_force=float(fopt), min_control=float(lo),
                      max_control=float(hi))
        if fopt is None or not (fopt > 0):
            raise FormatError(f"<optimal_force> of {name!r} is {fopt}, expected > 0", path,
                              line=line_of(el), element=name)
        if el.tag == "CoordinateActuator":
            out.append(Reserve(kind="coordinate",
                               coordinate=child_text(el, "coordinate", path, required=True) or "",
                               **common))
        elif el.tag == "PointActuator":
            out.append(Reserve(
                kind="point", body=child_text(el, "body", path, required=True) or "",
                point=tuple(child_floats(el, "point", path, 3, [0, 0, 0])),
                point_is_global=child_bool(el, "point_is_global", path, False),
                direction=tuple(child_floats(el, "direction", path, 3, [1, 0, 0])),
                force_is_global=child_bool(el, "force_is_global", path, False), **common))
        elif el.tag == "TorqueActuator":
            out.append(Reserve(
                kind="torque", body=child_text(el, "bodyA", path, required=True) or "",
                body_b=child_text(el, "bodyB", path, "ground") or "ground",
                direction=tuple(child_floats(el, "axis", path, 3, [0, 0, 1])),
                force_is_global=child_bool(el, "torque_is_global", path, True), **common))
        else:
            raise FormatError(f"<{el.tag}> {name!r} is not a supported reserve actuator; expected "
                              "CoordinateActuator, PointActuator or TorqueActuator", path,
                              line=line_of(el), element=name)
    return tuple(out)


@dataclass(frozen=True)
class SOSettings:
    """cost: 'activation' or 'stress'; exponent p >= 1; include_passive: add the passive fibre
    force (OpenSim's SO does not); specific_tension sigma (Pa) for the stress cost; solver:
    'auto' (QP when p = 2), 'qp' or 'slsqp'; tol: the equality tolerance (N or N m).

    mode: 'rigid' (every coordinate prescribed by the kinematics) or 'deformable' (the knee's
    secondary coordinates solved in equilibrium with the activations, see
    ``readysim_mj.so.deformable``). Deformable only: max_outer linearisations per frame;
    converged when activations change by < tol_activation and the secondary coordinates by
    < tol_secondary (m; rad x 0.05 m) between two, the secondary equilibrium meets
    eq_tol_force (N) / eq_tol_torque (N m) and the primary residual is <= residual_tol
    (N m or N); executor/workers: how the frames run (``readysim_mj.parallel.run_frames``:
    'serial', 'process', 'dask', 'dask://HOST:PORT'); cold_start: where a frame without a
    predecessor starts its secondary coordinates: 'default' (the package's neutral values, clear
    of the marker fit's penetrations) or 'kinematics' (the given q); frame_work_limit: the
    budget of each stage of a deformable frame's solve (the alternation, then its SLSQP polish,
    for each start: a warm start that leans on a reserve is followed by a cold one), in model
    evaluations (``readysim_mj.work``: one knee-residual, static-force or muscle-matrix
    evaluation), after which the stage stops with its best iterate flagged unconverged ("work
    budget", None: no limit), so one hard frame cannot hold a run for hours: a frame uses at
    most about 2x the budget (one start) or 4x (two). Counted in evaluations, not seconds, so a
    budget that binds cuts the stage at the same iterate whatever the executor or the
    machine's load (a CPU-time budget made a 2-worker pool differ from the serial run:
    measured on DM og3, ``bench so``). 20,000 evaluations: about 75-110 s of CPU on
    lenhart2015 (its knee solve makes 180-273 evaluations per CPU second here); ``validate
    so-healthy`` with the activation floor lenhart2015.osim declares (0.01) converges 34 of 34
    frames without it binding (at most a few thousand evaluations a frame; with no floor, 29 of
    34, the heel-strike frames' chain running out at 40,000-62,000; measured); about 150 s on
    DM (85-145 a second: its implant meshes' elastic foundation is slower), where og3's bench
    frames need at most 12,491 in all (measured without a budget); chunk: consecutive deformable frames per warm-started chain, the unit a
    worker takes (None: ``readysim_mj.parallel.DEFAULT_CHUNK``); the results depend on it (a
    chain's first frame starts cold), never on the executor or the worker count.

    min_activation: the activations' lower bound (muscle tone; 0 by default, as OpenSim's SO).
    ``declared_activation_floor`` reads the one a model declares (lenhart2015.osim and DM.osim:
    0.01, the Millard muscles' minimum_activation, DM's min_control). A deformable knee needs
    it: with the quadriceps off nothing holds the patella in the trochlea, so it rolls off
    (measured on DM at 3 deg knee flexion with gravity: pf_flex settles at 1.05 rad with the
    quadriceps off, at 0.14-0.18 rad with 0.5, 2 or 5 % of their F0, see
    ``readysim_mj.so.etibia.DEFORMABLE_MIN_ACTIVATION``; on lenhart2015 overground_17 at
    1.305-1.325 s, pf_flex 1.1-1.3 rad with the vasti off, 0.17-0.23 rad with them at 0.5-9 %)."""

    cost: str = "activation"
    exponent: float = 2.0
    include_passive: bool = False
    specific_tension: float = 0.6e6
    solver: str = "auto"
    tol: float = 1e-6
    max_iter: int = 200
    mode: str = "rigid"
    max_outer: int = 60
    tol_activation: float = 1e-3
    tol_secondary: float = 1e-5
    residual_tol: float = 1.0
    eq_tol_force: float = 0.1
    eq_tol_torque: float = 0.01
    executor: str = "serial"
    workers: int | None = None
    cold_start: str = "kinematics"
    frame_work_limit: int | None = 20_000
    chunk: int | None = None
    min_activation: float = 0.0
    # settings added after checkpoints were written, at their behaviour-preserving value: left
    # out of the checkpoint fingerprint (readysim_mj.parallel), so those runs still resume
    __digest_neutral__: ClassVar[dict[str, Any]] = {"min_activation": 0.0}
    # settings earlier versions saved that this one no longer has: frame_cpu_limit_s (the
    # frames' budget is counted in model evaluations now, frame_work_limit)
    __retired__: ClassVar[tuple[str, ...]] = ("frame_cpu_limit_s",)

    @classmethod
    def from_saved(cls, d: Mapping[str, Any], where: Any = None) -> SOSettings:
        """Settings as a saved result holds them (``dataclasses.asdict``): retired keys are
        dropped, an unknown one is a FormatError naming ``where``."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known - set(cls.__retired__))
        if unknown:
            raise FormatError(f"saved SO settings have unknown keys {unknown}; expected some of "
                              f"{sorted(known)}", where)
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass(frozen=True, eq=False)
class SOModel:
    """Everything a frame's solve needs: the ID model, the muscles' Hill parameters and
    tendons, the reserves, the constrained coordinate rows and the settings."""

    idm: IDModel
    muscle_names: tuple[str, ...]
    tendon_ids: np.ndarray
    params: Any  # readysim_mj.muscles.HillParams
    reserves: tuple[Reserve, ...]
    rows: np.ndarray  # constrained coordinate indices
    settings: SOSettings
    min_control: np.ndarray
    max_control: np.ndarray


@dataclass(frozen=True, eq=False)
class FrameSolution:
    """One frame: activation (M,), muscle_force (M,) N, reserve_control (R,), reserve_force (R,)
    N or N m, torque_residual (nc,) = achieved - tau_ID on constrained rows (0 elsewhere),
    cost, converged, status text, iterations, solve_s."""

    activation: np.ndarray
    muscle_force: np.ndarray
    reserve_control: np.ndarray
    reserve_force: np.ndarray
    torque_residual: np.ndarray
    cost: float
    converged: bool
    status: str
    iterations: int
    solve_s: float


@dataclass(frozen=True, eq=False)
class SOResult:
    """Per-frame results (n frames): activation/muscle_force (n, M), reserve_control/
    reserve_force (n, R), torque_residual (n, nc), cost/converged/frame_time_s (n,).

    Knee outputs (deformable mode; rigid mode leaves them NaN): secondary (n, ns) coordinates
    (m, rad; rigid: the kinematics' values), secondary_residual (n, ns) their equilibrium
    residual (N, N m), ligament_force (n, L) N, tf_total_n / tf_medial_n / tf_lateral_n /
    pf_total_n (n,) N, tf_cop / pf_cop (n, 3) m in the tibia / patella frame, iterations (n,)
    linearisations, cpu_time_s (n,), status (n,) per-frame reason; body_weight_n (N, NaN when
    unknown) gives the same loads in body weights (``tf_total_bw`` ...)."""

    time: np.ndarray
    muscle_names: tuple[str, ...]
    reserve_names: tuple[str, ...]
    coordinates: tuple[str, ...]
    activation: np.ndarray
    muscle_force: np.ndarray
    reserve_control: np.ndarray
    reserve_force: np.ndarray
    torque_residual: np.ndarray
    cost: np.ndarray
    converged: np.ndarray
    frame_time_s: np.ndarray
    settings: SOSettings = field(default_factory=SOSettings)
    residual_names: tuple[str, ...] = ()
    mode: str = "rigid"
    secondary_names: tuple[str, ...] = ()
    secondary: np.ndarray | None = None
    secondary_residual: np.ndarray | None = None
    ligament_names: tuple[str, ...] = ()
    ligament_force: np.ndarray | None = None
    tf_total_n: np.ndarray | None = None
    tf_medial_n: np.ndarray | None = None
    tf_lateral_n: np.ndarray | None = None
    tf_cop: np.ndarray | None = None
    pf_total_n: np.ndarray | None = None
    pf_cop: np.ndarray | None = None
    iterations: np.ndarray | None = None
    cpu_time_s: np.ndarray | None = None
    status: tuple[str, ...] = ()
    body_weight_n: float = float("nan")

    def __post_init__(self) -> None:
        n = int(np.shape(self.time)[0])
        nan = {"secondary": (n, len(self.secondary_names)),
               "secondary_residual": (n, len(self.secondary_names)),
               "ligament_force": (n, len(self.ligament_names)), "tf_total_n": (n,),
               "tf_medial_n": (n,), "tf_lateral_n": (n,), "tf_cop": (n, 3), "pf_total_n": (n,),
               "pf_cop": (n, 3), "cpu_time_s": (n,)}
        for k, shape in nan.items():
            if getattr(self, k) is None:
                object.__setattr__(self, k, np.full(shape, np.nan))
        if self.iterations is None:
            object.__setattr__(self, "iterations", np.zeros(n, np.int64))

    def _bw(self, a: np.ndarray) -> np.ndarray:
        w = self.body_weight_n
        return a / w if np.isfinite(w) and w > 0 else np.full_like(a, np.nan)

    def solved_q(self, coordinates: Sequence[str], q: np.ndarray) -> np.ndarray:
        """``q`` (n, len(coordinates)) with the solved secondary coordinates put in (deformable
        mode; a rigid result returns a copy of ``q``)."""
        out = np.array(q, float, copy=True)
        if self.mode != "deformable":
            return out
        idx = {c: j for j, c in enumerate(coordinates)}
        for j, c in enumerate(self.secondary_names):
            if c in idx:
                out[:, idx[c]] = self.secondary[:, j]
        return out

    @property
    def tf_total_bw(self) -> np.ndarray:
        return self._bw(self.tf_total_n)

    @property
    def tf_medial_bw(self) -> np.ndarray:
        return self._bw(self.tf_medial_n)

    @property
    def tf_lateral_bw(self) -> np.ndarray:
        return self._bw(self.tf_lateral_n)

    @property
    def pf_total_bw(self) -> np.ndarray:
        return self._bw(self.pf_total_n)

    def summary(self) -> dict[str, Any]:
        ft = self.frame_time_s * 1e3
        out: dict[str, Any] = {
            "frames": int(self.time.shape[0]),
            "mode": self.mode,
            "muscles": list(self.muscle_names),
            "reserves": list(self.reserve_names),
            "converged_frames": int(np.sum(self.converged)),
            "torque_residual_max": float(np.max(np.abs(self.torque_residual))) if self.time.size else 0.0,
            "frame_ms_median": float(np.median(ft)) if ft.size else 0.0,
            "frame_ms_p95": float(np.percentile(ft, 95)) if ft.size else 0.0,
            "settings": {k: getattr(self.settings, k) for k in self.settings.__dataclass_fields__},
        }
        if self.mode == "deformable" and self.time.size:
            def peak(a: np.ndarray) -> float | None:
                return float(np.nanmax(a)) if np.any(np.isfinite(a)) else None

            out.update({
                "converged_fraction": float(np.mean(self.converged)),
                "body_weight_n": self.body_weight_n if np.isfinite(self.body_weight_n) else None,
                "tf_peak_n": peak(self.tf_total_n), "tf_peak_bw": peak(self.tf_total_bw),
                "tf_medial_peak_n": peak(self.tf_medial_n),
                "tf_lateral_peak_n": peak(self.tf_lateral_n),
                "pf_peak_n": peak(self.pf_total_n), "pf_peak_bw": peak(self.pf_total_bw),
                "ligament_peak_n": {n: peak(self.ligament_force[:, j])
                                    for j, n in enumerate(self.ligament_names)},
                "iterations_median": float(np.median(self.iterations)),
                "cpu_ms_median": float(np.nanmedian(self.cpu_time_s) * 1e3),
                "not_converged": [{"frame": int(i), "time": float(self.time[i]),
                                   "reason": self.status[i] if i < len(self.status) else ""}
                                  for i in np.flatnonzero(~self.converged)],
            })
        return out


# ------------------------------------------------------------------------------- model


def _muscle_params(meta_muscles: Sequence[dict[str, Any]]) -> Any:
    from types import SimpleNamespace

    from readysim_mj.muscles.hill import params_from_osim

    objs = [SimpleNamespace(name=m["name"], type=m.get("type", "Millard2012EquilibriumMuscle"),
                            params=m.get("params", {}), curves=m.get("curves", {}),
                            max_isometric_force=m["max_isometric_force"],
                            optimal_fiber_length=m["optimal_fiber_length"],
                            tendon_slack_length=m["tendon_slack_length"],
                            pennation_angle_at_optimal=m.get("pennation_angle_at_optimal", 0.0),
                            max_contraction_velocity=m.get("max_contraction_velocity", 10.0))
            for m in meta_muscles]
    return params_from_osim(objs)


def declared_activation_floor(osim_path: str | Path) -> float:
    """The lowest activation the muscles of an OpenSim model may take, as the model declares
    it: per muscle the larger of ``min_control`` (the actuator's control bound, which COMAK
    takes as the activation's lower bound) and ``minimum_activation`` (the floor the Millard
    and Thelen muscles clamp activation to: OpenSim's default 0.01 where the file leaves it out,
    as :func:`readysim_mj.muscles.hill.params_from_osim` reads them; other muscle types have
    none); the smallest over the muscles. lenhart2015.osim declares minimum_activation 0.01 on
    all 44 muscles, DM.osim min_control 0.01. For ``SOSettings.min_activation``."""
    from readysim_mj.io.osim import read_osim

    muscles = read_osim(osim_path).muscles
    if not muscles:
        raise ModelError(f"{osim_path}: no muscles, so no activation floor to read")
    floors = []
    for m in muscles:
        p = dict(m.params)
        if m.type in _CLAMPED_MUSCLES:
            p.setdefault("minimum_activation", _CLAMPED_MUSCLES[m.type])
        vals = [float(p[k]) for k in ("min_control", "minimum_activation")
                if isinstance(p.get(k), int | float) and not isinstance(p.get(k), bool)]
        floors.append(max([0.0, *vals]))
    return float(min(floors))


# muscle types that clamp activation to a minimum_activation property, with OpenSim's default
_CLAMPED_MUSCLES = {"Millard2012EquilibriumMuscle": 0.01, "Millard2012AccelerationMuscle": 0.01,
                    "Thelen2003Muscle": 0.01}


def so_model(pkg: Any, reserves: Sequence[Reserve] | None = None,
             settings: SOSettings | None = None, *, idm: IDModel | None = None) -> SOModel:
    """SOModel of a ModelPackage: its muscles (meta['muscles'], each on MuJoCo tendon
    ``tendon``), the reserves (default: one of 1 N m per coordinate) and the settings.
    Raises ModelError for a reserve naming an absent coordinate or body."""
    settings = settings or SOSettings()
    if settings.cost not in ("activation", "stress"):
        raise ReadySimError(f"SO cost {settings.cost!r}, expected 'activation' or 'stress'")
    if not (settings.exponent >= 1):
        raise ReadySimError(f"SO exponent {settings.exponent}, expected >= 1")
    if settings.solver not in ("auto", "qp", "slsqp"):
        raise ReadySimError(f"SO solver {settings.solver!r}, expected 'auto', 'qp' or 'slsqp'")
    if settings.solver == "qp" and settings.exponent != 2:
        raise ReadySimError("the QP solver needs exponent 2")
    if not (0.0 <= settings.min_activation < 1.0):
        raise ReadySimError(f"SO min_activation {settings.min_activation}, expected 0 <= a < 1")
    idm = idm or id_model(pkg)
    muscles = [m for m in pkg.meta.get("muscles", []) if m.get("applies_force", True)]
    tids = []
    for m in muscles:
        tid = mujoco.mj_name2id(idm.model, mujoco.mjtObj.mjOBJ_TENDON, m.get("tendon", m["name"]))
        if tid < 0:
            raise ModelError(f"muscle {m['name']!r} names tendon {m.get('tendon')!r}, absent from "
                             "the MJCF")
        tids.append(tid)
    params = _muscle_params(muscles) if muscles else None
    reserves = tuple(coordinate_reserves(idm.coordinates) if reserves is None else reserves)
    for r in reserves:
        if r.kind == "coordinate" and r.coordinate not in idm.coordinates:
            raise ModelError(f"reserve {r.name!r} acts on coordinate {r.coordinate!r}, absent from "
                             f"the model (coordinates: {', '.join(idm.coordinates)})")
        if r.kind in ("point", "torque"):
            for b in (r.body, r.body_b if r.kind == "torque" else r.body):
                if b not in idm.body_ids:
                    raise ModelError(f"reserve {r.name!r} acts on body {b!r}, absent from the model")
        if r.kind not in ("coordinate", "point", "torque"):
            raise ModelError(f"reserve {r.name!r} has kind {r.kind!r}")
    locked = {c["name"] for c in pkg.meta["coordinates"] if c.get("locked", False)}
    rows = np.array([j for j, c in enumerate(idm.coordinates) if c not in locked], int)
    lo = np.array([settings.min_activation] * len(muscles) + [r.min_control for r in reserves])
    hi = np.array([1.0] * len(muscles) + [r.max_control for r in reserves])
    return SOModel(idm=idm, muscle_names=tuple(m["name"] for m in muscles),
                   tendon_ids=np.array(tids, int), params=params, reserves=reserves, rows=rows,
                   settings=settings, min_control=lo, max_control=hi)


# ------------------------------------------------------------------------------- per frame


def _reserve_columns(som: SOModel, data: Any, J: np.ndarray) -> np.ndarray:
    """(nc, R) generalized force per unit control of each reserve (optimal force included)."""
    idm, m = som.idm, som.idm.model
    G = np.zeros((idm.nc, len(som.reserves)))
    buf = np.zeros(m.nv)
    for k, r in enumerate(som.reserves):
        if r.kind == "coordinate":
            G[idm.coordinates.index(r.coordinate), k] = r.optimal_force
            continue
        bid = idm.body_ids[r.body]
        R = data.xmat[bid].reshape(3, 3)
        d = np.asarray(r.direction, float)
        d = d / np.linalg.norm(d)
        if not r.force_is_global:
            d = R @ d
        buf[:] = 0.0
        if r.kind == "point":
            p = np.asarray(r.point, float)
            p = p if r.point_is_global else data.xpos[bid] + R @ p
            mujoco.mj_applyFT(m, data, d, np.zeros(3), p, bid, buf)
        else:
            mujoco.mj_applyFT(m, data, np.zeros(3), d, data.xpos[bid].copy(), bid, buf)
            bb = idm.body_ids[r.body_b]
            if bb != 0:
                mujoco.mj_applyFT(m, data, np.zeros(3), -d, data.xpos[bb].copy(), bb, buf)
        G[:, k] = r.optimal_force * (J.T @ buf)
    return G


def frame_matrices(som: SOModel, data: Any, qpos: np.ndarray, qvel: np.ndarray,
                   J: np.ndarray) -> dict[str, np.ndarray]:
    """Muscle geometry and forces at one frame: length L (M,), speed V (M,), dL/dq (M, nc),
    F1 (active tendon force at a = 1), P (passive, 0 unless include_passive), G (nc, R)."""
    from readysim_mj.knee.ligaments import tendon_jacobian
    from readysim_mj.muscles.hill import hill_force

    m = som.idm.model
    work.tick()
    data.qpos[:] = qpos
    data.qvel[:] = qvel
    mujoco.mj_kinematics(m, data)
    mujoco.mj_comPos(m, data)
    mujoco.mj_tendon(m, data)
    out: dict[str, np.ndarray] = {"G": _reserve_columns(som, data, J)}
    if som.params is None:
        z = np.zeros(0)
        out.update(L=z, V=z, dLdq=np.zeros((0, som.idm.nc)), F1=z, P=z)
        return out
    TJ = tendon_jacobian(m, data)[som.tendon_ids]
    L = data.ten_length[som.tendon_ids].copy()
    V = TJ @ qvel
    st = hill_force(som.params, L, V, 1.0, tendon="rigid")
    cos = np.cos(st.pennation)
    out.update(L=L, V=V, dLdq=TJ @ J, F1=st.active_force * cos,
               P=(st.passive_force + st.damping_force) * cos if som.settings.include_passive
               else np.zeros_like(L))
    return out


def _weights(som: SOModel, F1: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cost terms w_j |s_j x_j + o_j|^p: returns (scale s, offset o) per unknown."""
    nm = F1.shape[0]
    s = np.ones(nm + len(som.reserves))
    o = np.zeros_like(s)
    s[nm:] = [r.weight ** (1.0 / som.settings.exponent) for r in som.reserves]
    if som.settings.cost == "stress" and nm:
        f0 = som.params.max_isometric_force  # PCSA sigma = F0
        s[:nm] = F1 / f0
        o[:nm] = P / f0
    return s, o


def solve_qp(som: SOModel, A: np.ndarray, b: np.ndarray, s: np.ndarray, o: np.ndarray,
             lo: np.ndarray, hi: np.ndarray, x: np.ndarray,
             band: np.ndarray | None = None) -> tuple[np.ndarray, bool, str, int]:
    """min sum w |s z + o|^p subject to A z = b (|A z - b| <= band on rows with a band > 0),
    lo <= z <= hi, from the start ``x`` (clipped into the bounds): DAQP for p = 2
    ('auto'/'qp'), SLSQP otherwise. Returns (z, converged, status, iterations)."""
    p = som.settings.exponent
    n = A.shape[1]
    band = np.zeros(b.shape[0]) if band is None else np.maximum(np.asarray(band, float), 0.0)
    banded = band > 0
    use_qp = som.settings.solver == "qp" or (som.settings.solver == "auto" and p == 2)
    iters = 0
    if use_qp:
        import daqp

        H = np.diag(2.0 * s * s + 1e-10)
        f = 2.0 * s * o
        bu = np.concatenate([np.minimum(hi, _BIG), b + band])
        bl = np.concatenate([np.maximum(lo, -_BIG), b - band])
        sense = np.concatenate([np.zeros(n, np.int32),
                                np.where(banded, 0, 5).astype(np.int32)])
        xs, _, flag, info = daqp.solve(H, f, np.ascontiguousarray(A), bu, bl, sense,
                                       primal_start=x, iter_limit=max(som.settings.max_iter, 1000))
        x = np.asarray(xs, float)
        converged = flag == 1
        status = f"daqp exitflag {flag}"
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
    else:
        from scipy.optimize import minimize

        def fun(z: np.ndarray) -> tuple[float, np.ndarray]:
            u = s * z + o
            au = np.abs(u)
            return float(np.sum(au ** p)), p * au ** (p - 1) * np.sign(u) * s

        cons = []
        if np.any(~banded):
            cons.append({"type": "eq", "fun": lambda z: (A @ z - b)[~banded],
                         "jac": lambda z: A[~banded]})
        if np.any(banded):
            cons.append({"type": "ineq",
                         "fun": lambda z: np.concatenate([band[banded] - (A @ z - b)[banded],
                                                          band[banded] + (A @ z - b)[banded]]),
                         "jac": lambda z: np.vstack([-A[banded], A[banded]])})
        res = minimize(fun, x, jac=True, method="SLSQP",
                       bounds=list(zip(np.where(np.isfinite(lo), lo, None),
                                       np.where(np.isfinite(hi), hi, None), strict=True)),
                       constraints=cons,
                       options={"maxiter": som.settings.max_iter, "ftol": 1e-12})
        x = np.asarray(res.x, float)
        converged = bool(res.success)
        status = str(res.message)
        iters = int(res.nit)
    return x, bool(converged), status, iters


def solve_frame(som: SOModel, qpos: np.ndarray, qvel: np.ndarray, J: np.ndarray, tau: np.ndarray,
                x0: np.ndarray | None = None, data: Any | None = None) -> FrameSolution:
    """Solve one frame. qpos/qvel/J from ``map_state``, tau (nc,) the inverse-dynamics forces;
    x0: a warm start [a; x_reserve]; data: scratch MjData (made here when None)."""
    t0 = _time.perf_counter()
    data = mujoco.MjData(som.idm.model) if data is None else data
    mats = frame_matrices(som, data, qpos, qvel, J)
    nm = som.tendon_ids.shape[0]
    A_full = np.hstack([-mats["dLdq"].T * mats["F1"][None, :], mats["G"]])  # (nc, n)
    b_full = tau + mats["dLdq"].T @ mats["P"]  # passive tensions moved to the right-hand side
    A, b = A_full[som.rows], b_full[som.rows]
    n = A.shape[1]
    lo, hi = som.min_control.copy(), som.max_control.copy()
    s, o = _weights(som, mats["F1"], mats["P"])
    p = som.settings.exponent
    x0c = np.clip(np.zeros(n) if x0 is None else np.asarray(x0, float), lo, hi)
    x, converged, status, iters = solve_qp(som, A, b, s, o, lo, hi, x0c)
    x = np.clip(x, lo, hi)
    resid = np.zeros(som.idm.nc)
    resid[som.rows] = A @ x - b
    if not np.all(np.isfinite(x)):
        converged = False
    elif np.max(np.abs(resid), initial=0.0) > max(som.settings.tol, 1e-6) * 1e3:
        converged = False
    a = x[:nm]
    u = s * x + o
    return FrameSolution(
        activation=a, muscle_force=a * mats["F1"] + mats["P"], reserve_control=x[nm:],
        reserve_force=x[nm:] * np.array([r.optimal_force for r in som.reserves]),
        torque_residual=resid, cost=float(np.sum(np.abs(u) ** p)), converged=bool(converged),
        status=status, iterations=iters, solve_s=_time.perf_counter() - t0)


# ------------------------------------------------------------------------------- trial


def static_optimization(pkg_or_som: Any, kin: Kinematics, id_result: IDResult,
                        reserves: Sequence[Reserve] | SOSettings | None = None,
                        settings: SOSettings | None = None, *,
                        out_dir: str | Path | None = None, resume: bool = False) -> SOResult:
    """Static optimization of every frame of ``kin`` against ``id_result`` (same frames).

    Rigid mode (``settings.mode``): serially, each frame warm-started from the previous one.
    Deformable mode: a ModelPackage with secondary knee coordinates is needed; the frames run
    through ``readysim_mj.parallel.run_frames`` (``settings.executor``/``workers``;
    ``out_dir``/``resume``: per-frame checkpoints). ``reserves`` may be given the settings
    directly (``static_optimization(pkg, kin, idr, SOSettings(mode="deformable"))``)."""
    if isinstance(reserves, SOSettings):
        if settings is not None:
            raise ReadySimError("settings given twice (as reserves and settings)")
        reserves, settings = None, reserves
    if settings is not None and settings.mode not in ("rigid", "deformable"):
        raise ReadySimError(f"SO mode {settings.mode!r}, expected 'rigid' or 'deformable'")
    if isinstance(pkg_or_som, SOModel):
        som = pkg_or_som
        if settings is not None and settings is not som.settings:
            raise ReadySimError("pass settings to so_model when giving an SOModel")
    else:
        som = so_model(pkg_or_som, reserves, settings)
    if id_result.generalized_forces.shape[0] != kin.n or not np.allclose(id_result.time, kin.time):
        raise ModelError(f"inverse dynamics has {id_result.generalized_forces.shape[0]} frames, "
                         f"the kinematics {kin.n}; expected the same frames")
    if tuple(kin.coordinates) != som.idm.coordinates:
        raise ModelError("kinematics coordinates differ from the model's; expected the same order")
    if som.settings.mode == "deformable":
        if isinstance(pkg_or_som, SOModel):
            raise ModelError("deformable SO needs the ModelPackage (the knee's contact and "
                             "ligaments), not an SOModel")
        return _deformable_result(pkg_or_som, som, kin, id_result, reserves, out_dir, resume)
    qpos, qvel, _, J = map_state(som.idm, kin.q, kin.qdot, kin.qddot)
    data = mujoco.MjData(som.idm.model)
    nm, nr, nc = len(som.muscle_names), len(som.reserves), som.idm.nc
    act, frc = np.zeros((kin.n, nm)), np.zeros((kin.n, nm))
    rc, rf = np.zeros((kin.n, nr)), np.zeros((kin.n, nr))
    res, cost = np.zeros((kin.n, nc)), np.zeros(kin.n)
    conv, ft = np.zeros(kin.n, bool), np.zeros(kin.n)
    x0 = None
    for i in range(kin.n):
        sol = solve_frame(som, qpos[i], qvel[i], J[i], id_result.generalized_forces[i], x0, data)
        act[i], frc[i], rc[i], rf[i] = sol.activation, sol.muscle_force, sol.reserve_control, sol.reserve_force
        res[i], cost[i], conv[i], ft[i] = sol.torque_residual, sol.cost, sol.converged, sol.solve_s
        x0 = np.concatenate([sol.activation, sol.reserve_control]) if sol.converged else None
    extra: dict[str, Any] = {}
    if not isinstance(pkg_or_som, SOModel):
        from readysim_mj.knee.equilibrium import secondary_names

        names = tuple(n for n in secondary_names(pkg_or_som.meta) if n in som.idm.coordinates)
        from readysim_mj.so.deformable import body_weight_n

        extra = {"secondary_names": names,
                 "secondary": kin.q[:, [som.idm.coordinates.index(n) for n in names]].copy(),
                 "ligament_names": tuple(lg["name"] for lg in pkg_or_som.meta.get("ligaments", [])),
                 "body_weight_n": body_weight_n(pkg_or_som)}
    return SOResult(time=kin.time.copy(), muscle_names=som.muscle_names,
                    reserve_names=tuple(r.name for r in som.reserves), coordinates=som.idm.coordinates,
                    activation=act, muscle_force=frc, reserve_control=rc, reserve_force=rf,
                    torque_residual=res, cost=cost, converged=conv, frame_time_s=ft,
                    settings=som.settings, residual_names=id_result.residual_names, **extra)


def _deformable_result(pkg: Any, som: SOModel, kin: Kinematics, id_result: IDResult,
                       reserves: Sequence[Reserve] | None, out_dir: str | Path | None,
                       resume: bool) -> SOResult:
    from readysim_mj.so.deformable import deformable_frames

    run, dm = deformable_frames(pkg, kin, id_result, reserves, som.settings, out_dir=out_dir,
                                resume=resume)
    n = kin.n
    conv = np.zeros(n, bool)
    status = []
    for i, r in enumerate(run.results):
        if r is None:
            status.append(f"failed: {run.failed.get(i, 'no result')}")
        else:
            conv[i] = bool(r["converged"])
            cont = np.asarray(r.get("continuations", (0, 0)))  # absent: an older checkpoint
            status.append(str(r["status"]) + (
                f" [knee solves continued in the load: {int(cont[1])} of {int(cont[0])} converged]"
                if int(cont[0]) else ""))

    def st(name: str) -> np.ndarray:
        return run.stack(name)

    return SOResult(
        time=kin.time.copy(), muscle_names=som.muscle_names,
        reserve_names=tuple(r.name for r in som.reserves), coordinates=som.idm.coordinates,
        activation=st("activation"), muscle_force=st("muscle_force"),
        reserve_control=st("reserve_control"), reserve_force=st("reserve_force"),
        torque_residual=st("torque_residual"), cost=st("cost").astype(float), converged=conv,
        frame_time_s=st("solve_s").astype(float), settings=som.settings,
        residual_names=id_result.residual_names, mode="deformable",
        secondary_names=dm.secondary_names, secondary=st("secondary"),
        secondary_residual=st("secondary_residual"), ligament_names=dm.ligament_names,
        ligament_force=st("ligament_force"), tf_total_n=st("tf_total_n").astype(float),
        tf_medial_n=st("tf_medial_n").astype(float), tf_lateral_n=st("tf_lateral_n").astype(float),
        tf_cop=st("tf_cop"), pf_total_n=st("pf_total_n").astype(float), pf_cop=st("pf_cop"),
        iterations=np.nan_to_num(st("iterations").astype(float)).astype(np.int64),
        cpu_time_s=st("cpu_s").astype(float), status=tuple(status),
        body_weight_n=dm.body_weight_n)


def write_so_result(result: SOResult, out_dir: str | Path, prefix: str = "so") -> dict[str, Path]:
    """Write ``<prefix>_activation.sto``, ``<prefix>_force.sto`` (muscle forces N, reserve
    forces N or N m), ``<prefix>_frames.csv`` (cost, convergence, residuals, time per frame)
    and ``<prefix>_summary.json``; return the paths.

    Atomic per file and as a set: every file is first written to a hidden temporary file in
    ``out_dir`` (``.<name>.<random><suffix>``), and only when all are complete are they renamed
    into place (``os.replace``, the summary last). A failure leaves earlier results as they were
    and no temporary file behind."""
    import json
    import os
    import secrets

    from readysim_mj.io.table import Table, write_table

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ReadySimError(f"cannot create the output folder ({e.strerror})", out) from None
    t = result.time[:, None]
    paths = {
        "activation": out / f"{prefix}_activation.sto",
        "force": out / f"{prefix}_force.sto",
        "frames": out / f"{prefix}_frames.csv",
        "summary": out / f"{prefix}_summary.json",
    }
    staged: list[tuple[Path, Path]] = []  # (temporary, final)

    def stage(final: Path, write) -> None:
        tmp = final.with_name(f".{final.stem}.{secrets.token_hex(4)}{final.suffix}")
        open(tmp, "x").close()  # created with the umask's permissions, as a plain write would be
        staged.append((tmp, final))
        try:
            write(tmp)
        except ReadySimError as e:  # name the destination, not the temporary file
            if e.path != str(tmp):
                raise
            raise type(e)(e.message, final, line=e.line, column=e.column, element=e.element) from None

    def csv(cols: list[str], rows: np.ndarray):
        def write(tmp: Path) -> None:
            with open(tmp, "w") as fh:
                fh.write(",".join(cols) + "\n")
                for r in rows:
                    fh.write(",".join(repr(float(v)) for v in r) + "\n")
        return write

    try:
        stage(paths["activation"], lambda p: write_table(
            Table(columns=["time", *result.muscle_names, *result.reserve_names],
                  data=np.hstack([t, result.activation, result.reserve_control]),
                  header={"name": "Static optimization activations and reserve controls"}), p))
        stage(paths["force"], lambda p: write_table(
            Table(columns=["time", *result.muscle_names, *result.reserve_names],
                  data=np.hstack([t, result.muscle_force, result.reserve_force]),
                  header={"name": "Static optimization forces (N; reserves N or N m)"}), p))
        cols = ["time", "cost", "converged", "frame_ms", *[f"residual_{c}" for c in result.coordinates]]
        rows = np.hstack([t, result.cost[:, None], result.converged[:, None].astype(float),
                          1e3 * result.frame_time_s[:, None], result.torque_residual])
        stage(paths["frames"], csv(cols, rows))
        if result.mode == "deformable" or np.any(np.isfinite(result.tf_total_n)):
            paths["secondary"] = out / f"{prefix}_secondary.sto"
            paths["ligaments"] = out / f"{prefix}_ligament_force.sto"
            paths["knee"] = out / f"{prefix}_knee_loads.csv"
            stage(paths["secondary"], lambda p: write_table(
                Table(columns=["time", *result.secondary_names],
                      data=np.hstack([t, result.secondary]),
                      header={"name": "Secondary knee coordinates (m, rad)"}, in_degrees=False), p))
            stage(paths["ligaments"], lambda p: write_table(
                Table(columns=["time", *result.ligament_names],
                      data=np.hstack([t, result.ligament_force]),
                      header={"name": "Ligament bundle forces (N)"}), p))
            kc = ["time", "converged", "iterations", "tf_total_n", "tf_medial_n", "tf_lateral_n",
                  "pf_total_n", "tf_total_bw", "tf_medial_bw", "tf_lateral_bw", "pf_total_bw",
                  "tf_cop_x", "tf_cop_y", "tf_cop_z", "pf_cop_x", "pf_cop_y", "pf_cop_z",
                  "cpu_ms", *[f"secondary_residual_{c}" for c in result.secondary_names]]
            kr = np.hstack([t, result.converged[:, None].astype(float),
                            result.iterations[:, None].astype(float),
                            np.column_stack([result.tf_total_n, result.tf_medial_n,
                                             result.tf_lateral_n, result.pf_total_n,
                                             result.tf_total_bw, result.tf_medial_bw,
                                             result.tf_lateral_bw, result.pf_total_bw]),
                            result.tf_cop, result.pf_cop, 1e3 * result.cpu_time_s[:, None],
                            result.secondary_residual])
            stage(paths["knee"], csv(kc, kr))
        summary = json.dumps(_plain(result.summary()), indent=2)
        stage(paths["summary"], lambda p: p.write_text(summary))
        for tmp, final in staged:  # all complete: into place, the summary last
            os.replace(tmp, final)
    except OSError as e:
        where = {str(tmp): final for tmp, final in staged}.get(str(e.filename), e.filename or out)
        raise ReadySimError(f"cannot write the static optimisation result ({e.strerror or e})",
                            where) from None
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
    return paths


def _plain(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return float(o) if math.isfinite(float(o)) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o
