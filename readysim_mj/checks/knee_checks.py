"""Checks of the knee's quasi-static equilibrium: dynamic MRI, laxity, solver speed."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from readysim_mj.checks.registry import CheckContext, CheckResult, register


def _package(ctx: CheckContext, model: str = "lenhart2015"):
    """--option package=DIR as it is, else ``model`` converted into work_dir (default
    /tmp/readysim_knee_checks), reconverted when what made it changed (checks.packages)."""
    from readysim_mj.checks.packages import check_package
    from readysim_mj.mjcf.package import load_package

    data = ctx.require_data()
    given = ctx.options.get("package")
    if given:
        return load_package(given)
    out = Path(ctx.options.get("work_dir", "/tmp/readysim_knee_checks")) / model
    return check_package(ctx, data / model / f"{model}.osim", out)


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    d = a - b
    d = d[np.isfinite(d)]
    return float(np.sqrt(np.mean(d * d))) if d.size else float("nan")


def _is_rotation(name: str) -> bool:
    return name.split("_")[1] not in ("tx", "ty", "tz")


def load_effect(passive, inertia, dofs: list[int], bin_deg: float = 5.0):
    """Inertia minus passive at matched flexion: per DOF j, the differences of the bin means
    (``bin_deg`` flexion bins present in both conditions), predicted and measured, in deg / mm:
    {name: (pred_diffs, meas_diffs)}."""
    out = {}
    lo = np.floor(min(np.nanmin(passive.flexion_deg), np.nanmin(inertia.flexion_deg)) / bin_deg) * bin_deg
    hi = max(np.nanmax(passive.flexion_deg), np.nanmax(inertia.flexion_deg))
    bins = np.arange(lo, hi + bin_deg, bin_deg)
    for j in dofs:
        name = passive.names[j]
        sc = 180 / np.pi if _is_rotation(name) else 1000.0
        dp, dm = [], []
        for b0 in bins:
            sp = (passive.flexion_deg >= b0) & (passive.flexion_deg < b0 + bin_deg)
            si = (inertia.flexion_deg >= b0) & (inertia.flexion_deg < b0 + bin_deg)
            if sp.any() and si.any():
                pp, pi_ = passive.predicted[sp, j], inertia.predicted[si, j]
                if np.isfinite(pp).any() and np.isfinite(pi_).any():
                    dp.append(sc * (np.nanmean(pi_) - np.nanmean(pp)))
                    dm.append(sc * (np.nanmean(inertia.measured[si, j]) - np.nanmean(passive.measured[sp, j])))
        out[name] = (np.asarray(dp), np.asarray(dm))
    return out


@register("validate", "knee-dmri")
def knee_dmri(ctx: CheckContext) -> CheckResult:
    """Predicted vs dynamic-MRI TF and PF kinematics (lenhart2015, passive and inertia)."""
    from readysim_mj.knee.experiments import dmri_gaps, dynamic_mri

    pkg = _package(ctx, ctx.options.get("model", "lenhart2015"))
    data = ctx.require_data()
    frames = range(0, 60, 6) if ctx.quick else None  # the files hold 60 frames (header: nRows=48)
    c0 = time.process_time()
    res = {c: dynamic_mri(pkg, data, c, frames=frames) for c in ("passive", "inertia")}
    metrics: dict = {"cpu_s": time.process_time() - c0}
    table = []
    worst = {"tf_rot": [], "tf_trans": [], "pf_rot": [], "pf_trans": []}
    for c, r in res.items():
        for j, n in enumerate(r.names):
            if n == "knee_flex_r":
                continue  # prescribed: the measured flexion
            rot = _is_rotation(n)
            k = 180 / np.pi if rot else 1000.0
            p, m = r.predicted[:, j] * k, r.measured[:, j] * k
            rm = _rmse(p, m)
            off = float(np.nanmean(p - m))
            rm0 = _rmse(p - off, m)
            sd = float(np.nanstd(m))
            u = "deg" if rot else "mm"
            metrics[f"{c}_{n}_rmse_{u}"] = rm
            metrics[f"{c}_{n}_rmse_over_sd"] = rm / sd if sd > 0 else float("nan")
            metrics[f"{c}_{n}_measured_sd_{u}"] = sd
            metrics[f"{c}_{n}_mean_offset_{u}"] = off
            metrics[f"{c}_{n}_rmse_offset_removed_{u}"] = rm0
            table.append({"condition": c, "dof": n, "unit": u, "rmse": rm, "rmse_over_sd": rm / sd if sd > 0 else None,
                          "mean_offset": off, "rmse_offset_removed": rm0, "measured_sd": sd,
                          "measured_mean": float(np.nanmean(m)), "predicted_mean": float(np.nanmean(p))})
            worst[("tf" if n.startswith("knee_") else "pf") + ("_rot" if rot else "_trans")].append(rm)
        metrics[f"{c}_converged_frames"] = int(r.converged.sum())
        metrics[f"{c}_solved_frames"] = int(np.isfinite(r.predicted[:, 1]).sum())
        metrics[f"{c}_frames"] = len(r.converged)
        metrics[f"{c}_quad_force_min_N"] = float(np.nanmin(r.quad_force))
        metrics[f"{c}_quad_force_max_N"] = float(np.nanmax(r.quad_force))
        metrics[f"{c}_knee_torque_left_max_Nm"] = float(np.nanmax(np.abs(r.knee_torque)))
        metrics[f"{c}_pf_force_min_N"] = float(np.nanmin(r.pf_force))
        metrics[f"{c}_cpu_per_frame_s"] = float(np.nanmean(r.solve_cpu_s))
        metrics[f"{c}_kinematics_selfcheck_err"] = float(np.nanmax(r.coordinate_err))
        metrics[f"{c}_measured_orthonormality_err"] = r.frame_check["orthonormality_err"]
        gaps = dmri_gaps(pkg, r)
        for what, g in gaps.items():
            for k, joint in enumerate(("pf", "tf")):
                metrics[f"{c}_{what}_{joint}_cartilage_gap_median_mm"] = float(np.nanmedian(g[:, k]) * 1000)
                metrics[f"{c}_{what}_{joint}_cartilage_gap_max_mm"] = float(np.nanmax(g[:, k]) * 1000)
    metrics["tf_rot_rmse_deg_max"] = float(np.nanmax(worst["tf_rot"]))
    metrics["tf_trans_rmse_mm_max"] = float(np.nanmax(worst["tf_trans"]))
    metrics["pf_rot_rmse_deg_max"] = float(np.nanmax(worst["pf_rot"]))
    metrics["pf_trans_rmse_mm_max"] = float(np.nanmax(worst["pf_trans"]))
    metrics["pf_separation_frames"] = int(sum(int(np.sum(~(r.pf_force > 0))) for r in res.values()))
    P, Inr = res["passive"], res["inertia"]
    tf_dofs = [i for i, n in enumerate(P.names) if n.startswith("knee_") and n != "knee_flex_r"]
    eff = load_effect(P, Inr, tf_dofs)
    agree, pm, mm = 0, [], []
    for n, (dp, dm) in eff.items():
        u = "deg" if _is_rotation(n) else "mm"
        if dp.size:
            metrics[f"load_effect_{n}_predicted_{u}"] = float(np.mean(dp))
            metrics[f"load_effect_{n}_measured_{u}"] = float(np.mean(dm))
            agree += int(np.sign(np.mean(dp)) == np.sign(np.mean(dm)))
            pm += list(dp)
            mm += list(dm)
    metrics["load_effect_sign_agreement"] = agree
    pm_a, mm_a = np.asarray(pm), np.asarray(mm)
    ok = np.isfinite(pm_a) & np.isfinite(mm_a)
    metrics["load_effect_corr"] = (float(np.corrcoef(pm_a[ok], mm_a[ok])[0, 1]) if ok.sum() > 2 else float("nan"))
    notes = [
        "both conditions: supine pose, gravity, knee flexion the measured one; a quadriceps total "
        "(recfem, vasint, vaslat, vasmed shared by max isometric force = PCSA x specific tension) "
        "balances the knee flexion torque (own weight; + the inertial load for 'inertia'), "
        "found by secant iterations over equilibrium solves; where the balance would need a pull "
        "below 0 N (the load extends the knee) the force is 0 and *_knee_torque_left_max_Nm says "
        "what the prescribed flexion still carries",
        "the inertia load's phase follows from the protocol's flexion-time relation, so F_x is a "
        "function of the measured flexion (clipped to the protocol's 5..45 deg)",
        "measured and predicted TF/PF kinematics both from body transforms through "
        "knee_coordinates (knee_r / pf_r convention: R = Rz(-flex) Rx Ry, translation in "
        "femur_distal_r); *_kinematics_selfcheck_err: vs the solver's own coordinates",
        "*_cartilage_gap_*: the model's femoral vs patellar / tibial cartilage meshes placed at the "
        "measured (MRI) and the predicted poses, min signed distance between triangle centres "
        "(negative: overlap); a measured PF gap > 0 means the MRI patella pose does not touch the "
        "model's trochlea, i.e. the MRI and model patella frames/geometry differ by that much",
        "RMSE are raw; *_rmse_offset_removed subtracts the mean difference per DOF, for reading only",
        "contact: " + ("calibrated to the elastic foundation (knee calibrate)"
                       if all(p.get("calibrated") for p in pkg.meta.get("contact", {}).get("pairs", []))
                       else "placeholder solref/solimp (the package is not calibrated)"),
        "converged: the secondary solve within 0.1 N / 0.01 N m and the knee torque balanced "
        "within 0.05 N m (or the force clipped at 0); unconverged frames are still scored",
    ]
    return CheckResult(
        metrics,
        {"tf_rot_rmse_deg_max": ("<=", 2.0), "tf_trans_rmse_mm_max": ("<=", 1.5),
         "load_effect_sign_agreement": (">=", 4), "load_effect_corr": (">=", 0.5),
         "pf_separation_frames": ("==", 0)},
        notes, {"dofs": table},
    )


@register("validate", "knee-laxity")
def knee_laxity(ctx: CheckContext) -> CheckResult:
    """Laxity envelopes (drawer +-100 N, VV +-10 N m, IE +-5 N m), intact and ACL removed."""
    from readysim_mj.knee.experiments import laxity

    pkg = _package(ctx, ctx.options.get("model", "lenhart2015"))
    angles = (30.0,) if ctx.quick else (0.0, 30.0, 60.0, 90.0)
    c0 = time.process_time()
    intact = laxity(pkg, angles)
    cut = laxity(pkg, angles, remove=ctx.options.get("remove", "ACL"))
    metrics = {
        "cpu_s": time.process_time() - c0,
        "anterior_laxity_30deg_mm": intact.value(30.0, "drawer", 100.0) * 1000,
        "anterior_laxity_30deg_acl_cut_mm": cut.value(30.0, "drawer", 100.0) * 1000,
    }
    metrics["acl_cut_increase_mm"] = metrics["anterior_laxity_30deg_acl_cut_mm"] - metrics["anterior_laxity_30deg_mm"]
    table = []
    i30 = cut.row(30.0, "drawer", 100.0)
    metrics["anterior_laxity_30deg_acl_cut_converged"] = int(cut.converged[i30])
    metrics["anterior_laxity_30deg_converged"] = int(intact.converged[intact.row(30.0, "drawer", 100.0)])
    notes = [f"quadriceps tone {intact.quad_tone:g} N keeps the patella seated",
             f"removed: {', '.join(cut.removed)}",
             "envelopes: displacement under +load minus under -load (drawer mm, varus-valgus and "
             "internal-external deg), relative to the unloaded state at each flexion"]
    for name, r in (("intact", intact), ("acl_cut", cut)):
        for i in range(len(r.test)):
            unit = "mm" if r.test[i] == "drawer" else "deg"
            val = r.displacement[i] * (1000 if unit == "mm" else 180 / np.pi)
            metrics[f"{name}_{r.test[i]}_{r.load[i]:+g}_{r.flexion_deg[i]:g}deg_{unit}"] = float(val)
            table.append({"model": name, "flexion_deg": float(r.flexion_deg[i]), "test": r.test[i],
                          "load": float(r.load[i]), "displacement": float(val), "unit": unit,
                          "converged": bool(r.converged[i]),
                          "reason": r.reasons[i] if r.reasons else "",
                          "residual_norm": float(r.residual_norm[i]) if r.residual_norm is not None else None})
            if not r.converged[i]:
                notes.append(f"{name} {r.test[i]} {r.load[i]:+g} at {r.flexion_deg[i]:g} deg not converged: "
                             f"{r.reasons[i] if r.reasons else '?'} (max |r|/tol "
                             f"{r.residual_norm[i] if r.residual_norm is not None else float('nan'):.3g})")
        for a in sorted(set(r.flexion_deg.tolist())):
            for test, unit, k in (("drawer", "mm", 1000.0), ("varus_valgus", "deg", 180 / np.pi),
                                  ("int_ext", "deg", 180 / np.pi)):
                metrics[f"{name}_{test}_envelope_{a:g}deg_{unit}"] = float(r.envelope(a, test) * k)
        metrics[f"{name}_converged"] = int(r.converged.sum())
        metrics[f"{name}_cases"] = len(r.converged)
    return CheckResult(
        metrics,
        {"anterior_laxity_30deg_mm": (">=", 1.0), "acl_cut_increase_mm": (">", 0.0),
         # a stalled solve's displacement is where the solver stopped, not the laxity
         "anterior_laxity_30deg_converged": ("==", 1), "anterior_laxity_30deg_acl_cut_converged": ("==", 1)},
        notes,
        {"laxity": table},
    )


@register("bench", "knee-equilibrium")
def knee_equilibrium_bench(ctx: CheckContext) -> CheckResult:
    """Solve time per frame of a passive-flexion sweep, vs settling by simulation."""
    from readysim_mj.knee.equilibrium import Loads, settle_by_simulation, solve_secondary
    from readysim_mj.knee.experiments import passive_flexion, quad_tone_forces

    pkg = _package(ctx, ctx.options.get("model", "lenhart2015"))
    angles = np.arange(0.0, 31.0, 5.0) if ctx.quick else np.arange(0.0, 121.0, 5.0)
    passive_flexion(pkg, angles[:2])  # warm-up: model copies, first probe
    t0, c0 = time.perf_counter(), time.process_time()
    sw = passive_flexion(pkg, angles)
    sweep_s, sweep_cpu = time.perf_counter() - t0, time.process_time() - c0
    ms = sw.solve_s[1:] * 1000
    # one frame warm-started from its neighbour (as in the sweep), then the same by simulation
    loads = Loads(muscle_forces=quad_tone_forces(pkg, sw.quad_tone))
    i30 = int(np.argmin(abs(angles - 30)))
    prev = None
    for a in angles[: i30]:
        prev = solve_secondary(pkg, {"knee_flex_r": np.radians(a)}, loads, init=prev)
    t1, c1 = time.perf_counter(), time.process_time()
    e = solve_secondary(pkg, {"knee_flex_r": np.radians(angles[i30])}, loads, init=prev)
    solve_t, solve_cpu = time.perf_counter() - t1, time.process_time() - c1
    # the simulation runs until it reaches the solver's tolerances (or the residual it reached)
    kinds = {c["name"]: c.get("motion_type") for c in pkg.meta["coordinates"]}
    rot = np.array([kinds[n] != "translational" for n in e.secondary_names])
    tol_f = max(e.tol_force, float(np.max(np.abs(e.residual[~rot]))))
    tol_t = max(e.tol_torque, float(np.max(np.abs(e.residual[rot]))))
    sim = settle_by_simulation(pkg, {"knee_flex_r": np.radians(angles[i30])}, loads, init=prev,
                               tol_force=tol_f, tol_torque=tol_t, timestep=2e-4,
                               max_time=0.5 if ctx.quick else 2.0)
    metrics = {
        "solve_median_ms": float(np.nanmedian(ms)),
        "solve_p95_ms": float(np.nanpercentile(ms, 95)),
        "solve_median_cpu_ms": float(np.nanmedian(sw.solve_cpu_s[1:] * 1000)),
        "sweep_s": sweep_s,
        "sweep_cpu_s": sweep_cpu,
        "sweep_cpu_per_frame_ms": 1000 * sweep_cpu / len(angles),
        "sweep_converged": int(sw.converged.sum()),
        "sweep_frames": len(sw.converged),
        "sweep_iterations_median": float(np.median(sw.iterations[sw.iterations >= 0])),
        "tol_force_N": e.tol_force,
        "tol_torque_Nm": e.tol_torque,
        "solve_30deg_ms": solve_t * 1000,
        "solve_30deg_cpu_ms": solve_cpu * 1000,
        "solve_30deg_converged": bool(e.converged),
        "simulation_s": sim.wall_s,
        "simulation_converged": bool(sim.converged),
        "simulation_steps": sim.steps,
        "simulation_tol_force_N": tol_f,
        "simulation_tol_torque_Nm": tol_t,
        "ratio_vs_simulation": sim.wall_s / solve_t,
        "contact_model": e.contact_model,
    }
    notes = [f"converged: every |r| <= {e.tol_force:g} N / {e.tol_torque:g} N m; times are wall clock "
             "(sweep_cpu_* in process CPU time, for loaded machines)",
             f"the solver balances contact_model={e.contact_model!r} ('ef': the elastic foundation of "
             "the contact meshes); the simulation integrates MuJoCo's soft contact of the same pairs "
             "(the law it is calibrated to reproduce) and runs to the same residual on its own law"]
    if not sim.converged:
        notes.append("ratio is a lower bound: the simulation did not reach the residual in its time")
    return CheckResult(metrics, {"solve_median_ms": ("<=", 20.0), "ratio_vs_simulation": (">=", 10.0)}, notes)
