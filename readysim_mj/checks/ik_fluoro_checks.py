"""`validate ik-fluoro`: knee kinematics from marker IK with each knee mode vs fluoroscopy.

Knee Grand Challenge subject DM: gait trials og3 to og6 (markers 120 Hz), each cut to its
first right gait cycle (right heel strike to right heel strike, vertical force on calcn_r
> 20 N from the plates), IK with every knee mode, time-normalised to 101 points and
compared with the implant's 6-DOF fluoroscopic kinematics over one gait cycle
(``fluoroscopy/Fluoroscopic Gait Data.sto``; columns mapped to DM.osim's knee_r coordinates
by :data:`readysim_mj.ik.accuracy.FLUOROSCOPY_DM_COLUMNS`). Metric: the RMSE normalised by
the fluoroscopic excursion per DOF (dissertation Table 5.1).
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.checks.registry import CheckContext, CheckResult, register
from readysim_mj.errors import DataMissingError

MODEL_DIR = "grand_challenge_DM"
TRIALS = ("og3", "og4", "og5", "og6")
FLUORO = "fluoroscopy/Fluoroscopic Gait Data.sto"
SETTLED_DEG = tuple(float(a) for a in np.arange(-5.0, 101.0, 5.0))


def _package(ctx: CheckContext, model: str):
    """--option package=DIR as it is, else ``model`` converted into work_dir (default
    /tmp/readysim_ik_fluoro), reconverted when what made it changed (checks.packages)."""
    from readysim_mj.checks.packages import check_package
    from readysim_mj.mjcf.package import load_package

    data = ctx.require_data()
    given = ctx.options.get("package")
    if given:
        return load_package(given)
    src = data / MODEL_DIR / f"{model}.osim"
    if not src.is_file():
        raise DataMissingError(f"the ik-fluoro check needs {src}")
    out = Path(ctx.options.get("work_dir", "/tmp/readysim_ik_fluoro")) / model
    return check_package(ctx, src, out)


def _trials(ctx: CheckContext, model: str):
    from readysim_mj.ik.accuracy import GaitTrial

    root = ctx.require_data() / MODEL_DIR / "motion_analysis"
    names = TRIALS[:1] if ctx.quick else TRIALS
    out = []
    for n in names:
        base = f"{model}_ngait_{n}"
        tr = GaitTrial(n, root / f"{base}_new.trc", root / f"{base}_grf.sto", root / f"{base}_external_loads.xml")
        for p in (tr.trc, tr.grf, tr.external_loads):
            if not p.is_file():
                raise DataMissingError(f"the ik-fluoro check needs {p}")
        out.append(tr)
    return out


@register("validate", "ik-fluoro", "knee kinematics of every IK knee mode vs DM's fluoroscopy over gait (Table 5.1)")
def validate_ik_fluoro(ctx: CheckContext) -> CheckResult:
    from readysim_mj.ik.accuracy import (
        DEFAULT_MODES,
        format_table,
        gait_trial_accuracy,
        read_knee_reference,
    )
    from readysim_mj.ik.knee_modes import settled_table

    model = str(ctx.options.get("model", "DM"))
    fluoro = ctx.require_data() / MODEL_DIR / FLUORO
    if not fluoro.is_file():
        raise DataMissingError(f"the ik-fluoro check needs {fluoro}")
    t_start = time.perf_counter()
    pkg = _package(ctx, model)
    trials = _trials(ctx, model)
    ref = read_knee_reference(fluoro, label="fluoroscopy")
    t = time.perf_counter()
    settled = settled_table(pkg, SETTLED_DEG[::2] if ctx.quick else SETTLED_DEG)
    settle_s = time.perf_counter() - t
    workers = int(ctx.options.get("workers", 1))
    results = [gait_trial_accuracy(pkg, tr, ref, DEFAULT_MODES, settled=settled, workers=workers) for tr in trials]
    labels = results[0].report.labels
    dofs = results[0].report.dofs
    metrics: dict[str, Any] = {"trials": len(results), "modes": len(labels)}
    rows = []
    for r in results:
        rep = r.report
        metrics[f"{r.name}_cycle_s"] = r.cycle[1] - r.cycle[0]
        for i, lb in enumerate(labels):
            metrics[f"{r.name}_{lb}_marker_rms_mm"] = r.marker_rms[lb] * 1000.0
            for j, d in enumerate(dofs):
                metrics[f"{r.name}_{lb}_{d}_nrmse"] = float(rep.nrmse[i, j])
                metrics[f"{r.name}_{lb}_{d}_nrmse_centred"] = float(rep.nrmse_centred[i, j])
                rows.append({
                    "trial": r.name, "mode": lb, "dof": d,
                    "unit": "deg" if d in ("FE", "VV", "IE") else "mm",
                    "rmse": float(rep.rmse[i, j] * (np.degrees(1.0) if d in ("FE", "VV", "IE") else 1000.0)),
                    "bias": float(rep.bias[i, j] * (np.degrees(1.0) if d in ("FE", "VV", "IE") else 1000.0)),
                    "nrmse": float(rep.nrmse[i, j]),
                    "nrmse_centred": float(rep.nrmse_centred[i, j]),
                })
    nr = np.array([r.report.nrmse for r in results])  # (trials, modes, dofs)
    nc = np.array([r.report.nrmse_centred for r in results])
    for i, lb in enumerate(labels):
        for j, d in enumerate(dofs):
            metrics[f"mean_{lb}_{d}_nrmse"] = float(nr[:, i, j].mean())
            metrics[f"mean_{lb}_{d}_nrmse_centred"] = float(nc[:, i, j].mean())
    fe = dofs.index("FE")
    metrics["flexion_nrmse_max"] = float(nr[:, :, fe].max())
    metrics["flexion_nrmse_centred_max"] = float(nc[:, :, fe].max())
    metrics["marker_rms_mm_max"] = max(v * 1000.0 for r in results for v in r.marker_rms.values())
    metrics["ik_converged_fraction_min"] = min(v for r in results for v in r.converged.values())
    metrics["settled_converged_fraction"] = float(np.mean(settled.converged))
    metrics["settle_table_s"] = settle_s
    metrics["wall_s"] = time.perf_counter() - t_start
    by_trial = {r.name: r.report for r in results}
    table_n = "\n".join(
        format_table(by_trial, "nrmse", f"normalised RMSE (RMSE / fluoroscopic excursion), {part}", d)
        for part, d in (("rotations", ("FE", "VV", "IE")), ("translations", ("AP", "SI", "ML")))
    )
    table_c = "\n".join(
        format_table(by_trial, "nrmse_centred", f"the same, each mode's mean error removed, {part}", d)
        for part, d in (("rotations", ("FE", "VV", "IE")), ("translations", ("AP", "SI", "ML")))
    )
    print(table_n)
    print(table_c)
    # mean error vs flexion (1-deg bins of the fluoroscopic flexion, pooled over trials)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        curves = np.nanmean(np.array([r.report.mean_error for r in results]), axis=0)  # (modes, bins, dofs)
    bins = results[0].report.flexion_bins_deg
    curve_rows = []
    for k, b in enumerate(bins):
        if not np.isfinite(curves[:, k, :]).any():
            continue
        row: dict[str, Any] = {"flexion_deg": float(b)}
        for i, lb in enumerate(labels):
            for j, d in enumerate(dofs):
                s = np.degrees(1.0) if d in ("FE", "VV", "IE") else 1000.0
                row[f"{lb}_{d}"] = float(curves[i, k, j] * s)
        curve_rows.append(row)
    thresholds = {"flexion_nrmse_max": ("<", 0.5), "trials": ("==", float(len(trials)))}
    notes = [
        "fluoroscopy columns mapped to DM.osim knee_r: FE = -knee_rot_r, VV = knee_flex_r, IE = knee_add_r "
        "(the file's rotation names are about x, y, z), AP/SI/ML = knee_ant_r/knee_sup_r/knee_lat_r",
        "translations are from different origins (implant vs model knee frame): see nrmse_centred for shapes",
        "markers: pelvis and lower limb only; static-only (all-zero) markers weight 0",
        "splines anchored at the model's default secondary pose: g(flex) = default + s(flex) - s(0)",
        f"settled: passive equilibrium (gravity) at {len(settled.flexion)} flexions, "
        f"{int(np.sum(settled.converged))} converged to tolerance (the rest: the solver's last iterate)",
        "modes: free (6 DOF from markers), rotW/rotH (3 rotations; translations Walker 1988 / HSSR Table 5.2), "
        "splW/splH (flexion only; secondaries Walker 1988 / HSSR), settled, model (as converted)",
        table_n,
        table_c,
    ]
    return CheckResult(metrics=metrics, thresholds=thresholds, notes=notes,
                       tables={"knee accuracy": rows, "mean error vs flexion (deg, mm)": curve_rows})
