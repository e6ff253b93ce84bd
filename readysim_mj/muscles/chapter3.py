"""The dissertation's chapter 3 experiment: deformable knee vs kinematics prescribed from passive
flexion, under maximal isometric extension and flexion (Hume, chapter 3, 3.3.4-3.3.7, 3.4.4-3.4.5,
Table 3.2).

Steps (all at hip flexion 60 deg, no gravity; the dynamometer protocol of
:mod:`readysim_mj.muscles.dynamometer`):

1. Max isometric extension and flexion torque with the deformable knee (strap at the distal
   tibia, secondary coordinates settled, IE rotation held at its passive-flexion value) and with
   the knee's kinematics prescribed from passive flexion (``isometric_torques``).
2. Effective moment arms r = -d tau / dF (:func:`readysim_mj.muscles.moment_arms.effective_moment_arms`)
   of the extensors and flexors, *passive*: about the passive-flexion state (all protocol muscles
   at activation 0.05, their Hill forces held), and *active*: about the max-isometric state of the
   task the muscle is an agonist of (quadriceps under isometric extension, hamstrings under
   isometric flexion; all muscle forces and the strap force of that state held). IE rotation is
   held at its passive value in both (``hold_rotation``), so the two differ by the load state only.
   Per muscle, the RMS over angles of active - passive is Table 3.2's quantity.
3. Tibial AP translation: knee_tx under the isometric task minus its passive-flexion value
   (3.4.5, Figure 3.6; negative = posterior).

Torque percentages compare maxima over the angles (3.4.5: "Maximum flexion torques were 14.6%
... larger"); the extension change is also given at 60 deg, as the text reports it.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import ModelError

__all__ = [
    "Chapter3Result",
    "chapter3_experiment",
    "chapter3_metrics",
    "dissertation_values",
    "chapter3_table",
    "write_chapter3_report",
    "muscle_label",
    "cli_chapter3",
]

QUICK_ANGLES_DEG = (15.0, 60.0, 90.0)
#: [N m] a re-solved max-isometric state whose flexion balance (strap applied) is off by more
#: than this is not the dynamometer's state: its active moment arms are left out of the RMS
STATE_TOL_NM = 1.0

#: Table 3.2's muscle labels from the package's muscle names (first match wins).
_LABELS = (
    ("RF", r"^(recfem|rect_fem|rf)"),
    ("VM", r"^(vasmed|vas_med|vm)"),
    ("VL", r"^(vaslat|vas_lat|vl)"),
    ("VI", r"^(vasint|vas_int|vi)"),
    ("SM", r"^(semimem|sm)"),
    ("ST", r"^(semiten|st)"),
    ("BFL", r"^(bflh|bifemlh|bf_lh)"),
    ("BFS", r"^(bfsh|bifemsh|bf_sh)"),
)
_RECORD_NAMES = {"RF": "rectus_femoris", "VM": "vastus_medialis", "VL": "vastus_lateralis",
                 "VI": "vastus_intermedius", "SM": "semimembranosus", "ST": "semitendinosus",
                 "BFL": "biceps_femoris_long", "BFS": "biceps_femoris_short"}


def muscle_label(name: str) -> str:
    """Table 3.2's label of a muscle (RF, VM, VL, VI, SM, ST, BFL, BFS) or the name itself."""
    for lab, pat in _LABELS:
        if re.match(pat, name):
            return lab
    return name


@dataclass(frozen=True)
class Chapter3Result:
    """The chapter 3 experiment on one package.

    angles_deg (n,); torque curves [N m] in the task's direction: ext_deformable, ext_prescribed,
    flex_deformable, flex_prescribed (n,); muscle_names (m,) the extensors then the flexors,
    groups (m,) "extensor"/"flexor"; ma_passive, ma_active (n, m) [m]: effective moment arms
    -d tau/dF (sign: + flexing; extensors negative); ma_rms_change_mm (m,): RMS over the angles
    where ma_valid (n, m) (the task's max-isometric state converged and was reproduced by the
    re-solve within STATE_TOL_NM, both moment arms finite),
    ma_rms_change_all_mm (m,) over every finite angle; path_ma_passive,
    path_ma_active (n, m) [m]: the dynamometer's tendon excursions along the passive path and the
    loaded quasi-static path (another definition, for comparison); tibia_ap_ext_mm,
    tibia_ap_flex_mm (n,); agonist force sums [N] over the angles: ext/flex x deformable/prescribed;
    converged (n,) per run name; hip_flexion_deg; hold_rotation; dF [N]; cpu_s per stage [s];
    state_residual_nm: per task, the knee-flexion generalized force still needed to hold the
    re-solved max-isometric state with its strap force applied (n,) [N m]; ~0 when the moment
    arms' base state is the dynamometer's.
    """

    package: str
    angles_deg: np.ndarray
    ext_deformable: np.ndarray
    ext_prescribed: np.ndarray
    flex_deformable: np.ndarray
    flex_prescribed: np.ndarray
    muscle_names: tuple[str, ...]
    groups: tuple[str, ...]
    ma_passive: np.ndarray
    ma_active: np.ndarray
    ma_rms_change_mm: np.ndarray
    ma_rms_change_all_mm: np.ndarray
    ma_valid: np.ndarray
    path_ma_passive: np.ndarray
    path_ma_active: np.ndarray
    tibia_ap_ext_mm: np.ndarray
    tibia_ap_flex_mm: np.ndarray
    force_sum: dict[str, float]
    converged: dict[str, np.ndarray]
    hip_flexion_deg: float
    hold_rotation: bool
    dF: float
    cpu_s: dict[str, float] = field(default_factory=dict)
    state_residual_nm: dict[str, np.ndarray] = field(default_factory=dict)

    def muscle(self, name_or_label: str) -> int:
        for i, n in enumerate(self.muscle_names):
            if name_or_label in (n, muscle_label(n)):
                return i
        raise ModelError(f"no muscle {name_or_label!r} in the experiment; muscles {list(self.muscle_names)}")


def _rms(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def _strap_load(pkg, q: np.ndarray, S: float, side: str):
    from readysim_mj.knee.equilibrium import BodyLoad
    from readysim_mj.muscles.dynamometer import strap_geometry

    g = strap_geometry(pkg, q, side)
    return BodyLoad(g["body_name"], force=tuple(float(S) * np.asarray(g["direction_local"])),
                    point=tuple(np.asarray(g["point_local"], float)))


def chapter3_experiment(
    pkg,
    angles_deg: Sequence[float] | None = None,
    *,
    hip_flexion_deg: float = 60.0,
    side: str | None = None,
    dF: float = 10.0,
    levels: int = 3,
    hold_rotation: bool = True,
    moment_arms: bool = True,
) -> Chapter3Result:
    """Run the chapter 3 experiment (see the module docstring) at ``angles_deg`` (default: the
    protocol's nine angles, 5 to 120 deg). ``dF`` [N] and ``levels``: the force perturbations of
    the effective moment arms (+dF ... +levels dF, Theil-Sen slope); ``moment_arms=False`` skips
    them (torques and AP translation only)."""
    from readysim_mj.knee.equilibrium import Loads
    from readysim_mj.muscles.dynamometer import (
        ISOMETRIC_CONTACT,
        PROTOCOL_ANGLES_DEG,
        isometric_torques,
        muscle_groups,
        protocol_activations,
    )
    from readysim_mj.muscles.moment_arms import effective_moment_arms

    ang = np.asarray(PROTOCOL_ANGLES_DEG if angles_deg is None else angles_deg, float)
    if ang.ndim != 1 or ang.size < 2 or not np.all(np.isfinite(ang)):
        raise ModelError(f"angles_deg must be at least two finite angles [deg], found {angles_deg!r}")
    cmap = pkg.coordinate_map()
    side = side or ("r" if "knee_flex_r" in cmap.coordinates else "l")
    groups = muscle_groups(pkg, side)
    ext = tuple(n for n, g in groups.items() if g == "extensor")
    flx = tuple(n for n, g in groups.items() if g == "flexor")
    if not ext or not flx:
        raise ModelError(f"the package lacks the protocol's extensors or flexors (found {groups})",
                         getattr(pkg, "path", None))
    cpu: dict[str, float] = {}
    runs = {}
    for d in ("extension", "flexion"):
        for k in ("deformable", "prescribed"):
            c0 = time.process_time()
            runs[(d, k)] = isometric_torques(pkg, ang, d, knee=k, hip_flexion_deg=hip_flexion_deg, side=side)
            cpu[f"{d}_{k}"] = time.process_time() - c0
    c0 = time.process_time()
    passive = isometric_torques(pkg, ang, "extension", knee="prescribed", hip_flexion_deg=hip_flexion_deg,
                                side=side, activations=protocol_activations(pkg, "passive", side))
    cpu["passive_state"] = time.process_time() - c0
    names = ext + flx
    m = len(names)
    n = len(ang)
    sec_names = passive.secondary_names
    rot = f"knee_rot_{side}"
    i_rot = sec_names.index(rot) if rot in sec_names else -1
    hip = {f"hip_flex_{side}": float(np.radians(hip_flexion_deg))}
    hold = (rot,) if hold_rotation and i_rot >= 0 else ()

    def pose_of(secondary: np.ndarray) -> list[dict[str, float]]:
        if not hold:
            return [dict(hip)] * n
        return [{**hip, rot: float(secondary[k, i_rot])} for k in range(n)]

    def forces(res, k: int) -> dict[str, float]:
        """Every protocol muscle's tension in that state (gastrocnemii included)."""
        return {nm: float(res.muscle_force_n[k, j]) for j, nm in enumerate(res.muscle_names)}

    ma_p = np.full((n, m), np.nan)
    ma_a = np.full((n, m), np.nan)
    residual_torque = {}
    if moment_arms:
        c0 = time.process_time()
        base = [Loads(muscle_forces=forces(passive, k), gravity=False) for k in range(n)]
        inits = [dict(zip(sec_names, passive.secondary[k], strict=True)) for k in range(n)]
        r = effective_moment_arms(pkg, ang, names, base_loads=base, dF=dF, levels=levels,
                                  coordinate=f"knee_flex_{side}", pose=pose_of(passive.secondary),
                                  hold=hold, init=inits, contact=ISOMETRIC_CONTACT)
        ma_p[:] = r.moment_arm
        cpu["moment_arms_passive"] = time.process_time() - c0
        for d, group in (("extension", ext), ("flexion", flx)):
            c0 = time.process_time()
            res = runs[(d, "deformable")]
            base, inits = [], []
            for k in range(n):
                q = cmap.as_vector({**hip, f"knee_flex_{side}": float(np.radians(ang[k]))})
                q[[cmap.index(s) for s in sec_names]] = passive.secondary[k]  # where the strap was set
                S = res.strap_force_n[k]
                ext_loads = (_strap_load(pkg, q, S, side),) if np.isfinite(S) else ()
                base.append(Loads(external=ext_loads, muscle_forces=forces(res, k), gravity=False))
                inits.append(dict(zip(res.secondary_names, res.secondary[k], strict=True)))
            r = effective_moment_arms(pkg, ang, group, base_loads=base, dF=dF, levels=levels,
                                      coordinate=f"knee_flex_{side}", pose=pose_of(res.secondary),
                                      hold=hold, init=inits, contact=ISOMETRIC_CONTACT)
            for j, nm in enumerate(group):
                ma_a[:, names.index(nm)] = r.moment_arm[:, j]
            residual_torque[d] = r.base_torque
            cpu[f"moment_arms_{d}"] = time.process_time() - c0
    # Table 3.2's RMS over the angles whose max-isometric state converged (the dynamometer's
    # force <-> pose fixed point), was reproduced by the re-solve (|residual| <= STATE_TOL_NM)
    # and whose moment arms exist; _all: every finite angle
    valid = np.isfinite(ma_a) & np.isfinite(ma_p)
    for j, nm in enumerate(names):
        task = "extension" if nm in ext else "flexion"
        valid[:, j] &= np.asarray(runs[(task, "deformable")].converged, bool)
        if task in residual_torque:
            valid[:, j] &= np.abs(residual_torque[task]) <= STATE_TOL_NM
    rms = np.array([_rms(np.where(valid[:, j], ma_a[:, j] - ma_p[:, j], np.nan)) * 1000.0 for j in range(m)])
    rms_all = np.array([_rms(ma_a[:, j] - ma_p[:, j]) * 1000.0 for j in range(m)])

    def path_ma(res, group: Sequence[str]) -> np.ndarray:
        out = np.full((n, len(group)), np.nan)
        for j, nm in enumerate(group):
            out[:, j] = res.moment_arm_m[:, res.muscle_names.index(nm)]
        return out

    path_p = np.concatenate([path_ma(runs[("extension", "prescribed")], ext),
                             path_ma(runs[("flexion", "prescribed")], flx)], axis=1)
    path_a = np.concatenate([path_ma(runs[("extension", "deformable")], ext),
                             path_ma(runs[("flexion", "deformable")], flx)], axis=1)

    def fsum(d: str, k: str, group: Sequence[str]) -> float:
        res = runs[(d, k)]
        cols = [res.muscle_names.index(nm) for nm in group]
        return float(np.nansum(res.muscle_force_n[:, cols]))

    force_sum = {f"{d}_{k}": fsum(d, k, ext if d == "extension" else flx)
                 for d in ("extension", "flexion") for k in ("deformable", "prescribed")}
    conv = {f"{d}_{k}": np.asarray(r_.converged, bool) for (d, k), r_ in runs.items()}
    if moment_arms:
        conv["moment_arms_passive"] = np.isfinite(ma_p).all(axis=1)
        conv["moment_arms_active"] = np.isfinite(ma_a).all(axis=1)
    return Chapter3Result(
        package=str(getattr(pkg, "name", None) or pkg.meta.get("name", "model")),
        angles_deg=ang,
        ext_deformable=runs[("extension", "deformable")].torque_nm,
        ext_prescribed=runs[("extension", "prescribed")].torque_nm,
        flex_deformable=runs[("flexion", "deformable")].torque_nm,
        flex_prescribed=runs[("flexion", "prescribed")].torque_nm,
        muscle_names=names,
        groups=tuple("extensor" if nm in ext else "flexor" for nm in names),
        ma_passive=ma_p,
        ma_active=ma_a,
        ma_rms_change_mm=rms,
        ma_rms_change_all_mm=rms_all,
        ma_valid=valid,
        path_ma_passive=path_p,
        path_ma_active=path_a,
        tibia_ap_ext_mm=runs[("extension", "deformable")].tibia_ap_mm,
        tibia_ap_flex_mm=runs[("flexion", "deformable")].tibia_ap_mm,
        force_sum=force_sum,
        converged=conv,
        hip_flexion_deg=float(hip_flexion_deg),
        hold_rotation=bool(hold),
        dF=float(dF),
        cpu_s=cpu,
        state_residual_nm=residual_torque,
    )


# ----------------------------------------------------------------------------- metrics


def _pct(a: float, b: float) -> float:
    return 100.0 * (a - b) / abs(b) if b != 0 and np.isfinite(a) and np.isfinite(b) else float("nan")


def _at(angles: np.ndarray, y: np.ndarray, a: float) -> float:
    i = np.flatnonzero(np.isclose(angles, a))
    return float(y[i[0]]) if i.size else float("nan")


def _peak(angles: np.ndarray, y: np.ndarray, lowest: bool = False) -> tuple[float, float]:
    y = np.asarray(y, float)
    if not np.isfinite(y).any():
        return float("nan"), float("nan")
    i = int(np.nanargmin(y) if lowest else np.nanargmax(y))
    return float(y[i]), float(angles[i])


def _nan(fn, x: np.ndarray) -> float:
    """fn (np.nanmean, np.nanmax) of the finite entries of x; NaN (no warning) when none are."""
    x = np.asarray(x, float)
    return float(fn(x)) if np.isfinite(x).any() else float("nan")


def chapter3_metrics(r: Chapter3Result) -> dict[str, Any]:
    """The experiment's summary numbers (mm, %, N m, deg)."""
    a = r.angles_deg
    grp = np.array(r.groups)
    out: dict[str, Any] = {}
    out["quad_ma_rms_change_mm"] = _nan(np.nanmean, r.ma_rms_change_mm[grp == "extensor"])
    out["ham_ma_rms_change_mm"] = _nan(np.nanmean, r.ma_rms_change_mm[grp == "flexor"])
    out["quad_ma_rms_change_all_mm"] = _nan(np.nanmean, r.ma_rms_change_all_mm[grp == "extensor"])
    out["ham_ma_rms_change_all_mm"] = _nan(np.nanmean, r.ma_rms_change_all_mm[grp == "flexor"])
    out["quad_ma_angles_used"] = int(np.min(r.ma_valid[:, grp == "extensor"].sum(axis=0)))
    out["ham_ma_angles_used"] = int(np.min(r.ma_valid[:, grp == "flexor"].sum(axis=0)))
    for j, nm in enumerate(r.muscle_names):
        out[f"ma_rms_change_mm_{muscle_label(nm)}"] = float(r.ma_rms_change_mm[j])
        out[f"ma_passive_peak_mm_{muscle_label(nm)}"] = _nan(np.nanmax, np.abs(r.ma_passive[:, j])) * 1000
        out[f"ma_active_peak_mm_{muscle_label(nm)}"] = _nan(np.nanmax, np.abs(r.ma_active[:, j])) * 1000
    dp = np.array([_rms(r.path_ma_active[:, j] - r.path_ma_passive[:, j]) * 1000 for j in range(len(grp))])
    out["quad_path_ma_rms_change_mm"] = _nan(np.nanmean, dp[grp == "extensor"])
    out["ham_path_ma_rms_change_mm"] = _nan(np.nanmean, dp[grp == "flexor"])
    def held(v: np.ndarray, key: str) -> np.ndarray:
        """``v`` where the state ``key`` converged (NaN elsewhere: an unconverged state's
        torque or translation is no result)."""
        ok = r.converged.get(key)
        return np.where(np.asarray(ok, bool), np.asarray(v, float), np.nan) if ok is not None else v

    ext_d, ext_p = held(r.ext_deformable, "extension_deformable"), held(r.ext_prescribed, "extension_prescribed")
    flex_d, flex_p = held(r.flex_deformable, "flexion_deformable"), held(r.flex_prescribed, "flexion_prescribed")
    ap_flex, ap_ext = held(r.tibia_ap_flex_mm, "flexion_deformable"), held(r.tibia_ap_ext_mm, "extension_deformable")
    for task, dfm, pre in (("ext", ext_d, ext_p), ("flex", flex_d, flex_p)):
        pd, ad = _peak(a, dfm)
        pp, ap = _peak(a, pre)
        out[f"{task}_peak_deformable_nm"], out[f"{task}_peak_deformable_deg"] = pd, ad
        out[f"{task}_peak_prescribed_nm"], out[f"{task}_peak_prescribed_deg"] = pp, ap
        out[f"{task}_torque_rms_diff_nm"] = _rms(dfm - pre)
        key = "flex_torque_increase_pct" if task == "flex" else "ext_torque_change_pct"
        out[key] = _pct(pd, pp)
    out["ext_torque_change_60deg_pct"] = _pct(_at(a, ext_d, 60.0), _at(a, ext_p, 60.0))
    out["flex_torque_change_30deg_pct"] = _pct(_at(a, flex_d, 30.0), _at(a, flex_p, 30.0))
    out["ext_muscle_force_change_pct"] = _pct(r.force_sum["extension_deformable"], r.force_sum["extension_prescribed"])
    out["flex_muscle_force_change_pct"] = _pct(r.force_sum["flexion_deformable"], r.force_sum["flexion_prescribed"])
    out["tibia_ap_peak_mm"], out["tibia_ap_peak_deg"] = _peak(a, ap_flex, lowest=True)
    out["tibia_ap_ext_peak_mm"], out["tibia_ap_ext_peak_deg"] = _peak(a, ap_ext, lowest=True)
    fin = ap_flex[np.isfinite(ap_flex)]
    out["tibia_ap_flex_posterior_fraction"] = float(np.mean(fin < 0)) if fin.size else float("nan")
    for k, v in r.converged.items():
        out[f"converged_{k}"] = int(np.sum(v))
    for k, v in r.state_residual_nm.items():
        out[f"state_residual_{k}_max_nm"] = _nan(np.nanmax, np.abs(v))
    out["angles"] = len(a)
    return out


def dissertation_values() -> dict[str, dict[str, Any]]:
    """The dissertation's chapter 3 numbers beside our metric names: {metric: {"S1", "S2" (or
    "value"), "unit", "where"}}, read from the transcribed records (readysim_mj.reference)."""
    from readysim_mj.reference import get

    def rec(i: str) -> Any:
        r = get(i)
        return r.value, r

    out: dict[str, dict[str, Any]] = {}

    def both(metric: str, fmt: str) -> None:
        v1, r1 = rec(fmt.format(model="S1"))
        v2, _ = rec(fmt.format(model="S2"))
        out[metric] = {"S1": v1, "S2": v2, "unit": r1.unit, "where": f"{r1.source} (L{r1.line})"}

    for metric, rid in (("quad_ma_rms_change_mm", "ch3.isometric.quadriceps.mean_rms_moment_arm_change"),
                        ("ham_ma_rms_change_mm", "ch3.isometric.hamstrings.mean_rms_moment_arm_change")):
        v, r = rec(rid)
        out[metric] = {"value": v, "unit": r.unit, "where": f"{r.source} (L{r.line})"}
    both("flex_torque_increase_pct", "ch3.deformable.{model}.flexion.max_torque_change")
    both("ext_torque_change_60deg_pct", "ch3.deformable.{model}.extension.torque_change_60deg")
    both("ext_torque_rms_diff_nm", "ch3.deformable.{model}.extension.torque_rms_difference")
    both("flex_torque_rms_diff_nm", "ch3.deformable.{model}.flexion.torque_rms_difference")
    both("ext_muscle_force_change_pct", "ch3.deformable.{model}.extension.muscle_force_change")
    both("flex_muscle_force_change_pct", "ch3.deformable.{model}.flexion.muscle_force_change")
    both("flex_torque_change_30deg_pct", "ch3.deformable.{model}.flexion.torque_change_30deg")
    both("tibia_ap_peak_mm", "ch3.tibial_ap.{model}.flexion.peak")
    both("tibia_ap_ext_peak_mm", "ch3.tibial_ap.{model}.extension.peak")
    both("ext_peak_deformable_nm", "ch3.model.{model}.extension.peak_torque")
    both("ext_peak_deformable_deg", "ch3.model.{model}.extension.peak_angle")
    both("flex_peak_deformable_deg", "ch3.model.{model}.flexion.peak_angle")
    out["tibia_ap_peak_deg"] = {"value": 90.0, "unit": "deg", "where": "Chapter 3, 3.4.5 (L254): "
                                "'Peak changes during isometric flexion ... occurred at 90° of knee flexion'"}
    out["ext_torque_change_pct"] = {"value": None, "unit": "%", "where": "Chapter 3, 3.1 Abstract (L178): "
                                    "'the maximum isometric extension torques ... were similar'"}
    for lab, nm in _RECORD_NAMES.items():
        both(f"ma_rms_change_mm_{lab}", f"ch3.table3_2.{{model}}.{nm}.rms_moment_arm_change")
    return out


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, tuple | list):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, float | int | np.floating | np.integer):
        return f"{float(v):.1f}" if np.isfinite(v) else "nan"
    return str(v)


def chapter3_table(metrics: dict[str, Any]) -> str:
    """Markdown table: our metric beside the dissertation's Model 1 / Model 2 values."""
    ref = dissertation_values()
    lines = ["| metric | ours | dissertation S1 | dissertation S2 | unit | source |", "|---|---|---|---|---|---|"]
    for k, d in ref.items():
        if k not in metrics:
            continue
        s1 = d.get("S1", d.get("value"))
        s2 = d.get("S2", d.get("value") if "value" in d else None)
        lines.append(f"| {k} | {_fmt(metrics[k])} | {_fmt(s1)} | {_fmt(s2) if 'S2' in d else '-'} | "
                     f"{d['unit']} | {d['where']} |")
    return "\n".join(lines) + "\n"


def write_chapter3_report(r: Chapter3Result, out_dir: str | Path, *, figure: bool = True) -> dict[str, Path]:
    """Write chapter3.md (tables), chapter3.json (metrics), chapter3_curves.csv (per angle)
    and, with matplotlib, chapter3.png (torque curves, moment arms, AP translation)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    met = chapter3_metrics(r)
    paths = {"markdown": out / "chapter3.md", "json": out / "chapter3.json", "csv": out / "chapter3_curves.csv"}
    cols = {"angle_deg": r.angles_deg, "ext_deformable_nm": r.ext_deformable, "ext_prescribed_nm": r.ext_prescribed,
            "flex_deformable_nm": r.flex_deformable, "flex_prescribed_nm": r.flex_prescribed,
            "tibia_ap_ext_mm": r.tibia_ap_ext_mm, "tibia_ap_flex_mm": r.tibia_ap_flex_mm}
    for j, nm in enumerate(r.muscle_names):
        cols[f"ma_passive_mm_{nm}"] = r.ma_passive[:, j] * 1000
        cols[f"ma_active_mm_{nm}"] = r.ma_active[:, j] * 1000
    header = ",".join(cols)
    rows = np.column_stack(list(cols.values()))
    np.savetxt(paths["csv"], rows, delimiter=",", header=header, comments="", fmt="%.6g")
    paths["json"].write_text(json.dumps({"package": r.package, "metrics": met, "dissertation": dissertation_values()},
                                        indent=1, default=lambda o: None) + "\n")
    per = ["| muscle | label | group | passive peak (mm) | active peak (mm) | RMS change (mm) |",
           "|---|---|---|---|---|---|"]
    for j, nm in enumerate(r.muscle_names):
        per.append(f"| {nm} | {muscle_label(nm)} | {r.groups[j]} | "
                   f"{_nan(np.nanmax, np.abs(r.ma_passive[:, j])) * 1000:.1f} | "
                   f"{_nan(np.nanmax, np.abs(r.ma_active[:, j])) * 1000:.1f} | {r.ma_rms_change_mm[j]:.2f} |")
    tor = ["| angle (deg) | ext deformable | ext prescribed | flex deformable | flex prescribed | AP ext (mm) | "
           "AP flex (mm) |", "|---|---|---|---|---|---|---|"]
    for k, a in enumerate(r.angles_deg):
        tor.append(f"| {a:g} | {r.ext_deformable[k]:.1f} | {r.ext_prescribed[k]:.1f} | {r.flex_deformable[k]:.1f} | "
                   f"{r.flex_prescribed[k]:.1f} | {r.tibia_ap_ext_mm[k]:.2f} | {r.tibia_ap_flex_mm[k]:.2f} |")
    text = [f"# Chapter 3 experiment: {r.package}", "",
            f"Hip flexion {r.hip_flexion_deg:g} deg, no gravity; effective moment arms -d tau/dF with dF = "
            f"{r.dF:g} N; IE rotation held at its passive value: {r.hold_rotation}.", "",
            "## Ours beside the dissertation (Hume, chapter 3)", "", chapter3_table(met),
            "## Moment arms, passive vs active (Table 3.2)", "", "\n".join(per), "",
            "## Torque [N m] and tibial AP translation (Figures 3.5, 3.6)", "", "\n".join(tor), ""]
    paths["markdown"].write_text("\n".join(text))
    if figure:
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            return paths
        fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
        a = r.angles_deg
        for y, lab, st in ((r.ext_deformable, "extension, deformable", "-"), (r.ext_prescribed, "extension, prescribed", "--"),
                           (r.flex_deformable, "flexion, deformable", "-"), (r.flex_prescribed, "flexion, prescribed", "--")):
            ax[0].plot(a, y, st, marker="o", label=lab)
        ax[0].set(xlabel="knee flexion (deg)", ylabel="max isometric torque (N m)", title="torque (Fig. 3.5)")
        ax[0].legend(fontsize=8)
        for j, nm in enumerate(r.muscle_names):
            line, = ax[1].plot(a, np.abs(r.ma_passive[:, j]) * 1000, "-", label=muscle_label(nm))
            ax[1].plot(a, np.abs(r.ma_active[:, j]) * 1000, "--", color=line.get_color())
        ax[1].set(xlabel="knee flexion (deg)", ylabel="|moment arm| (mm)", title="passive (solid) vs active (dashed)")
        ax[1].legend(fontsize=7, ncol=2)
        ax[2].plot(a, r.tibia_ap_ext_mm, "-o", label="isometric extension")
        ax[2].plot(a, r.tibia_ap_flex_mm, "--o", label="isometric flexion")
        ax[2].axhline(0, color="k", lw=0.5)
        ax[2].set(xlabel="knee flexion (deg)", ylabel="tibial AP - passive (mm)", title="AP translation (Fig. 3.6)")
        ax[2].legend(fontsize=8)
        fig.tight_layout()
        paths["figure"] = out / "chapter3.png"
        fig.savefig(paths["figure"], dpi=110)
        plt.close(fig)
    return paths


# ----------------------------------------------------------------------------- CLI


def cli_chapter3(args) -> int:
    """Run the chapter 3 experiment on a package and write the report; prints the metrics."""
    from readysim_mj.errors import FormatError
    from readysim_mj.mjcf.package import load_package

    angles = None
    if args.quick:
        angles = QUICK_ANGLES_DEG
    elif args.angles:
        try:
            angles = [float(x) for x in str(args.angles).split(",") if x.strip()]
        except ValueError:
            raise FormatError(f"--angles must be numbers separated by commas, found {args.angles!r}") from None
    pkg = load_package(args.package)
    r = chapter3_experiment(pkg, angles, dF=args.df, moment_arms=not args.no_moment_arms)
    paths = write_chapter3_report(r, args.out)
    print(chapter3_table(chapter3_metrics(r)))
    print("written: " + ", ".join(str(p) for p in paths.values()))
    return 0
