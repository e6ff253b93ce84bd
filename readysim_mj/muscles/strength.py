"""Strength calibration to isometric knee torque (``readysim-mj muscles calibrate``).

Targets
-------
Anderson, Madigan & Nussbaum 2007 (J Biomech 40:3105, Table 3 mean coefficients,
``isometric_torque/anderson2007_table3_mean.csv``): the maximum isometric active torque

    T_act(theta) = C1 cos(C2 (theta - C3)) m g h        (theta: knee flexion [rad], flexion +)

for the subject's sex and age group (0: 18-25, 1: 55-65, 2: over 65 years; ``sex="mean"``
averages the male and female curves), scaled by body weight m g [N] and height h [m], plus the
passive torque B1 exp(K1 theta) + B2 exp(K2 theta) [N m] (taken in N m: the table's knee values,
|B2| <= 12.8, would be absurd per unit m g h; signed as the table gives it for each direction,
so it adds in the task's direction). The dynamometer measures their sum, so the target is
T_act + T_pas (``include_passive=False`` drops the passive part). Or a user's table
(:func:`read_torque_csv`).

Calibration
-----------
Free: per muscle of the protocol's groups (extensors, flexors, gastrocnemii) a factor on the
maximum isometric force f_F = F0 / F0_nominal and on the tendon slack length
f_L = l_ts / l_ts_nominal. Bounds (our choice, stated in every result):

- f_F in [0.5, 2.0]: muscle-specific tension estimates span about this factor (0.25 to 1 MPa
  in the literature Zajac 1989, Crit Rev Biomed Eng 17:359, reviews; cadaver PCSA data sets
  differ by up to ~2x, e.g. Ward et al. 2009 vs Wickiewicz et al. 1983);
- f_L in [0.6, 1.2], and every unit's fibre, at the activation of its own task, must reach a
  normalised length of at least ``MIN_PEAK_FIBER`` (0.7) somewhere in the protocol's range:
  a unit whose fibre never leaves the steep ascending limb produces no force at any pose,
  which no sarcomere-length measurement supports (fibres operate around the plateau:
  Burkholder & Lieber 2001, J Exp Biol 204:1529). This is what fixes a unit that is slack
  over the whole range (the default model's vasmed_s_r and vasint_r). Likewise no fibre may
  exceed ``MAX_FIBER`` (1.6) l_opt at any protocol pose of either task (the same source: in
  vivo sarcomere ranges stay below ~1.6 optimal), so the fit cannot buy torque from passive
  fibre stretch (it did with lenhart2015's gastrocnemii, to 2.0 l_opt, without this bound).

Cost (scipy ``least_squares``, trust-region reflective, box bounds): residuals
T_model(theta_k) - T_target(theta_k) [N m] over the extension and flexion curves, the fibre
penalty (``PENALTY_NM`` N m per unit of normalised length short), and a weak pull of log f_F and
log f_L toward 0 (``REG_NM`` N m per e-fold) that picks the smallest change among equal fits.
T_model is the dynamometer protocol with the prescribed knee (secondary coordinates from the
passive-flexion path), where the musculotendon lengths and moment arms do not depend on the
Hill parameters, so each evaluation is one vectorised Hill solve.

The calibrated package: ``meta['muscles'][i]`` gets the new ``max_isometric_force`` and
``tendon_slack_length`` (and ``strength_calibration``: the factors and their source), and the
MuJoCo actuators are refitted to the new Hill parameters (:mod:`readysim_mj.muscles.fit`), so
the simulation sees them; ``meta['strength_calibration']`` records targets, bounds and RMS.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import FormatError, MissingFileError, ModelError, ReadySimError
from readysim_mj.muscles.dynamometer import (
    DEFAULT_HIP_FLEXION_DEG,
    PROTOCOL_ANGLES_DEG,
    isometric_torques,
    muscle_groups,
)

__all__ = [
    "TargetCurves",
    "StrengthCalibration",
    "ANDERSON_FILE",
    "F0_BOUNDS",
    "LTS_BOUNDS",
    "anderson_coefficients",
    "target_curves",
    "read_torque_csv",
    "model_curves",
    "calibrate_strength",
    "write_calibrated_package",
    "calibration_table",
    "calibration_figure",
    "cli_muscles_calibrate",
]

GRAVITY = 9.80665
ANDERSON_FILE = "isometric_torque/anderson2007_table3_mean.csv"
F0_BOUNDS = (0.5, 2.0)
LTS_BOUNDS = (0.6, 1.2)
MIN_PEAK_FIBER = 0.7
MAX_FIBER = 1.6
PENALTY_NM = 200.0
LTS_GRID = 61
REG_NM = 2.0
_SEX = {"male": 0, "m": 0, "female": 1, "f": 1}
_AGE_LABELS = {"18-25": 0, "55-65": 1, "65+": 2, "over65": 2, ">65": 2}
_COLS = ("joint", "direction", "gender", "age", "c1", "c2", "c3", "c4", "c5", "c6",
         "b1", "k1", "b2", "k2")


@dataclass(frozen=True)
class TargetCurves:
    """Target isometric torques: angles_deg (n,), extension_nm and flexion_nm (n,) [N m,
    magnitudes in each task's direction; NaN where a table has none]; source (text)."""

    angles_deg: np.ndarray
    extension_nm: np.ndarray
    flexion_nm: np.ndarray
    source: str

    def curve(self, direction: str) -> np.ndarray:
        return self.extension_nm if direction == "extension" else self.flexion_nm


@dataclass(frozen=True)
class StrengthCalibration:
    """Result of :func:`calibrate_strength`.

    muscle_names (m,), group (m,); f0_nominal, f0 (m,) [N]; lts_nominal, lts (m,) [m];
    targets; before / after: {"extension": IsometricResult, "flexion": IsometricResult}
    (prescribed knee, at the targets' angles); ext_rms_nm / flex_rms_nm before and after;
    bounds {"max_isometric_force": (lo, hi), "tendon_slack_length": (lo, hi)} (factors);
    peak_fiber_length (m,) after (normalised, the largest over the own task's angles);
    success, message, evaluations (the optimiser's)."""

    muscle_names: tuple[str, ...]
    group: tuple[str, ...]
    f0_nominal: np.ndarray
    f0: np.ndarray
    lts_nominal: np.ndarray
    lts: np.ndarray
    targets: TargetCurves
    before: dict[str, Any]
    after: dict[str, Any]
    ext_rms_before_nm: float
    flex_rms_before_nm: float
    ext_rms_nm: float
    flex_rms_nm: float
    bounds: dict[str, tuple[float, float]]
    peak_fiber_length: np.ndarray
    success: bool
    message: str
    evaluations: int

    def overrides(self) -> dict[str, dict[str, float]]:
        """hill_overrides for :func:`isometric_torques` with the calibrated values."""
        return {n: {"max_isometric_force": float(f), "tendon_slack_length": float(t)}
                for n, f, t in zip(self.muscle_names, self.f0, self.lts, strict=True)}


# ----------------------------------------------------------------------------- targets


def _num(text: str, path: Path, line: int, col: int, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise FormatError(f"{what} = {text!r} is not a number", path, line=line, column=col) from None
    if not math.isfinite(v):
        raise FormatError(f"{what} = {text!r} is not finite", path, line=line, column=col)
    return v


def anderson_coefficients(data_dir: str | Path) -> dict[tuple[int, int, int, int], dict[str, float]]:
    """Rows of Anderson 2007 Table 3 by (joint, direction, gender, age group): {c1..k2}."""
    path = Path(data_dir) / ANDERSON_FILE
    if not path.is_file():
        raise MissingFileError("Anderson 2007 coefficient table not found", path)
    out: dict[tuple[int, int, int, int], dict[str, float]] = {}
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or len(rows[0]) != len(_COLS):
        raise FormatError(f"header has {len(rows[0]) if rows else 0} columns, expected {len(_COLS)} "
                          f"({', '.join(_COLS)})", path, line=1)
    for ln, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(_COLS):
            raise FormatError(f"{len(row)} columns, expected {len(_COLS)}", path, line=ln)
        vals = [_num(c, path, ln, j + 1, _COLS[j]) for j, c in enumerate(row)]
        key = tuple(int(v) for v in vals[:4])
        out[key] = dict(zip(_COLS[4:], vals[4:], strict=True))  # type: ignore[index]
    return out


def age_group(age: int | float | str) -> int:
    """Anderson's age group: 0 (18-25), 1 (55-65), 2 (over 65) from a group index, a label
    ("18-25", "55-65", "65+") or an age in years (< 45: 0, 45-65: 1, > 65: 2; the table has no
    group for 26-54: the nearest is used)."""
    if isinstance(age, str):
        s = age.strip().lower().replace(" ", "")
        if s in _AGE_LABELS:
            return _AGE_LABELS[s]
        try:
            age = float(s)
        except ValueError:
            raise ModelError(f"age {age!r} is neither a group (0, 1, 2, 18-25, 55-65, 65+) nor "
                             "an age in years") from None
    a = float(age)
    if a in (0.0, 1.0, 2.0):
        return int(a)
    if not 5.0 <= a <= 120.0:
        raise ModelError(f"age {age!r} is out of range: expected a group 0/1/2 or years 5-120")
    return 0 if a < 45.0 else (1 if a <= 65.0 else 2)


def target_curves(data_dir: str | Path, sex: str, age_group_or_years: int | float | str,
                  mass_kg: float, height_m: float, *,
                  angles_deg: Sequence[float] = PROTOCOL_ANGLES_DEG,
                  include_passive: bool = True) -> TargetCurves:
    """Anderson 2007 knee extension and flexion isometric torque [N m] (module docstring)."""
    sx = str(sex).strip().lower()
    if sx not in (*_SEX, "mean"):
        raise ModelError(f"sex must be 'male', 'female' or 'mean', found {sex!r}")
    if not (20.0 <= float(mass_kg) <= 250.0):
        raise ModelError(f"mass {mass_kg} kg is out of range (20-250 kg)")
    if not (1.0 <= float(height_m) <= 2.5):
        raise ModelError(f"height {height_m} m is out of range (1.0-2.5 m; give metres)")
    grp = age_group(age_group_or_years)
    coef = anderson_coefficients(data_dir)
    genders = (0, 1) if sx == "mean" else (_SEX[sx],)
    th = np.radians(np.asarray(angles_deg, float))
    scale = float(mass_kg) * GRAVITY * float(height_m)
    curves = []
    for d in (0, 1):
        acc = np.zeros_like(th)
        for g in genders:
            c = coef.get((1, d, g, grp))
            if c is None:
                raise FormatError(f"no knee row for direction {d}, gender {g}, age group {grp}",
                                  Path(data_dir) / ANDERSON_FILE)
            t = c["c1"] * np.cos(c["c2"] * (th - c["c3"])) * scale
            if include_passive:
                t = t + c["b1"] * np.exp(c["k1"] * th) + c["b2"] * np.exp(c["k2"] * th)
            acc += t
        curves.append(acc / len(genders))
    src = (f"Anderson et al. 2007 Table 3 (knee, {sx}, age group {grp}), x {mass_kg:g} kg x g x "
           f"{height_m:g} m" + (", passive torque added" if include_passive else ""))
    return TargetCurves(np.asarray(angles_deg, float), curves[0], curves[1], src)


def _cell(row: list[str], j: int, what: str, path: Path, line: int) -> float:
    if j < 0 or not row[j].strip():
        return math.nan
    return _num(row[j].strip(), path, line, j + 1, what)


def read_torque_csv(path: str | Path) -> TargetCurves:
    """A user's torque-angle table: CSV with a header naming ``flexion_deg`` (knee flexion,
    deg), ``extension_nm`` and/or ``flexion_nm`` (magnitudes, N m; empty cells allowed);
    '#' lines are comments. Raises FormatError naming the line and column on bad content."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError("torque-angle table not found", path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise FormatError("not a text CSV file", path) from None
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines())
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise FormatError("empty file, expected a header flexion_deg,extension_nm,flexion_nm", path)
    hl, header = lines[0]
    cols = [c.strip().lower() for c in next(csv.reader([header]))]
    if "flexion_deg" not in cols:
        raise FormatError(f"header {cols} has no 'flexion_deg' column (knee flexion in degrees)",
                          path, line=hl)
    if "extension_nm" not in cols and "flexion_nm" not in cols:
        raise FormatError(f"header {cols} has neither 'extension_nm' nor 'flexion_nm' (N m)",
                          path, line=hl)
    ia = cols.index("flexion_deg")
    ie = cols.index("extension_nm") if "extension_nm" in cols else -1
    jf = cols.index("flexion_nm") if "flexion_nm" in cols else -1
    ang, ext, flx = [], [], []
    for ln, raw in lines[1:]:
        row = next(csv.reader([raw]))
        if len(row) != len(cols):
            raise FormatError(f"{len(row)} columns, expected {len(cols)} as in the header", path, line=ln)
        a = _num(row[ia].strip(), path, ln, ia + 1, "flexion_deg")
        if not -20.0 <= a <= 180.0:
            raise FormatError(f"flexion_deg = {a:g} is out of range (-20..180 deg)", path, line=ln,
                              column=ia + 1)
        ang.append(a)
        ext.append(_cell(row, ie, "extension_nm", path, ln))
        flx.append(_cell(row, jf, "flexion_nm", path, ln))
    if len(ang) < 2:
        raise FormatError(f"{len(ang)} data rows, expected at least 2", path)
    if len(set(ang)) != len(ang):
        raise FormatError("flexion_deg has repeated angles", path)
    order = np.argsort(ang)
    return TargetCurves(np.asarray(ang)[order], np.asarray(ext)[order], np.asarray(flx)[order],
                        f"user table {path}")


# ----------------------------------------------------------------------------- model curves


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    d = np.asarray(a, float) - np.asarray(b, float)
    d = d[np.isfinite(d)]
    return float(np.sqrt(np.mean(d * d))) if d.size else math.nan


def model_curves(pkg, angles_deg: Sequence[float], *, knee: str = "prescribed",
                 hip_flexion_deg: float = DEFAULT_HIP_FLEXION_DEG,
                 hill_overrides: Mapping[str, Mapping[str, float]] | None = None,
                 side: str | None = None) -> dict[str, Any]:
    """{"extension": IsometricResult, "flexion": IsometricResult} of the protocol."""
    return {d: isometric_torques(pkg, angles_deg, d, knee=knee, hip_flexion_deg=hip_flexion_deg,
                                 hill_overrides=hill_overrides, side=side)
            for d in ("extension", "flexion")}


def calibrate_strength(
    pkg,
    targets: TargetCurves,
    *,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    hip_flexion_deg: float = DEFAULT_HIP_FLEXION_DEG,
    side: str | None = None,
    reg_nm: float = REG_NM,
    max_nfev: int = 4000,
    outer: int = 2,
) -> StrengthCalibration:
    """Least-squares calibration of F0 and l_ts per protocol muscle (module docstring).
    ``bounds``: {"max_isometric_force": (lo, hi), "tendon_slack_length": (lo, hi)} as factors of
    the nominal values (defaults F0_BOUNDS, LTS_BOUNDS). ``outer``: fits, each on the passive
    path of the previous one's parameters (the first on the nominal path)."""
    from readysim_mj.muscles.dynamometer import hill_params_for

    b = {"max_isometric_force": F0_BOUNDS, "tendon_slack_length": LTS_BOUNDS}
    for k, v in dict(bounds or {}).items():
        if k not in b:
            raise ModelError(f"bounds has an unknown entry {k!r}, expected max_isometric_force or "
                             "tendon_slack_length")
        lo, hi = (float(x) for x in v)
        if not 0.0 < lo <= 1.0 <= hi:
            raise ModelError(f"bounds[{k!r}] = {v!r}: expected factors lo <= 1 <= hi, lo > 0")
        b[k] = (lo, hi)
    angles = np.asarray(targets.angles_deg, float)
    groups = muscle_groups(pkg, side)
    if not groups:
        raise ModelError("the package has none of the protocol's muscles (quadriceps, hamstrings, "
                         "gastrocnemii)")
    before = model_curves(pkg, angles, hip_flexion_deg=hip_flexion_deg, side=side)
    # the passive path (hence lengths and moment arms) depends on the Hill parameters through
    # the passive muscle forces: refit on the path of the previous fit (outer iterations)
    ov: dict[str, dict[str, float]] | None = None
    curves = before
    total = 0
    for _ in range(max(1, int(outer))):
        ov, sol = _fit_on_path(pkg, curves, targets, groups, angles, b, reg_nm, max_nfev, side,
                               ov)
        total += int(sol.nfev)
        curves = model_curves(pkg, angles, hip_flexion_deg=hip_flexion_deg, hill_overrides=ov,
                              side=side)
    after = curves
    names = tuple(groups)
    hp0 = hill_params_for(pkg, names)
    f0n, ltsn = hp0.max_isometric_force.copy(), hp0.tendon_slack_length.copy()
    m = len(names)
    x = np.r_[[ov[n]["max_isometric_force"] / f0n[i] for i, n in enumerate(names)],
              [ov[n]["tendon_slack_length"] / ltsn[i] for i, n in enumerate(names)]]
    own = np.array(["extension" if groups[n] == "extensor" else "flexion" for n in names])
    peak = np.zeros(m)
    for d in ("extension", "flexion"):
        mine = own == d
        peak[mine] = _fiber_lengths(after[d], names, mine)
    return StrengthCalibration(
        muscle_names=names, group=tuple(groups[n] for n in names), f0_nominal=f0n,
        f0=f0n * x[:m], lts_nominal=ltsn, lts=ltsn * x[m:], targets=targets, before=before,
        after=after,
        ext_rms_before_nm=_rms(before["extension"].torque_nm, targets.extension_nm),
        flex_rms_before_nm=_rms(before["flexion"].torque_nm, targets.flexion_nm),
        ext_rms_nm=_rms(after["extension"].torque_nm, targets.extension_nm),
        flex_rms_nm=_rms(after["flexion"].torque_nm, targets.flexion_nm),
        bounds=b, peak_fiber_length=peak, success=bool(sol.success), message=str(sol.message),
        evaluations=total,
    )


def _fit_on_path(pkg, before, targets, groups, angles, b, reg_nm, max_nfev, side, ov_start):
    """One least-squares fit with the lengths and moment arms of ``before`` held fixed;
    returns (hill overrides, scipy result)."""
    from scipy.optimize import least_squares

    from readysim_mj.muscles.dynamometer import hill_params_for
    from readysim_mj.muscles.hill import hill_force

    names = tuple(groups)
    hp0 = hill_params_for(pkg, names)
    f0n, ltsn = hp0.max_isometric_force.copy(), hp0.tendon_slack_length.copy()
    m = len(names)
    tasks = []
    for d, res in before.items():
        idx = np.array([names.index(n) for n in res.muscle_names])
        a = np.zeros((m,))
        a[idx] = res.activation
        L = np.zeros((len(angles), m))
        r = np.zeros((len(angles), m))
        L[:, idx], r[:, idx] = res.mt_length_m, res.moment_arm_m
        used = np.zeros(m, bool)
        used[idx] = True
        tgt = targets.curve(d)
        tasks.append((d, 1.0 if d == "flexion" else -1.0, a, L, r, used, tgt))
    own = np.array(["extension" if groups[n] == "extensor" else "flexion" for n in names])
    lo_l, hi_l = b["tendon_slack_length"]
    # F = F0 f(L, a; l_ts): F0 cancels from the fibre-tendon equilibrium, so tabulate the
    # normalised force and fibre length on a grid of l_ts factors once (one vectorised Hill
    # solve per node over both tasks) and interpolate linearly in the factor
    grid = np.linspace(lo_l, hi_l, LTS_GRID)
    Ls = np.concatenate([t[3] for t in tasks])
    As = np.concatenate([np.broadcast_to(np.where(t[5], t[2], 0.01), t[3].shape) for t in tasks])
    fn = np.zeros((LTS_GRID, *Ls.shape))
    lnorm = np.zeros_like(fn)
    for g, fac in enumerate(grid):
        st = hill_force(replace(hp0, tendon_slack_length=ltsn * fac), Ls, 0.0, As, tendon="model")
        fn[g] = st.tendon_force / f0n
        lnorm[g] = st.norm_fiber_length
    n_a = len(angles)
    rows_of = {t[0]: slice(k * n_a, (k + 1) * n_a) for k, t in enumerate(tasks)}

    def interp(tab: np.ndarray, fl: np.ndarray) -> np.ndarray:
        u = (np.clip(fl, lo_l, hi_l) - lo_l) / (hi_l - lo_l) * (LTS_GRID - 1)
        i0 = np.minimum(np.floor(u).astype(int), LTS_GRID - 2)
        w = u - i0
        cols = np.arange(m)
        return tab[i0, :, cols].T * (1 - w) + tab[i0 + 1, :, cols].T * w

    def evaluate(x: np.ndarray):
        F = f0n * x[:m] * interp(fn, x[m:])
        ln = interp(lnorm, x[m:])
        return F, ln

    def residual(x: np.ndarray) -> np.ndarray:
        F, ln = evaluate(x)
        out = []
        peak = np.zeros(m)
        for d, sign, _a, _L, r, used, tgt in tasks:
            rows = rows_of[d]
            T = sign * np.sum(np.where(used, F[rows], 0.0) * r, axis=1)
            ok = np.isfinite(tgt)
            out.append(T[ok] - tgt[ok])
            mine = own == d
            peak[mine] = np.max(ln[rows][:, mine], axis=0)
        out.append(PENALTY_NM * np.maximum(0.0, MIN_PEAK_FIBER - peak))
        out.append(PENALTY_NM * np.maximum(0.0, np.max(ln, axis=0) - MAX_FIBER))
        out.append(reg_nm * np.log(x))
        return np.concatenate(out)

    lo = np.r_[np.full(m, b["max_isometric_force"][0]), np.full(m, lo_l)]
    hi = np.r_[np.full(m, b["max_isometric_force"][1]), np.full(m, hi_l)]
    best = None
    # a few starts: nominal, and tendons 15% / 30% shorter (a slack unit's cost is flat in l_ts
    # until its fibre reaches the active range)
    starts = [np.r_[np.ones(m), np.full(m, f)] for f in (1.0, 0.85, 0.7)]
    if ov_start:
        starts.insert(0, np.r_[[ov_start[n]["max_isometric_force"] / f0n[i] for i, n in enumerate(names)],
                               [ov_start[n]["tendon_slack_length"] / ltsn[i] for i, n in enumerate(names)]])
    for x0 in starts:
        x0 = np.clip(x0, lo, hi)
        try:
            sol = least_squares(residual, x0, bounds=(lo, hi), diff_step=1e-3,
                                max_nfev=max_nfev, method="trf")
        except (ValueError, ReadySimError) as e:
            raise ModelError(f"strength calibration failed: {e}") from None
        if best is None or sol.cost < best.cost:
            best = sol
    sol = best
    x = sol.x
    ov = {n: {"max_isometric_force": float(f0n[i] * x[i]), "tendon_slack_length": float(ltsn[i] * x[m + i])}
          for i, n in enumerate(names)}
    return ov, sol


def _fiber_lengths(res, names: Sequence[str], mine: np.ndarray) -> np.ndarray:
    """Largest normalised fibre length over the angles of ``res`` for the muscles ``mine``."""
    sel = [n for n, k in zip(names, mine, strict=True) if k]
    return np.array([float(res.fiber_length_norm[:, res.muscle_names.index(n)].max()) for n in sel])


# ----------------------------------------------------------------------------- outputs


def write_calibrated_package(pkg, cal: StrengthCalibration, out_dir: str | Path, *,
                             quick_fit: bool = False) -> Path:
    """Write ``pkg`` with the calibrated Hill parameters in its metadata and its MuJoCo
    actuators refitted to them (:func:`readysim_mj.muscles.fit.fit_model`), to ``out_dir``."""
    from readysim_mj.mjcf.package import ModelPackage, write_package
    from readysim_mj.muscles.fit import _package_meshes, apply_fit, fit_model

    by = {n: i for i, n in enumerate(cal.muscle_names)}
    muscles = []
    for e in pkg.meta.get("muscles", []):
        i = by.get(e["name"])
        if i is None:
            muscles.append(e)
            continue
        muscles.append({**e, "max_isometric_force": float(cal.f0[i]),
                        "tendon_slack_length": float(cal.lts[i]),
                        "strength_calibration": {
                            "max_isometric_force_nominal": float(cal.f0_nominal[i]),
                            "tendon_slack_length_nominal": float(cal.lts_nominal[i]),
                            "f0_factor": float(cal.f0[i] / cal.f0_nominal[i]),
                            "lts_factor": float(cal.lts[i] / cal.lts_nominal[i]),
                            "source": cal.targets.source}})
    meta = {**pkg.meta, "muscles": muscles}
    meta["strength_calibration"] = {
        "targets": cal.targets.source, "angles_deg": cal.targets.angles_deg.tolist(),
        "bounds_factors": {k: list(v) for k, v in cal.bounds.items()},
        "min_peak_fiber_length": MIN_PEAK_FIBER, "max_fiber_length": MAX_FIBER,
        "ext_rms_nm_before": cal.ext_rms_before_nm, "flex_rms_nm_before": cal.flex_rms_before_nm,
        "ext_rms_nm": cal.ext_rms_nm, "flex_rms_nm": cal.flex_rms_nm,
        "knee": "prescribed (passive-flexion path)", "protocol": "dissertation ch3 3.3.4-3.3.7",
    }
    pkg2 = ModelPackage(path=pkg.path, model=pkg.model, spec=pkg.spec, meta=meta)
    res = fit_model(pkg2, list(cal.muscle_names), quick=quick_fit)
    spec, meta2 = apply_fit(pkg2, res)
    meta2["strength_calibration"]["mujoco_refit"] = {
        "muscles": list(cal.muscle_names), "median_force_rms_norm": res.median,
        "max_force_rms_norm": res.max, "quick": quick_fit}
    meshes = _package_meshes(Path(pkg.path)) if pkg.path is not None else {}
    return write_package(spec, meta2, out_dir, meshes)


def calibration_table(cal: StrengthCalibration) -> str:
    """Markdown: torque per angle (target, before, after) and the parameters per muscle."""
    t = cal.targets
    lines = [f"Targets: {t.source}", "",
             "| knee flexion (deg) | ext target (N m) | ext before | ext after | flex target (N m) "
             "| flex before | flex after |", "|---|---|---|---|---|---|---|"]
    eb, ea = cal.before["extension"].torque_nm, cal.after["extension"].torque_nm
    fb, fa = cal.before["flexion"].torque_nm, cal.after["flexion"].torque_nm
    for k, a in enumerate(t.angles_deg):
        lines.append(f"| {a:g} | {t.extension_nm[k]:.1f} | {eb[k]:.1f} | {ea[k]:.1f} | "
                     f"{t.flexion_nm[k]:.1f} | {fb[k]:.1f} | {fa[k]:.1f} |")
    lines += [f"| RMS | | {cal.ext_rms_before_nm:.1f} | {cal.ext_rms_nm:.1f} | | "
              f"{cal.flex_rms_before_nm:.1f} | {cal.flex_rms_nm:.1f} |", "",
              "| muscle | group | F0 nominal (N) | F0 (N) | factor | l_ts nominal (mm) | l_ts (mm) "
              "| factor | peak l~ |", "|---|---|---|---|---|---|---|---|---|"]
    for i, n in enumerate(cal.muscle_names):
        lines.append(f"| {n} | {cal.group[i]} | {cal.f0_nominal[i]:.1f} | {cal.f0[i]:.1f} | "
                     f"{cal.f0[i] / cal.f0_nominal[i]:.3f} | {1000 * cal.lts_nominal[i]:.1f} | "
                     f"{1000 * cal.lts[i]:.1f} | {cal.lts[i] / cal.lts_nominal[i]:.3f} | "
                     f"{cal.peak_fiber_length[i]:.2f} |")
    bf, bl = cal.bounds["max_isometric_force"], cal.bounds["tendon_slack_length"]
    lines += ["", f"Bounds: F0 x [{bf[0]:g}, {bf[1]:g}], l_ts x [{bl[0]:g}, {bl[1]:g}], peak "
              f"normalised fibre length >= {MIN_PEAK_FIBER:g}, every fibre <= {MAX_FIBER:g}. Knee prescribed on the passive-"
              "flexion path; hip 60 deg; no gravity."]
    return "\n".join(lines) + "\n"


def calibration_figure(cal: StrengthCalibration, path: str | Path) -> Path:
    """PNG: extension and flexion torque vs knee flexion, target / before / after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
    t = cal.targets
    for ax, d in zip(axes, ("extension", "flexion"), strict=True):
        ax.plot(t.angles_deg, t.curve(d), "k-o", label="target")
        ax.plot(cal.before[d].flexion_deg, cal.before[d].torque_nm, "--s", color="tab:gray",
                label="model before")
        ax.plot(cal.after[d].flexion_deg, cal.after[d].torque_nm, "-^", color="tab:blue",
                label="model calibrated")
        rb = cal.ext_rms_before_nm if d == "extension" else cal.flex_rms_before_nm
        ra = cal.ext_rms_nm if d == "extension" else cal.flex_rms_nm
        ax.set_title(f"isometric {d} (RMS {rb:.1f} -> {ra:.1f} N m)")
        ax.set_xlabel("knee flexion (deg)")
        ax.set_ylabel(f"{d} torque (N m)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- CLI


def cli_muscles_calibrate(args) -> int:
    """``readysim-mj muscles calibrate``: calibrate, write package, table (.md) and figure.

    Errors are raised as readysim_mj errors, for the CLI's central handler to report."""
    from readysim_mj.checks.registry import find_data_dir
    from readysim_mj.errors import DataMissingError
    from readysim_mj.mjcf.package import load_package

    anderson = str(args.target).lower() == "anderson"
    if anderson and (args.mass is None or args.height is None):
        raise ReadySimError("the Anderson target needs --mass (kg) and --height (m)")
    pkg = load_package(args.package)
    if anderson:
        data = find_data_dir(args.data)
        if data is None or not data.is_dir():
            raise DataMissingError("the Anderson target needs the shared data folder (--data DIR)",
                                   args.data)
        targets = target_curves(data, args.sex, args.age, args.mass, args.height)
    else:
        targets = read_torque_csv(args.target)
    cal = calibrate_strength(pkg, targets)
    out = write_calibrated_package(pkg, cal, args.out, quick_fit=bool(getattr(args, "quick_fit", False)))
    table = Path(out) / "strength_calibration.md"
    try:
        table.write_text(calibration_table(cal))
    except OSError as e:
        raise ReadySimError(f"cannot write the calibration table ({e.strerror})", table) from None
    calibration_figure(cal, Path(out) / "strength_calibration.png")
    print(calibration_table(cal))
    print(f"extension RMS {cal.ext_rms_before_nm:.1f} -> {cal.ext_rms_nm:.1f} N m, flexion RMS "
          f"{cal.flex_rms_before_nm:.1f} -> {cal.flex_rms_nm:.1f} N m; wrote {out}")
    return 0
