"""`validate strength`: strength calibration to isometric knee torque (issue 5 item 4).

Model (option ``model``): ``default`` (the built-in model: the dissertation's subject, Table 3.1
parameters) or ``lenhart2015`` (converted from the shared data, kept in ``work_dir``, default
/tmp/readysim_strength_checks; option ``package=DIR`` uses a converted package as it is).
Targets: Anderson et al. 2007 knee curves for the dissertation's cohort (3.3.1: 6 men and 6
women, so ``sex=mean``; 29.3 years -> age group 18-25; 70.29 kg; 1.7691 m), options ``sex``,
``age``, ``mass``, ``height`` override them. Protocol: chapter 3 dynamometer (hip 60 deg,
agonists 1.0, antagonists 0.05, gastrocnemii 0.05/0.30), prescribed knee on the passive-flexion
path, at 5, 15, 30, 45, 60, 75, 90, 105, 120 deg (quick: 15, 45, 75, 105).
Passes when ext_rms_nm and flex_rms_nm after calibration are <= 12 N m (the dissertation's
calibrated Abaqus models: 16.6 / 19.4 N m extension, 16.0 / 17.9 N m flexion).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.checks.registry import CheckContext, CheckResult, register

RMS_MAX = 12.0
COHORT = {"sex": "mean", "age": 29.3, "mass": 70.29, "height": 1.7691}  # dissertation 3.3.1
QUICK_ANGLES = (15.0, 45.0, 75.0, 105.0)


def _package(ctx: CheckContext):
    which = str(ctx.options.get("model", "default"))
    given = ctx.options.get("package")
    from readysim_mj.mjcf.package import load_package

    if given:
        return load_package(given), f"package {given}"
    if which == "default":
        from readysim_mj.mjcf.default_model import load_default

        return load_default(), "default"
    from readysim_mj.checks.packages import check_package

    data = ctx.require_data()
    out = Path(ctx.options.get("work_dir", "/tmp/readysim_strength_checks")) / which
    return check_package(ctx, data / which / f"{which}.osim", out), which


def _peak(angles: np.ndarray, torque: np.ndarray) -> tuple[float, float]:
    i = int(np.nanargmax(torque))
    return float(torque[i]), float(angles[i])


@register("validate", "strength", "strength calibration to Anderson 2007 isometric knee torque")
def validate_strength(ctx: CheckContext) -> CheckResult:
    """Calibrate F0 and l_ts to isometric extension/flexion torque: RMS before/after, peaks."""
    from readysim_mj.muscles.dynamometer import PROTOCOL_ANGLES_DEG
    from readysim_mj.muscles.strength import calibrate_strength, target_curves

    pkg, which = _package(ctx)
    data = ctx.require_data()
    opt = {k: ctx.options.get(k, v) for k, v in COHORT.items()}
    angles = QUICK_ANGLES if ctx.quick else PROTOCOL_ANGLES_DEG
    targets = target_curves(data, str(opt["sex"]), opt["age"], float(opt["mass"]),
                            float(opt["height"]), angles_deg=angles)
    t0, c0 = time.perf_counter(), time.process_time()
    cal = calibrate_strength(pkg, targets)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    metrics: dict[str, Any] = {"model": which, "n_angles": len(angles),
                               "ext_rms_nm": cal.ext_rms_nm, "flex_rms_nm": cal.flex_rms_nm,
                               "ext_rms_nm_before": cal.ext_rms_before_nm,
                               "flex_rms_nm_before": cal.flex_rms_before_nm}
    for d, short in (("extension", "ext"), ("flexion", "flex")):
        tp, ta = _peak(targets.angles_deg, targets.curve(d))
        metrics[f"{short}_peak_nm_target"], metrics[f"{short}_peak_angle_target_deg"] = tp, ta
        for when, res in (("before", cal.before[d]), ("after", cal.after[d])):
            p, a = _peak(res.flexion_deg, res.torque_nm)
            metrics[f"{short}_peak_nm_{when}"], metrics[f"{short}_peak_angle_{when}_deg"] = p, a
    f_fac = cal.f0 / cal.f0_nominal
    l_fac = cal.lts / cal.lts_nominal
    bf, bl = cal.bounds["max_isometric_force"], cal.bounds["tendon_slack_length"]
    metrics.update({
        "f0_factor_min": float(f_fac.min()), "f0_factor_max": float(f_fac.max()),
        "lts_factor_min": float(l_fac.min()), "lts_factor_max": float(l_fac.max()),
        "n_params_at_bound": int(np.sum(np.isclose(f_fac, bf[0]) | np.isclose(f_fac, bf[1]))
                                 + np.sum(np.isclose(l_fac, bl[0]) | np.isclose(l_fac, bl[1]))),
        "n_muscles": len(cal.muscle_names),
        "optimizer_success": cal.success, "optimizer_evaluations": cal.evaluations,
        "calibrate_wall_s": wall, "calibrate_cpu_s": cpu,
    })
    # units that produce no force anywhere in their own task, before and after
    for when, curves in (("before", cal.before), ("after", cal.after)):
        dead = []
        for n, g in zip(cal.muscle_names, cal.group, strict=True):
            res = curves["extension" if g == "extensor" else "flexion"]
            if n in res.muscle_names and np.max(res.muscle_force_n[:, res.muscle_names.index(n)]) < 1.0:
                dead.append(n)
        metrics[f"n_units_without_force_{when}"] = len(dead)
        metrics[f"units_without_force_{when}"] = ",".join(dead)
    rows = []
    for k, a in enumerate(targets.angles_deg):
        rows.append({"flexion_deg": float(a), "ext_target": float(targets.extension_nm[k]),
                     "ext_before": float(cal.before["extension"].torque_nm[k]),
                     "ext_after": float(cal.after["extension"].torque_nm[k]),
                     "flex_target": float(targets.flexion_nm[k]),
                     "flex_before": float(cal.before["flexion"].torque_nm[k]),
                     "flex_after": float(cal.after["flexion"].torque_nm[k])})
    params = [{"muscle": n, "group": g, "f0_nominal": float(cal.f0_nominal[i]), "f0": float(cal.f0[i]),
               "lts_nominal_mm": 1000 * float(cal.lts_nominal[i]), "lts_mm": 1000 * float(cal.lts[i]),
               "peak_norm_fiber_length": float(cal.peak_fiber_length[i])}
              for i, (n, g) in enumerate(zip(cal.muscle_names, cal.group, strict=True))]
    notes = [
        f"targets: {targets.source}",
        "protocol: dissertation ch3 (hip 60 deg, agonists 1.0, antagonists 0.05, gastrocnemii "
        "0.05 ext / 0.30 flex), prescribed knee on the passive-flexion path, no gravity",
        f"bounds: F0 x {list(bf)}, l_ts x {list(bl)}, peak normalised fibre length >= 0.7, every fibre <= 1.6",
        "dissertation (calibrated Abaqus models S1/S2): RMS 16.6/19.4 N m extension, 16.0/17.9 N m "
        "flexion against their 12 subjects' mean (peaks 189.5 N m at 75 deg ext, 94.2 N m at 15 deg flex)",
        "calibrate_wall_s includes the passive-flexion path solve (cached per process)",
    ]
    return CheckResult(metrics, {"ext_rms_nm": ("<=", RMS_MAX), "flex_rms_nm": ("<=", RMS_MAX)},
                       notes, {"torque": rows, "parameters": params})
