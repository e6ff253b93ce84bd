"""`validate so-etibia`: predicted tibiofemoral contact force vs the eTibia measurement (DM).

Knee Grand Challenge subject DM, overground gait og3..og6, each over its right gait cycle (right
heel strike to right heel strike from the plates, 20 N threshold), time-normalised to 101 points
(:mod:`readysim_mj.so.etibia`). Modes:

- ``rigid``: marker IK with knee flexion and adduction from the markers and the other secondary
  coordinates functions of flexion (passive equilibrium, smoothed), ID, rigid SO (stress cost,
  p = 2), contact force as the knee's joint reaction split medial/lateral by moment balance
  about the femoral condyles' contact points (:mod:`readysim_mj.so.reaction`);
- ``deformable``: the SO's own contact force with the secondary coordinates in equilibrium
  (``SOSettings(mode="deformable")``, activations >= ``DEFORMABLE_MIN_ACTIVATION``: the dome
  patella), on ``deformable_frames`` frames a trial spread evenly over the cycle (option; 6,
  quick 3) or, with the option ``deformable_step=K``, over the whole cycle at every K-th marker
  frame (``DEFORMABLE_STEP`` = 6: 20 Hz of the 120 Hz markers, the dissertation's 5-20 Hz;
  seen on a 2-worker pool, from snapshots of the running check: og3's cycle done in under
  25 min, og4's still running after 38 min with frames on their CPU budgets, so it is not the
  default yet), interpolated to the 101 points; the lateral collateral complex's slack lengths
  scaled by ``lateral_slack_factor`` (below); option ``trial_workers=N``: N trials at a time
  in a process pool (each trial's SO serial, its frames one warm chain: the results of a
  serial run); otherwise ``executor``, ``workers``, ``chunk`` as for the SO; it is the mode
  judged when at least ``MIN_CONVERGED`` of its frames converged, else it is reported and the
  rigid mode judged;
- ``deformable_untensioned`` (reported, option ``untensioned``, on by default): the deformable
  SO on the model's own lateral soft tissues (slack factor 1), the "before" of the effect;
- ``rigid_no_ligaments`` (reported): the rigid reaction with the ligaments left out of its
  balance. The rigid reaction's lateral load is the ligaments': the markers put the knee 4-5 deg
  further in adduction than the implant seats under load (og3 stance: knee_add +0.05-0.07 rad
  against -0.02 rad settled), which strains the LCL and popliteofibular ligament to 230-430 N together;
  with them out the lateral compartment carries almost nothing, as in the deformable knee.

Calibrated parameters, each chosen on og3 and og4 only (least total + medial RMSE pooled over
them); og5 and og6 are held out and judged:
- a strength factor on the knee-crossing muscles (grid ``STRENGTH_FACTORS``, rigid mode);
- ``lateral_slack_factor``: the slack lengths of the lateral collateral complex (LCL1-10,
  PFL1-10; :data:`readysim_mj.so.etibia.LATERAL_TISSUES`) times a factor (grid
  ``LATERAL_SLACK_FACTORS``, deformable mode; option ``lateral_slack=F`` fixes it, 1 the
  model's own). Why (measured on og3, the deformable SO at 35 and 45 % of the cycle): with the
  model's own slack lengths the lateral condyle lifts off in stance (0.09 / 0.19 BW against
  1.35 / 1.18 measured), the LCL carrying 63-75 N; tightened to 0.85 the knee seats on both
  condyles (lateral 1.20 / 1.16 BW, total 2.30 / 2.39 against 2.51 / 2.19 measured), LCL and
  popliteofibular ligament at 390 and 300 N. Those tensions are above what an LCL alone carries
  in vivo: the factor stands for the lateral restraint (ligaments balanced at the implant's
  surgery, and the lateral muscles, biceps femoris, tensor fasciae latae through the iliotibial
  band, lateral gastrocnemius, that a minimum-effort SO does not co-activate) lumped into the
  collateral complex. The iliotibial band, which spans the hip too, is left out: tightened
  with them it loaded the knee at heel strike and in swing (og3: 1.7 BW at heel strike
  against 0.9 measured). Over the whole cycles of og3-og4 (6 frames a trial) 0.85 gave total /
  medial / lateral RMSE 0.665 / 0.274 / 0.597 BW against 0.544 / 0.335 / 0.678 at 1, so the
  calibration keeps the model's own (the table "curves every 5 % (deformable, og3-og4, lateral
  slack F)" shows where each factor's force goes).
The measured force never enters a prediction. Baseline: a straight line in the right foot's
vertical GRF fitted by least squares to the measured force itself (all trials run). Quick:
trial og5 only, markers down-sampled by 4, no calibration (factors 1).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from readysim_mj.checks.registry import CheckContext, CheckResult, register
from readysim_mj.errors import ReadySimError

CALIBRATION = ("og3", "og4")
HELD_OUT = ("og5", "og6")
QUICK_TRIALS = ("og5",)
PARTS = ("total", "medial", "lateral")
MIN_CONVERGED = 0.5  # the deformable mode is judged when at least this share of frames converged
DEFORMABLE_STEP = 6  # marker frames per deformable SO frame: 20 Hz of the 120 Hz markers
ANCHORS = [
    "anchor: Thelen et al. 2014 (J Biomech Eng 136:021033, concurrent musculoskeletal and knee "
    "contact on the Grand Challenge data): RMSE 0.26 / 0.42 / 0.51 BW medial / lateral / total",
    "anchor: Grand Challenge winners (Fregly et al. 2012, J Orthop Res 30:503; Kinney et al. "
    "2013): mean RMS error 229-312 N medial, 238-326 N lateral; best R^2 0.91 medial, 0.70 lateral",
    "anchor (issue 7): the GRF-line baseline reaches about 0.34 BW total and 0.22 BW medial RMSE",
]


def _metrics(trials: list[Any], suffix: str) -> dict[str, float]:
    """total/medial/lateral RMSE and R^2 (BW, pooled over trials' 101 points) and peak errors."""
    from readysim_mj.so.etibia import force_metrics, peak_values

    out: dict[str, float] = {}
    for part in PARTS:
        p = np.concatenate([t.predicted_bw[part] for t in trials])
        m = np.concatenate([t.measured_bw[part] for t in trials])
        fm = force_metrics(p, m)
        out[f"{part}_rmse_bw{suffix}"] = fm["rmse"]
        out[f"{part}_r2{suffix}"] = fm["r2"]
        out[f"{part}_bias_bw{suffix}"] = fm["bias"]
    e1, e2 = [], []
    for t in trials:
        pp = peak_values(t.predicted_bw["total"], t.pct)
        mp = peak_values(t.measured_bw["total"], t.pct)
        e1.append(pp[0] - mp[0])
        e2.append(pp[1] - mp[1])
    out[f"first_peak_err_bw{suffix}"] = float(np.mean(np.abs(e1)))
    out[f"second_peak_err_bw{suffix}"] = float(np.mean(np.abs(e2)))
    out[f"first_peak_bias_bw{suffix}"] = float(np.mean(e1))
    out[f"second_peak_bias_bw{suffix}"] = float(np.mean(e2))
    return out


def _mode_metrics(trials: list[Any]) -> dict[str, float]:
    out = _metrics(trials, "")
    held = [t for t in trials if t.name in HELD_OUT]
    if held:
        out.update(_metrics(held, "_og56"))
    return out


def _trial_rows(trials: list[Any], mode: str) -> list[dict[str, Any]]:
    from readysim_mj.so.etibia import force_metrics, peak_values

    rows = []
    for t in trials:
        row: dict[str, Any] = {"mode": mode, "trial": t.name, "frames": t.frames,
                               "cycle_s": t.cycle[1] - t.cycle[0],
                               "converged": t.converged_fraction, "cpu_s": t.seconds}
        if "lift_off_fraction" in t.extra:
            row["lift_off_fraction"] = t.extra["lift_off_fraction"]
        for part in PARTS:
            fm = force_metrics(t.predicted_bw[part], t.measured_bw[part])
            row[f"{part}_rmse_bw"] = fm["rmse"]
            row[f"{part}_r2"] = fm["r2"]
        pp, mp = peak_values(t.predicted_bw["total"], t.pct), peak_values(t.measured_bw["total"], t.pct)
        row.update(pred_peak1_bw=pp[0], meas_peak1_bw=mp[0], pred_peak2_bw=pp[1], meas_peak2_bw=mp[1])
        rows.append(row)
    return rows


def _curve_rows(trials: list[Any], mode: str) -> list[dict[str, Any]]:
    rows = []
    for t in trials:
        for k in range(0, 101, 5):
            row: dict[str, Any] = {"mode": mode, "trial": t.name, "pct": float(t.pct[k])}
            for part in PARTS:
                row[f"pred_{part}_bw"] = float(t.predicted_bw[part][k])
                row[f"meas_{part}_bw"] = float(t.measured_bw[part][k])
            row["grf_vertical_bw"] = float(t.grf_vertical[k] / t.body_weight_n)
            rows.append(row)
    return rows


def _baseline(trials: list[Any], suffix: str = "") -> dict[str, float]:
    from readysim_mj.so.etibia import grf_line_baseline

    out = {}
    g = np.concatenate([t.grf_vertical / t.body_weight_n for t in trials])
    for part in PARTS:
        m = np.concatenate([t.measured_bw[part] for t in trials])
        a, b, rmse = grf_line_baseline(g, m)
        out[f"baseline_grf_fit_{part}_rmse_bw{suffix}"] = rmse
        out[f"baseline_grf_fit_{part}_coef{suffix}"] = [a, b]
    return out


@register("validate", "so-etibia", "DM's predicted TF contact force vs the eTibia implant over gait "
          "(og3-og6; calibrated on og3-og4, judged on og5-og6)")
def validate_so_etibia(ctx: CheckContext) -> CheckResult:
    """Predicted tibiofemoral contact force (rigid reaction; deformable when available) vs eTibia."""
    from readysim_mj.so import SOSettings
    from readysim_mj.so.etibia import (
        DEFORMABLE_MIN_ACTIVATION,
        LATERAL_SLACK_FACTORS,
        SO_COST,
        STRENGTH_FACTORS,
        TRIALS,
        calibrate_knee_strength,
        choose_lateral_slack,
        deformable_available,
        deformable_trials,
        predict,
        setup,
        trial_inputs,
    )

    model = str(ctx.options.get("model", "DM"))
    if model != "DM":
        raise ReadySimError(f"so-etibia runs on the instrumented-implant subject DM, found --model {model}")
    o = ctx.options
    lat_opt = str(o.get("lateral_slack", "1" if ctx.quick else "calibrate"))
    if lat_opt != "calibrate":
        try:
            lat_fixed = float(lat_opt)
        except ValueError:
            raise ReadySimError(f"--option lateral_slack={lat_opt!r}: expected a positive number "
                                "(the lateral soft tissues' slack factor) or 'calibrate'") from None
        if not (lat_fixed > 0 and np.isfinite(lat_fixed)):
            raise ReadySimError(f"--option lateral_slack={lat_opt!r}: expected a positive number")
    untensioned = str(o.get("untensioned", "0" if ctx.quick else "1")) not in ("0", "false", "no")
    try:
        trial_workers = int(o.get("trial_workers", 1))
    except ValueError:
        trial_workers = 0
    if trial_workers < 1:
        raise ReadySimError(f"--option trial_workers={o.get('trial_workers')!r}: expected a whole "
                            "number >= 1")
    names = QUICK_TRIALS if ctx.quick else TRIALS
    if lat_opt == "calibrate" and not set(CALIBRATION) <= set(names):
        raise ReadySimError(f"--option lateral_slack=calibrate needs the calibration trials "
                            f"{', '.join(CALIBRATION)} (not run in quick mode): give a factor instead")
    data = ctx.require_data()
    t_start, c_start = time.perf_counter(), time.process_time()
    su = setup(data, cache_dir=ctx.cache_dir, package=ctx.options.get("package"))
    notes: list[str] = []
    tables: dict[str, list[dict[str, Any]]] = {}
    metrics: dict[str, Any] = {"trials": len(names), "body_weight_n": None}

    # ---------------------------------------------------------------- rigid
    t0 = time.perf_counter()
    inputs = {n: trial_inputs(su, n, "rigid", quick=ctx.quick) for n in names}
    if ctx.quick:
        factor, calib = 1.0, []
    else:
        factor, calib = calibrate_knee_strength(su, [inputs[n] for n in CALIBRATION], STRENGTH_FACTORS)
    rigid = [predict(su, inputs[n], knee_strength=factor) for n in names]
    rigid_s = time.perf_counter() - t0
    metrics["body_weight_n"] = rigid[0].body_weight_n
    metrics["knee_strength_factor"] = factor
    tables["calibration (og3-og4 only)"] = calib
    by_mode = {"rigid": rigid}
    times = {"rigid": rigid_s}
    # diagnostic: the same reaction with the ligaments left out of the balance (slack): how much
    # of the rigid knee's load, and of its lateral share, the ligaments strained by the markers'
    # knee adduction carry
    t0 = time.perf_counter()
    by_mode["rigid_no_ligaments"] = [predict(su, inputs[n], knee_strength=factor, ligaments=False)
                                     for n in names]
    times["rigid_no_ligaments"] = time.perf_counter() - t0

    # ---------------------------------------------------------------- deformable
    modes_run = ["rigid", "rigid_no_ligaments"]
    if deformable_available():
        t0 = time.perf_counter()
        nfr = None if "deformable_step" in o else int(o.get("deformable_frames", 3 if ctx.quick else 6))
        dstep = int(o.get("deformable_step", DEFORMABLE_STEP))
        dset = SOSettings(**SO_COST, min_activation=DEFORMABLE_MIN_ACTIVATION,
                          executor=str(o.get("executor", "serial")),
                          workers=int(o["workers"]) if "workers" in o else None,
                          chunk=int(o["chunk"]) if "chunk" in o else None)
        held = [n for n in names if n not in CALIBRATION]

        def run(jobs: list[tuple[float, str]]) -> dict[tuple[float, str], Any]:
            got = deformable_trials(su, jobs, data_dir=data, cache_dir=ctx.cache_dir, quick=ctx.quick,
                                    frames=nfr, step=1 if nfr is not None else dstep,
                                    knee_strength=factor, so_settings=dset, workers=trial_workers)
            return dict(zip(jobs, got, strict=True))

        try:
            done: dict[tuple[float, str], Any] = {}
            if lat_opt == "calibrate":
                # the calibration trials over the grid, and the model's own knee on the held-out ones
                first = [(float(f), n) for f in LATERAL_SLACK_FACTORS for n in names if n in CALIBRATION]
                if untensioned:
                    first += [(1.0, n) for n in held]
                done.update(run(first))
                lat, lat_rows = choose_lateral_slack(
                    {float(f): [done[(float(f), n)] for n in CALIBRATION] for f in LATERAL_SLACK_FACTORS})
                tables["lateral slack calibration (og3-og4 only, deformable)"] = lat_rows
                for f in LATERAL_SLACK_FACTORS:
                    tables[f"curves every 5 % (deformable, og3-og4, lateral slack {float(f):g})"] = \
                        _curve_rows([done[(float(f), n)] for n in CALIBRATION], "deformable")
            else:
                lat = lat_fixed
            rest = [(lat, n) for n in names if (lat, n) not in done]
            if untensioned and lat != 1.0:
                rest += [(1.0, n) for n in names if (1.0, n) not in done and (1.0, n) not in rest]
            done.update(run(rest))
            dtr = [done[(lat, n)] for n in names]
            by_mode["deformable"] = dtr
            metrics["lateral_slack_factor"] = lat
            modes_run.append("deformable")
            times["deformable"] = time.perf_counter() - t0
            if lat != 1.0 and untensioned:
                by_mode["deformable_untensioned"] = [done[(1.0, n)] for n in names]
                modes_run.append("deformable_untensioned")
                notes.append("deformable_untensioned: the same deformable SO on the model's own lateral "
                             "soft tissues (slack factor 1), reported, not judged (option untensioned=0 "
                             "leaves it out; its wall time is inside wall_s_deformable)")
            metrics["deformable_frames_total"] = int(sum(t.frames for t in dtr))
            how = (f"{nfr} frames a trial (evenly over the cycle; option deformable_frames)" if nfr is not None
                   else f"the whole cycle at every {dstep}th marker frame (option deformable_step)")
            notes.append(f"deformable: {how}, interpolated to 101 points; activations >= "
                         f"{DEFORMABLE_MIN_ACTIVATION:g}; knee-muscle strength factor {factor:g} from "
                         f"the rigid calibration; {trial_workers} trial(s) at a time (option "
                         f"trial_workers; then each trial's SO serial), else executor {dset.executor}")
            notes.append(
                f"deformable: the lateral collateral complex's (LCL, popliteofibular ligament) slack "
                f"lengths x {lat:g} ("
                + ("chosen on og3-og4 only, grid " + str(list(LATERAL_SLACK_FACTORS)) + ", least total + "
                   "medial RMSE of the deformable SO" if lat_opt == "calibrate" else "option lateral_slack")
                + "); 1: the model's own")
        except (ReadySimError, ValueError, RuntimeError, np.linalg.LinAlgError) as e:
            notes.append(f"deformable mode offered but did not run: {type(e).__name__}: {str(e)[:300]}")
    else:
        notes.append("deformable mode not available (SOSettings has no mode='deformable'): only the "
                     "rigid reaction ran and is judged")
    judged = "rigid"
    if "deformable" in by_mode:
        conv = float(np.mean([t.converged_fraction for t in by_mode["deformable"]]))
        if conv >= MIN_CONVERGED:
            judged = "deformable"
        else:
            notes.append(f"deformable ran but only {conv:.0%} of its frames converged (< "
                         f"{MIN_CONVERGED:.0%}): reported, not judged; the rigid reaction is judged")
    metrics["modes_run"] = ",".join(modes_run)
    metrics["judged_mode"] = judged

    for mode, trs in by_mode.items():
        mm = _mode_metrics(trs)
        for k, v in mm.items():
            metrics[f"{k}_{mode}"] = v
        metrics[f"converged_fraction_{mode}"] = float(np.mean([t.converged_fraction for t in trs]))
        if mode in times:
            metrics[f"wall_s_{mode}"] = times[mode]
        tables[f"per trial ({mode})"] = _trial_rows(trs, mode)
        tables[f"curves every 5 % ({mode})"] = _curve_rows(trs, mode)
    for k, v in _mode_metrics(by_mode[judged]).items():
        metrics[k] = v
    metrics.update(_baseline(rigid))
    held = [t for t in rigid if t.name in HELD_OUT]
    if held:
        metrics.update(_baseline(held, "_og56"))
    metrics["wall_s"] = time.perf_counter() - t_start
    metrics["cpu_s"] = time.process_time() - c_start

    thresholds = {}
    if "total_rmse_bw_og56" in metrics:
        thresholds["total_rmse_bw_og56"] = ("<", float(metrics["baseline_grf_fit_total_rmse_bw"]))
        thresholds["medial_rmse_bw_og56"] = ("<", float(metrics["baseline_grf_fit_medial_rmse_bw"]))
    notes += [
        f"trials {', '.join(names)}; calibration (knee-muscle strength factor, grid "
        f"{list(STRENGTH_FACTORS)}) on {', '.join(CALIBRATION)} only"
        + (" (skipped in quick mode: factor 1)" if ctx.quick else f": chose {factor:g}"),
        f"judged mode: {judged}; metrics without a suffix are the judged mode's, _rigid/_deformable "
        "each mode's; _og56 over the held-out trials og5, og6",
        "RMSE and R^2 pooled over the trials' 101 points, in body weights (model mass x g); peak "
        "errors: mean |predicted - measured| of the total force's maxima over 0-35 % and 35-65 %",
        "baseline: F = a + b GRF_y(right foot), least squares to the measured force itself over all "
        "trials run (its _og56 variant over og5-og6 only); it is fitted, so it sees the answer",
        "rigid: IK with knee flexion and adduction from the markers, the other 10 secondary "
        "coordinates quadratic functions of flexion (passive equilibrium under gravity), 6 Hz filter, SO (stress, p = 2), joint reaction along the tibial "
        "axis = ID load across the knee - muscles crossing it - patellar tendon (carrying the "
        "quadriceps' extension moment); medial/lateral by moment balance about the femoral "
        "condyles' most distal points (Winby 2009), compressive only (a condyle the balance "
        "puts in tension lifts off: lift_off_fraction of the frames per trial)",
        "rigid_no_ligaments (reported, never judged): the same reaction with the ligaments left out "
        "of the balance; its difference from rigid is what the ligaments carry at the markers' knee "
        "adduction (which strains the lateral soft tissues of this model)",
        *ANCHORS,
    ]
    return CheckResult(metrics=metrics, thresholds=thresholds, notes=notes, tables=tables)
