"""Predicted tibiofemoral contact force vs the eTibia implant's measurement (Grand Challenge DM).

Measurement: ``etibia/DM_ngait_etibia_contact_force_N.csv``, column ``pct`` (0..100, 101 rows,
right heel strike to right heel strike) then ``DM_ngait_<trial>_F_{medial,lateral,total}`` in N.

Per trial (og3..og6):

1. gait cycle: the right foot's vertical force (the sum of the ExternalForces applied to
   ``calcn_r``) above ``CONTACT_THRESHOLD_N`` = 20 N is contact; the cycle runs from the first
   heel strike (a contact starting after the foot was off, inside the marker record) to the next
   (:func:`readysim_mj.ik.accuracy.gait_cycle`);
2. marker IK over the cycle (+ ``PAD_S`` each side, for the filter) with flexion and
   adduction (``FREE_KNEE``) from the markers and the other secondary coordinates (4
   tibiofemoral, 6 patellofemoral) functions of flexion: the knee's passive equilibrium
   (``solve_secondary``, gravity) at ``SETTLED_FLEXION_DEG``, each coordinate smoothed by a
   least-squares quadratic in flexion (a rigid knee whose patella tracks flexion, so the
   quadriceps have a knee moment arm; the frontal alignment, which decides the medial/lateral
   split, from the markers);
3. inverse dynamics and rigid static optimization on that knee (6 Hz zero-lag filter, forces
   with a 20 N contact threshold), reserves: weak (1 N m, weight 1) on coordinates the muscles
   cross, free (``FREE_RESERVE_NM``) elsewhere (pelvis residuals, trunk, arms, left leg, knee
   adduction: its moment is the contact's to balance);
4. contact force as the knee's joint reaction (:mod:`readysim_mj.so.reaction`); or, in
   ``mode="deformable"``, SO with the secondary knee coordinates in equilibrium (the result's
   ``tf_total_n``/``tf_medial_n``/``tf_lateral_n``) when :mod:`readysim_mj.so.problem` offers it;
5. time normalisation: linear interpolation at t0 + p (t1 - t0), p = 0..100 % (101 points).

The measured force never enters the prediction. Body weight: the model's total mass times g.

Metrics (:func:`force_metrics`): RMSE (BW) and R^2 = 1 - SS_res / SS_tot (about the measured
mean) over the 101 points; first and second peak: the maxima of the total force over 0-35 % and
35-65 % of the cycle (the two stance peaks), error = predicted peak - measured peak (BW).
Baseline (:func:`grf_line_baseline`): F ~ a + b GRF_y(right foot), a and b fitted by least
squares to the measured force itself over the trials given, its RMSE over the same points.
"""

from __future__ import annotations

import time as _time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import DataMissingError, FormatError, ModelError, ReadySimError

__all__ = [
    "ETIBIA_CSV",
    "TRIALS",
    "CONTACT_THRESHOLD_N",
    "MeasuredForce",
    "EtibiaTrial",
    "read_etibia",
    "right_foot_cycle",
    "normalise",
    "force_metrics",
    "peak_values",
    "grf_line_baseline",
    "dm_package",
    "knee_variant",
    "etibia_trials",
    "deformable_available",
    "TrialInputs",
    "Setup",
    "setup",
    "trial_inputs",
    "predict",
    "scale_strength",
    "knee_muscles",
    "pooled_rmse",
    "calibrate_knee_strength",
    "lateral_bundles",
    "with_lateral_slack",
    "choose_lateral_slack",
    "deformable_trials",
]

MODEL_DIR = "grand_challenge_DM"
ETIBIA_CSV = "etibia/DM_ngait_etibia_contact_force_N.csv"
TRIALS = ("og3", "og4", "og5", "og6")
CONTACT_THRESHOLD_N = 20.0
PAD_S = 0.15
CUTOFF_HZ = 6.0
SETTLED_FLEXION_DEG = (0.0, 20.0, 40.0, 60.0, 80.0)
FREE_RESERVE_NM = 1.0e4
FIRST_PEAK_PCT = (0.0, 35.0)
SECOND_PEAK_PCT = (35.0, 65.0)
GRAVITY = 9.80665
STRENGTH_FACTORS = (0.75, 1.0, 1.5, 2.0)
# the deformable SO's activation floor on this knee (SOSettings.min_activation): its dome
# patella flips with the quadriceps off (pf_flex 1.05 rad at 3 deg knee flexion, 0.14-0.18 rad
# converged with 0.5, 2 or 5 % of their F0); on 4 frames of og3 1 % made 4 of 4 converge (0 %: 1 of 4, the
# others out of their CPU budget) at the same TF force within 7 % (383/914/177/377 N; activation
# cost, a 40 s CPU budget per stage)
DEFORMABLE_MIN_ACTIVATION = 0.01
SO_COST = {"cost": "stress", "exponent": 2.0}  # the SO's cost, both modes: sum (F / PCSA)^2
FREE_KNEE: tuple[str, ...] = ("knee_add_r",)
# DM.osim's lateral collateral complex: the lateral collateral ligament (LCL1-10) and the
# popliteofibular ligament (PFL1-10), bundles from the femur to the fibula that cross the knee
# alone (the iliotibial band, ITB_r, spans the hip too; tightened with them it loaded the knee
# at heel strike and in swing, measured on og3)
LATERAL_TISSUES = r"^(LCL\d+|PFL\d+)$"
# their slack-length factors tried (deformable mode, on og3-og4 only): < 1 tightens them
LATERAL_SLACK_FACTORS = (1.0, 0.85)
PARTS = ("total", "medial", "lateral")


@dataclass(frozen=True, eq=False)
class MeasuredForce:
    """One trial's eTibia force over its gait cycle: pct (101,) %, medial/lateral/total (101,) N."""

    trial: str
    pct: np.ndarray
    medial: np.ndarray
    lateral: np.ndarray
    total: np.ndarray


@dataclass(frozen=True, eq=False)
class EtibiaTrial:
    """One trial, time-normalised (101 points over the cycle, ``pct``): predicted and measured
    total/medial/lateral contact force in N (``predicted[part]``, ``measured[part]``) and BW
    (``*_bw``); muscle forces (101, M) N; the right foot's ground reaction force ``grf``
    (101, 3) N (world, Y up) and its vertical ``grf_vertical`` (101,); the cycle (t0, t1) s; the
    SO's converged fraction and the frames solved; ``mode`` 'rigid' or 'deformable'."""

    name: str
    mode: str
    cycle: tuple[float, float]
    pct: np.ndarray
    body_weight_n: float
    predicted: dict[str, np.ndarray]
    measured: dict[str, np.ndarray]
    muscle_names: tuple[str, ...]
    muscle_force: np.ndarray
    grf: np.ndarray
    grf_vertical: np.ndarray
    frames: int
    converged_fraction: float
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def predicted_bw(self) -> dict[str, np.ndarray]:
        return {k: v / self.body_weight_n for k, v in self.predicted.items()}

    @property
    def measured_bw(self) -> dict[str, np.ndarray]:
        return {k: v / self.body_weight_n for k, v in self.measured.items()}


# ------------------------------------------------------------------------------ measurement


def read_etibia(path: str | Path) -> dict[str, MeasuredForce]:
    """Trial name -> MeasuredForce from the eTibia CSV (see module docstring).

    Raises DataMissingError when absent, FormatError for a bad header,
    a non-numeric cell, a trial lacking one of its three columns or a pct column that is not
    increasing."""
    p = Path(path)
    if not p.is_file():
        raise DataMissingError(f"the eTibia force file {p} does not exist")
    try:
        lines = p.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise FormatError(f"cannot read the file as text ({e})", p) from None
    lines = [ln for ln in lines if ln.strip()]
    if len(lines) < 3:
        raise FormatError(f"{len(lines)} non-empty line(s), expected a header and at least 2 rows", p)
    head = [h.strip() for h in lines[0].split(",")]
    if head[0].lower() != "pct":
        raise FormatError(f"first column {head[0]!r}, expected 'pct'", p, line=1, column=1)
    rows = []
    for i, ln in enumerate(lines[1:], start=2):
        cells = ln.split(",")
        if len(cells) != len(head):
            raise FormatError(f"{len(cells)} cells, expected {len(head)} (as the header)", p, line=i)
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            j = next(k for k, c in enumerate(cells) if not _is_float(c))
            raise FormatError(f"cell {cells[j].strip()!r} is not a number", p, line=i,
                              column=j + 1) from None
    data = np.array(rows)
    if not np.all(np.isfinite(data)):
        r, c = np.argwhere(~np.isfinite(data))[0]
        raise FormatError("a non-finite value, expected numbers", p, line=int(r) + 2, column=int(c) + 1)
    pct = data[:, 0]
    if np.any(np.diff(pct) <= 0):
        raise FormatError("the pct column does not increase", p, line=int(np.flatnonzero(np.diff(pct) <= 0)[0]) + 3)
    cols: dict[str, dict[str, int]] = {}
    for j, h in enumerate(head[1:], start=1):
        parts = h.rsplit("_F_", 1)
        if len(parts) != 2 or parts[1] not in PARTS:
            raise FormatError(f"column {h!r}, expected <trial>_F_medial, _F_lateral or _F_total", p,
                              line=1, column=j + 1)
        name = parts[0].rsplit("_", 1)[-1]
        cols.setdefault(name, {})[parts[1]] = j
    out = {}
    for name, c in cols.items():
        missing = [k for k in PARTS if k not in c]
        if missing:
            raise FormatError(f"trial {name!r} lacks column(s) {', '.join('F_' + k for k in missing)}", p, line=1)
        out[name] = MeasuredForce(name, pct.copy(), data[:, c["medial"]].copy(),
                                  data[:, c["lateral"]].copy(), data[:, c["total"]].copy())
    return out


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


# ------------------------------------------------------------------------------ gait cycle


def right_foot_cycle(grf: str | Path, external_loads: str | Path, within: Sequence[float] | None = None,
                     threshold: float = CONTACT_THRESHOLD_N, body: str = "calcn_r") -> tuple[float, float]:
    """(t0, t1) s: right heel strike to right heel strike from the plates (see module docstring)."""
    from readysim_mj.ik.accuracy import foot_vertical_force, gait_cycle

    t, fy = foot_vertical_force(grf, external_loads, body)
    return gait_cycle(t, fy, threshold, within=within)


def normalise(time: np.ndarray, values: np.ndarray, t0: float, t1: float, n: int = 101) -> np.ndarray:
    """values (len(time), ...) at t0 + p (t1 - t0), p = 0..100 % in n points (linear)."""
    from readysim_mj.ik.accuracy import time_normalise

    return time_normalise(time, values, t0, t1, n)[1]


# ------------------------------------------------------------------------------ metrics


def peak_values(x: np.ndarray, pct: np.ndarray) -> tuple[float, float]:
    """(first, second) peak: max of x over FIRST_PEAK_PCT and over SECOND_PEAK_PCT."""
    x, pct = np.asarray(x, float), np.asarray(pct, float)
    a = (pct >= FIRST_PEAK_PCT[0]) & (pct <= FIRST_PEAK_PCT[1])
    b = (pct > SECOND_PEAK_PCT[0]) & (pct <= SECOND_PEAK_PCT[1])
    if not a.any() or not b.any():
        raise ReadySimError("peak windows hold no sample; expected pct covering 0..65 %")
    return float(x[a].max()), float(x[b].max())


def force_metrics(pred: np.ndarray, meas: np.ndarray) -> dict[str, float]:
    """rmse, r2 (1 - SS_res/SS_tot), bias (mean pred - meas) of two equal-shape arrays
    (pooled over every element)."""
    p, m = np.asarray(pred, float).ravel(), np.asarray(meas, float).ravel()
    if p.shape != m.shape or p.size == 0:
        raise ReadySimError(f"predicted {p.shape} and measured {m.shape} differ")
    res = p - m
    sst = float(np.sum((m - m.mean()) ** 2))
    return {"rmse": float(np.sqrt(np.mean(res ** 2))),
            "r2": float(1.0 - np.sum(res ** 2) / sst) if sst > 0 else float("nan"),
            "bias": float(res.mean())}


def grf_line_baseline(grf_vertical: np.ndarray, measured: np.ndarray) -> tuple[float, float, float]:
    """(a, b, rmse): least-squares line measured ~ a + b grf_vertical (pooled arrays, same
    units as measured)."""
    g, y = np.asarray(grf_vertical, float).ravel(), np.asarray(measured, float).ravel()
    if g.shape != y.shape or g.size < 2:
        raise ReadySimError(f"GRF {g.shape} and measured {y.shape} differ")
    A = np.column_stack([np.ones_like(g), g])
    (a, b), *_ = np.linalg.lstsq(A, y, rcond=None)
    return float(a), float(b), float(np.sqrt(np.mean((A @ [a, b] - y) ** 2)))


# ------------------------------------------------------------------------------ model


def dm_package(data_dir: str | Path, cache_dir: str | Path | None = None, package: str | Path | None = None):
    """The converted DM package: ``package`` when given, else a conversion cached under
    ``cache_dir`` (default: the system temp folder)."""
    import tempfile

    from readysim_mj.mjcf.build import ConvertOptions, convert_osim
    from readysim_mj.mjcf.package import load_package

    if package:
        return load_package(package)
    src = Path(data_dir) / MODEL_DIR / "DM.osim"
    if not src.is_file():
        raise DataMissingError(f"the eTibia comparison needs {src}")
    cache = Path(cache_dir) if cache_dir else Path(tempfile.gettempdir()) / "readysim-mj-cache"
    out = cache / "so_etibia" / "DM"
    if (out / "readysim.json").is_file():
        return load_package(out)
    return convert_osim(src, out, ConvertOptions(cache_dir=cache, visual_meshes=False))


def _settled(pkg: Any, cache_dir: Path | None):
    from readysim_mj.ik.knee_modes import SettledTable, settled_table

    sha = str((pkg.meta.get("provenance") or {}).get("source_sha256", "x"))[:12]
    path = None if cache_dir is None else Path(cache_dir) / f"so_etibia_settled_{sha}.npz"
    if path is not None and path.is_file():
        try:
            return SettledTable.load(path)
        except FormatError:
            pass
    st = settled_table(pkg, SETTLED_FLEXION_DEG)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        st.save(path)
    return st


def knee_variant(pkg: Any, cache_dir: Path | None = None, degree: int = 2,
                 free: Sequence[str] = ()):
    """(variant package, smoothed SettledTable): the knee's secondary coordinates as quadratics
    of flexion fitted to the passive-equilibrium table (see module docstring); the coordinates
    in ``free`` are left out of the table (the markers decide them)."""
    from readysim_mj.ik.knee_modes import SettledTable, knee_mode_package

    st = _settled(pkg, cache_dir)
    x = np.asarray(st.flexion, float)
    grid = np.radians(np.arange(-15.0, 96.0, 5.0))
    deg = min(degree, x.size - 1)
    vals = np.column_stack([np.polyval(np.polyfit(x, st.values[:, j], deg), grid)
                            for j in range(st.values.shape[1])])
    keep = [j for j, n in enumerate(st.names) if n not in set(free)]
    smooth = SettledTable(grid, tuple(st.names[j] for j in keep), vals[:, keep],
                          np.ones(grid.size, bool), np.zeros(grid.size))
    return knee_mode_package(pkg, "settled", settled=smooth), smooth


def _reserves(pkg: Any, coordinates: Sequence[str], crossed: set[str]):
    from readysim_mj.so import Reserve

    out = []
    for c in coordinates:
        if c in crossed:
            out.append(Reserve(f"{c}_reserve", "coordinate", 1.0, coordinate=c))
        else:
            out.append(Reserve(f"{c}_residual", "coordinate", FREE_RESERVE_NM, coordinate=c))
    return tuple(out)


def setup_reserves(su: Setup, package: Any = None) -> tuple:
    """so-etibia's reserves on ``package`` (default: the setup's full model): weak (1 N m)
    reserves on the coordinates the muscles cross, free residuals on the others."""
    on = su.package if package is None else package
    return _reserves(on, [c["name"] for c in on.meta["coordinates"]], set(su.crossed))


def _crossed(pkg: Any, variant: Any) -> set[str]:
    """Variant coordinates with a muscle moment arm at the default pose."""
    import mujoco

    from readysim_mj.knee.ligaments import tendon_jacobian
    from readysim_mj.so import id_model, map_state

    idm = id_model(variant)
    q0 = np.array([float(c.get("default", 0.0)) for c in variant.meta["coordinates"]])
    qpos, _, _, J = map_state(idm, q0, np.zeros_like(q0))
    d = mujoco.MjData(idm.model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(idm.model, d)
    mujoco.mj_comPos(idm.model, d)
    mujoco.mj_tendon(idm.model, d)
    TJ = tendon_jacobian(idm.model, d)
    tids = [mujoco.mj_name2id(idm.model, mujoco.mjtObj.mjOBJ_TENDON, m.get("tendon", m["name"]))
            for m in pkg.meta.get("muscles", [])]
    arms = np.abs(TJ[tids] @ J).max(axis=0)
    return {c for c, a in zip(idm.coordinates, arms, strict=True) if a > 1e-6}


def deformable_available() -> bool:
    """Whether SOSettings accepts mode='deformable' (the coupled secondary-DOF mode)."""
    from readysim_mj.so import SOSettings

    try:
        s = SOSettings(mode="deformable")  # type: ignore[call-arg]
    except TypeError:
        return False
    return getattr(s, "mode", None) == "deformable"


def _ik_table(ik: Any):
    from readysim_mj.io.table import Table

    return Table(columns=["time", *ik.coordinates], data=np.column_stack([ik.time, ik.q]),
                 header={"name": "IK coordinates (SI)"}, in_degrees=False)


# ------------------------------------------------------------------------------ trials


@dataclass(frozen=True, eq=False)
class TrialInputs:
    """What a trial's SO needs, computed once: the cycle (t0, t1) s, the filtered kinematics on
    ``package`` (the rigid-knee variant or the full model), loads at its frames, inverse
    dynamics, the measured force and the body weight (N)."""

    name: str
    mode: str
    cycle: tuple[float, float]
    package: Any
    kin: Any
    loads: Any
    id_result: Any
    measured: MeasuredForce
    body_weight_n: float
    seconds: float


def scale_strength(pkg: Any, muscles: Sequence[str], factor: float) -> Any:
    """A package sharing ``pkg``'s MuJoCo model whose ``muscles`` have their max isometric
    force multiplied by ``factor`` (the SO reads strength from the metadata)."""
    import copy

    from readysim_mj.mjcf.package import ModelPackage

    if not (factor > 0 and np.isfinite(factor)):
        raise ReadySimError(f"strength factor {factor}, expected a positive number")
    meta = copy.deepcopy(pkg.meta)
    names = set(muscles)
    for mu in meta.get("muscles", []):
        if mu["name"] in names:
            mu["max_isometric_force"] = float(mu["max_isometric_force"]) * float(factor)
    return ModelPackage(path=pkg.path, model=pkg.model, spec=pkg.spec, meta=meta)


def knee_muscles(pkg: Any) -> tuple[str, ...]:
    """The muscles crossing the tibiofemoral joint, directly or through the patella."""
    from readysim_mj.so.reaction import knee_reaction_model

    names = [m["name"] for m in pkg.meta.get("muscles", []) if m.get("applies_force", True)]
    krm = knee_reaction_model(pkg, names, ["knee_flex_r"])
    return tuple(names[i] for i in (*krm.direct, *krm.patellar))


@dataclass(frozen=True)
class Setup:
    """The DM model prepared once: the package, its rigid-knee variant and the secondary table,
    the coordinates the muscles cross, the measured forces and the trials' folder."""

    package: Any
    variant: Any
    table: Any
    crossed: frozenset[str]
    measured: Mapping[str, MeasuredForce]
    root: Path


def setup(data_dir: str | Path, *, cache_dir: str | Path | None = None, package: Any = None,
          free_knee: Sequence[str] = FREE_KNEE) -> Setup:
    """Read the eTibia file, load (or convert) DM and build its rigid-knee variant
    (``free_knee``: the knee coordinates the markers decide besides flexion; reserves left
    free on them, so the SO does not balance their moments: the contact does)."""
    data_dir = Path(data_dir)
    root = data_dir / MODEL_DIR
    meas = read_etibia(root / ETIBIA_CSV)
    cache = Path(cache_dir) if cache_dir else None
    pkg = package if (package is not None and hasattr(package, "meta")) else dm_package(data_dir, cache, package)
    variant, table = knee_variant(pkg, cache, free=free_knee)
    crossed = frozenset(_crossed(pkg, variant)) - frozenset(free_knee)
    return Setup(pkg, variant, table, crossed, meas, root)


def trial_inputs(su: Setup, name: str, mode: str = "rigid", *, quick: bool = False, step: int = 1,
                 frames: int | None = None, workers: int = 1) -> TrialInputs:
    """Cycle, IK (knee secondaries from the variant), filtered kinematics on the variant
    (rigid) or on the full model (deformable), loads and inverse dynamics of one trial.
    ``step``: every step-th frame (the last kept); ``frames``: that many frames evenly spread
    over the cycle's (bracketing) frames instead."""
    import dataclasses

    import mujoco

    from readysim_mj.ik.accuracy import gait_marker_weights
    from readysim_mj.ik.knee_modes import run_knee_ik
    from readysim_mj.io.trc import read_trc
    from readysim_mj.pipeline.run import model_mass
    from readysim_mj.so import id_model, inverse_dynamics, read_loads

    if mode not in ("rigid", "deformable"):
        raise ReadySimError(f"mode {mode!r}, expected 'rigid' or 'deformable'")
    if name not in su.measured:
        raise DataMissingError(f"the eTibia file has no trial {name!r} (trials: {', '.join(su.measured)})")
    c0 = _time.process_time()
    pkg = su.package
    base = su.root / "motion_analysis" / f"DM_ngait_{name}"
    trc, grf, xml = (Path(f"{base}_new.trc"), Path(f"{base}_grf.sto"), Path(f"{base}_external_loads.xml"))
    for p in (trc, grf, xml):
        if not p.is_file():
            raise DataMissingError(f"the eTibia comparison needs {p}")
    markers = read_trc(trc, zero_as_missing=True)
    t0, t1 = right_foot_cycle(grf, xml, within=(float(markers.time[0]), float(markers.time[-1])))
    if quick:
        markers = dataclasses.replace(markers, time=markers.time[::4], frame=markers.frame[::4],
                                      xyz=markers.xyz[::4], rate=markers.rate / 4)
    lo = max(float(markers.time[0]), t0 - PAD_S)
    hi = min(float(markers.time[-1]), t1 + PAD_S)
    dt = float(np.median(np.diff(markers.time)))
    ik = run_knee_ik(pkg, markers, "settled", settled=su.table, weights=gait_marker_weights(pkg, markers),
                     time_range=(lo, hi), workers=workers)
    on = su.variant if mode == "rigid" else pkg
    kin = _cycle_kinematics(ik, on.meta, t0, t1, dt, step, frames)
    bodies = [mujoco.mj_id2name(pkg.model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(pkg.model.nbody)]
    loads = read_loads(xml, kin.time, bodies, threshold_n=CONTACT_THRESHOLD_N)
    idr = inverse_dynamics(id_model(on), kin, loads)
    pct = np.linspace(0.0, 100.0, 101)
    m = su.measured[name]
    if m.pct.shape != pct.shape or not np.allclose(m.pct, pct):
        raise FormatError(f"trial {name}: the eTibia pct column is not 0..100 in 101 steps")
    return TrialInputs(name, mode, (t0, t1), on, kin, loads, idr, m, model_mass(pkg) * GRAVITY,
                       _time.process_time() - c0)


def predict(su: Setup, inp: TrialInputs, *, knee_strength: float = 1.0, so_settings: Any = None,
            ligaments: bool = True) -> EtibiaTrial:
    """SO of one trial's inputs and its TF contact force, time-normalised (EtibiaTrial).
    ``knee_strength``: factor on the max isometric force of the muscles crossing the knee."""
    import dataclasses

    from readysim_mj.so import SOSettings, so_model, static_optimization
    from readysim_mj.so.reaction import knee_reaction, knee_reaction_model

    c0 = _time.process_time()
    settings = so_settings or SOSettings(**SO_COST)
    on = inp.package
    if knee_strength != 1.0:
        on = scale_strength(on, knee_muscles(su.package), knee_strength)
    kin, (t0, t1) = inp.kin, inp.cycle
    extra: dict[str, Any] = {"knee_strength": knee_strength}
    if inp.mode == "rigid":
        som = so_model(on, setup_reserves(su, on), settings)
        so = static_optimization(som, kin, inp.id_result)
        krm = knee_reaction_model(su.package, som.muscle_names, som.idm.coordinates)
        rx = knee_reaction(krm, som.idm, kin, inp.loads, so.muscle_force, inp.body_weight_n,
                           ligaments=ligaments)
        pred_t = {"total": rx.total, "medial": rx.medial, "lateral": rx.lateral}
        extra["pt_force_n"] = normalise(kin.time, rx.pt_force, t0, t1)
        extra["condyle_spacing_m"] = normalise(kin.time, rx.spacing, t0, t1)
        extra["lift_off_fraction"] = float(np.mean(rx.lift_off))
    else:
        floor = {} if so_settings is not None else {"min_activation": DEFORMABLE_MIN_ACTIVATION}
        settings = dataclasses.replace(settings, mode="deformable", **floor)
        so = static_optimization(on, kin, inp.id_result, setup_reserves(su, on), settings)
        missing = [k for k in ("tf_total_n", "tf_medial_n", "tf_lateral_n")
                   if getattr(so, k, None) is None]
        if missing:
            raise ModelError(f"the deformable SO result lacks {', '.join(missing)}")
        pred_t = {"total": np.asarray(so.tf_total_n, float), "medial": np.asarray(so.tf_medial_n, float),
                  "lateral": np.asarray(so.tf_lateral_n, float)}
    pred = {k: normalise(kin.time, v, t0, t1) for k, v in pred_t.items()}
    grf_w = _right_foot_grf(inp.loads)
    m = inp.measured
    extra["reserve_rms"] = float(np.sqrt(np.mean(np.asarray(so.reserve_force)[:, [
        j for j, r in enumerate(so.reserve_names) if r.endswith("_reserve")]] ** 2))) if so.reserve_names else 0.0
    return EtibiaTrial(
        name=inp.name, mode=inp.mode, cycle=(t0, t1), pct=np.linspace(0.0, 100.0, 101),
        body_weight_n=inp.body_weight_n, predicted=pred,
        measured={"total": m.total.copy(), "medial": m.medial.copy(), "lateral": m.lateral.copy()},
        muscle_names=tuple(so.muscle_names), muscle_force=normalise(kin.time, so.muscle_force, t0, t1),
        grf=normalise(kin.time, grf_w, t0, t1), grf_vertical=normalise(kin.time, grf_w[:, 1], t0, t1),
        frames=kin.n, converged_fraction=float(np.mean(so.converged)),
        seconds=inp.seconds + _time.process_time() - c0, extra=extra)


def pooled_rmse(trials: Sequence[EtibiaTrial], part: str) -> float:
    """RMSE (BW) of ``part`` pooled over the trials' 101 points."""
    p = np.concatenate([t.predicted_bw[part] for t in trials])
    m = np.concatenate([t.measured_bw[part] for t in trials])
    return force_metrics(p, m)["rmse"]


def calibrate_knee_strength(su: Setup, inputs: Sequence[TrialInputs],
                            factors: Sequence[float] = STRENGTH_FACTORS,
                            so_settings: Any = None) -> tuple[float, list[dict[str, float]]]:
    """The knee-muscle strength factor minimising total + medial RMSE (BW) pooled over
    ``inputs`` (calibration trials only: og3, og4), and one row per factor tried."""
    rows = []
    best, best_cost = 1.0, np.inf
    for f in factors:
        tr = [predict(su, i, knee_strength=float(f), so_settings=so_settings) for i in inputs]
        tot, med = pooled_rmse(tr, "total"), pooled_rmse(tr, "medial")
        rows.append({"knee_strength": float(f), "total_rmse_bw": tot, "medial_rmse_bw": med,
                     "lateral_rmse_bw": pooled_rmse(tr, "lateral")})
        if tot + med < best_cost:
            best, best_cost = float(f), tot + med
    return best, rows


def lateral_bundles(pkg: Any) -> tuple[str, ...]:
    """The package's ligament bundles among the lateral soft tissues (``LATERAL_TISSUES``)."""
    import re

    rx = re.compile(LATERAL_TISSUES)
    names = tuple(lg["name"] for lg in pkg.meta.get("ligaments", []) if rx.match(lg["name"]))
    if not names:
        raise ModelError(f"the package at {pkg.path} has no ligament bundle matching {LATERAL_TISSUES}")
    return names


def with_lateral_slack(su: Setup, factor: float, cache_dir: str | Path | None = None) -> Setup:
    """``su`` with the slack lengths of its package's lateral soft tissues (:func:`lateral_bundles`)
    times ``factor`` (a package saved under ``cache_dir``, default the system temp folder,
    :func:`readysim_mj.knee.ligaments.slack_variant`); factor 1 gives ``su`` itself. The rigid
    variant and the settled table are kept: the markers' IK does not see the ligaments."""
    import dataclasses
    import tempfile

    from readysim_mj.knee.ligaments import slack_variant

    if float(factor) == 1.0:
        return su
    cache = Path(cache_dir) if cache_dir else Path(tempfile.gettempdir()) / "readysim-mj-cache"
    out = cache / "so_etibia" / f"DM_lateral_slack_{float(factor):.4f}"
    pkg = slack_variant(su.package, lateral_bundles(su.package), float(factor), out)
    return dataclasses.replace(su, package=pkg)


def choose_lateral_slack(runs: Mapping[float, Sequence[EtibiaTrial]]) -> tuple[float, list[dict[str, float]]]:
    """The lateral soft tissues' slack factor whose deformable trials (``runs[factor]``: the
    calibration trials only, og3 and og4) have the least total + medial RMSE (BW, pooled), and
    one row per factor (the same criterion as :func:`calibrate_knee_strength`)."""
    rows: list[dict[str, float]] = []
    best, best_cost = None, np.inf
    for f, tr in runs.items():
        tot, med = pooled_rmse(tr, "total"), pooled_rmse(tr, "medial")
        rows.append({"lateral_slack": float(f), "total_rmse_bw": tot, "medial_rmse_bw": med,
                     "lateral_rmse_bw": pooled_rmse(tr, "lateral"),
                     "converged": float(np.mean([t.converged_fraction for t in tr]))})
        if tot + med < best_cost:
            best, best_cost = float(f), tot + med
    if best is None:
        raise ReadySimError("choose_lateral_slack: no factor was run")
    return best, rows


def _deformable_job(job: tuple) -> EtibiaTrial:
    """One (lateral slack factor, trial) of :func:`deformable_trials`, the setup rebuilt from
    the files (a worker process)."""
    data_dir, cache_dir, package, factor, name, kw, knee_strength, settings = job
    sv = with_lateral_slack(setup(data_dir, cache_dir=cache_dir, package=package), factor, cache_dir)
    return _deformable_trial(sv, name, kw, knee_strength, settings)


def _deformable_trial(sv: Setup, name: str, kw: Mapping[str, Any], knee_strength: float,
                      settings: Any) -> EtibiaTrial:
    return predict(sv, trial_inputs(sv, name, "deformable", **kw), knee_strength=knee_strength,
                   so_settings=settings)


def deformable_trials(su: Setup, jobs: Sequence[tuple[float, str]], *, data_dir: str | Path,
                      cache_dir: str | Path | None = None, quick: bool = False,
                      frames: int | None = None, step: int = 1, knee_strength: float = 1.0,
                      so_settings: Any = None, workers: int = 1) -> list[EtibiaTrial]:
    """The deformable SO of each (lateral slack factor, trial name) in ``jobs``, in order.
    ``workers`` > 1: the jobs run in a process pool, a trial to a worker (its frames stay one
    warm chain, its SO serial), so the results are the ones a serial run gives. The slack
    variants are built here first (the workers only load them)."""
    import dataclasses
    from concurrent.futures import ProcessPoolExecutor

    from readysim_mj.parallel import _mp_context
    from readysim_mj.so import SOSettings

    settings = so_settings or SOSettings(**SO_COST)
    kw = {"quick": quick, "step": step, "frames": frames}
    variants = {f: with_lateral_slack(su, f, cache_dir) for f in sorted({float(f) for f, _ in jobs})}
    if workers <= 1 or len(jobs) <= 1:
        return [_deformable_trial(variants[float(f)], n, kw, knee_strength, settings) for f, n in jobs]
    if su.package.path is None:
        raise ReadySimError("deformable_trials with workers > 1 needs a package loaded from a folder")
    serial = dataclasses.replace(settings, executor="serial", workers=None)
    args = [(str(data_dir), None if cache_dir is None else str(cache_dir), str(su.package.path),
             float(f), n, kw, knee_strength, serial) for f, n in jobs]
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=_mp_context()) as pool:
        return list(pool.map(_deformable_job, args))


def etibia_trials(
    data_dir: str | Path,
    trials: Sequence[str] = TRIALS,
    mode: str = "rigid",
    *,
    knee_strength: float = 1.0,
    quick: bool = False,
    step: int = 1,
    cache_dir: str | Path | None = None,
    package: Any = None,
    so_settings: Any = None,
    workers: int = 1,
    log: Any = None,
) -> list[EtibiaTrial]:
    """Predicted (never fitted to the measurement) and measured TF contact force of DM's gait
    ``trials`` over their right gait cycles (:class:`EtibiaTrial`, 101 points each).

    mode 'rigid': joint reaction of a rigid-knee SO (:mod:`readysim_mj.so.reaction`);
    'deformable': SO with the knee's secondary coordinates in equilibrium (ReadySimError when
    readysim_mj.so.problem does not offer it). ``knee_strength``: factor on the knee muscles'
    max isometric force (1: the model's; calibrate it with :func:`calibrate_knee_strength` on
    og3-og4 only). ``quick``: markers down-sampled by 4; ``step``: every step-th SO frame.
    ``package``: a ModelPackage or its folder (default: converted and cached in
    ``cache_dir``). ``so_settings``: SOSettings (default stress cost, exponent 2)."""
    if mode == "deformable" and not deformable_available():
        raise ReadySimError("the deformable SO mode is not available in readysim_mj.so.problem "
                            "(SOSettings has no mode='deformable')")
    su = setup(data_dir, cache_dir=cache_dir, package=package)
    out = []
    for name in trials:
        inp = trial_inputs(su, name, mode, quick=quick, step=step, workers=workers)
        out.append(predict(su, inp, knee_strength=knee_strength, so_settings=so_settings))
        if log is not None:
            log(f"{name} ({mode}): {out[-1].frames} frames, {out[-1].seconds:.1f} s CPU")
    return out


def _cycle_kinematics(ik: Any, meta: Mapping[str, Any], t0: float, t1: float, dt: float, step: int,
                      frames: int | None = None):
    """Filtered kinematics over the whole IK span, cropped to the frames bracketing [t0, t1],
    every ``step``-th frame (the last one always kept)."""
    import dataclasses

    from readysim_mj.so import prepare_kinematics

    kin = prepare_kinematics(_ik_table(ik), meta, cutoff_hz=CUTOFF_HZ,
                             time_range=(t0 - 1.01 * dt, t1 + 1.01 * dt))
    if kin.time[0] > t0 + 1e-9 or kin.time[-1] < t1 - 1e-9:
        raise ReadySimError(f"the kinematics [{kin.time[0]:.4f}, {kin.time[-1]:.4f}] s do not cover the "
                            f"gait cycle [{t0:.4f}, {t1:.4f}] s")
    if frames is not None and frames >= 2:
        idx = np.unique(np.round(np.linspace(0, kin.n - 1, frames)).astype(int))
        kin = dataclasses.replace(kin, time=kin.time[idx], q=kin.q[idx], qdot=kin.qdot[idx],
                                  qddot=kin.qddot[idx])
    elif step > 1:
        idx = np.unique(np.concatenate([np.arange(0, kin.n, step), [kin.n - 1]]))
        kin = dataclasses.replace(kin, time=kin.time[idx], q=kin.q[idx], qdot=kin.qdot[idx],
                                  qddot=kin.qddot[idx])
    return kin


def _right_foot_grf(loads: Any, body: str = "calcn_r") -> np.ndarray:
    """(n, 3) N: the sum of the loads applied to ``body`` expressed in ground."""
    out = np.zeros((loads.force.shape[0], 3))
    for k in range(loads.k):
        if loads.bodies[k] == body:
            if loads.force_frame[k] != "ground":
                raise ModelError(f"load {loads.names[k]!r} is expressed in {loads.force_frame[k]!r}, "
                                 "expected ground")
            out += loads.force[:, k]
    return out
