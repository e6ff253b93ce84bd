"""validate knee-contact: MuJoCo's calibrated cartilage contact against the elastic foundation."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from readysim_mj.checks.registry import CheckContext, CheckResult, register
from readysim_mj.errors import DataMissingError

MODELS = {"lenhart2015": "lenhart2015/lenhart2015.osim"}


def _collision_ms(km, res) -> float:
    """Mean wall time of one mj_collision (all contact pairs) at the TF sweep's middle pose."""
    import time

    import mujoco

    smp = next(iter(res.samples.values()))
    km.data.qpos[:] = smp[len(smp) // 2].qpos
    mujoco.mj_kinematics(km.model, km.data)
    t0 = time.perf_counter()
    for _ in range(20):
        mujoco.mj_collision(km.model, km.data)
    return (time.perf_counter() - t0) / 20 * 1e3


@register("validate", "knee-contact", "calibrated MuJoCo cartilage contact vs the elastic foundation")
def knee_contact(ctx: CheckContext) -> CheckResult:
    """Convert the model (contact only), calibrate, then hold MuJoCo's quasi-static contact
    force (mj_inverse, qvel = qacc = 0) against the EF at every calibration pose."""
    from readysim_mj.knee import calibrate as cal
    from readysim_mj.mjcf.build import ConvertOptions, convert_osim

    data = ctx.require_data()
    name = str(ctx.options.get("model", "lenhart2015"))
    if name not in MODELS:
        raise DataMissingError(f"validate knee-contact: unknown --model {name!r}, known: {sorted(MODELS)}")
    osim = data / MODELS[name]
    cache = Path(ctx.options["cache"]) if ctx.options.get("cache") else ctx.cache_dir
    flexions = (0.0, 60.0) if ctx.quick else cal.FLEXIONS_DEG
    levels = 3 if ctx.quick else 7
    with tempfile.TemporaryDirectory() as td:
        pkg = Path(td) / "pkg"
        convert_osim(osim, pkg, ConvertOptions(muscles=False, ligaments=False, visual_meshes=False,
                                               cache_dir=cache))
        res = cal.calibrate_contact(pkg, flexions_deg=flexions, levels=levels)
        keep = ctx.options.get("keep_package")
        if keep:  # --option keep_package=DIR: the calibrated contact-only package, for reuse
            import shutil

            shutil.copytree(res.package, Path(str(keep)), dirs_exist_ok=True)
        km = cal.open_knee(res.package, probe_margin=None)
        rows = []
        metrics: dict[str, float] = {}
        law_err = 0.0
        for fit in res.pairs:
            pair = next(p for p in km.pairs if p["name"] == fit.name)
            kind = cal.pair_kind(km, pair)
            fam = cal.pose_family(km, pair)
            med = cal.medial_component(km.meshes[pair["casting"]], km.mesh_meta[pair["casting"]]["body"])
            errs, shares, cops = [], [], []
            for smp in res.samples[fit.name]:
                _, _, u = fam(smp.flexion, smp.approach, 0.0)
                got = cal.measure_static(km, pair, smp.qpos, u, med)
                # the law on MuJoCo's contacts in the calibrated model (its own margins): checks
                # that the MJCF pairs carry exactly the fitted per-pair parameters
                now = cal.with_contacts(km, pair, smp, smp.qpos, u)
                pred = float(cal.predicted_forces([now], fit.law)[0])
                law_err = max(law_err, abs(got["force"] - pred) / max(abs(pred), 1e-9))
                rel = got["force"] / smp.ef_force - 1.0
                errs.append(abs(rel))
                cop_err = float(np.linalg.norm(got["cop"] - smp.ef_cop))
                cops.append(cop_err)
                sh = abs(got["medial_share"] - smp.ef_medial_share) * 100 if med is not None else np.nan
                shares.append(sh)
                rows.append({"pair": fit.name, "flexion_deg": float(np.degrees(smp.flexion)),
                             "approach_mm": smp.approach * 1e3, "ef_force_n": smp.ef_force,
                             "mj_force_n": got["force"], "rel_err": rel, "ncon": got["ncon"],
                             "medial_share_err_pp": sh, "cop_err_mm": cop_err * 1e3})
            metrics[f"{kind}_force_rel_err_max"] = float(np.max(errs))
            metrics[f"{kind}_force_rel_err_rms"] = float(np.sqrt(np.mean(np.square(errs))))
            if kind == "tf":
                metrics["tf_medial_share_err_max"] = float(np.nanmax(shares))
                metrics["tf_cop_err_max_m"] = float(np.max(cops))
            else:
                metrics["pf_cop_err_max_m"] = float(np.max(cops))
        metrics["law_vs_mujoco_rel_err_max"] = law_err
        metrics["mj_collision_ms"] = _collision_ms(km, res)
        pair_rows = [{"pair": f.name, "scale": [round(c, 4) for c in f.law.scale],
                      "solimp_shape": [[round(v, 5) for v in sh] for sh in
                                       (f.law.comp_shape or [(f.law.d0, f.law.dw, f.law.width_per_h,
                                                              f.law.mid, f.law.power, f.law.margin)])],
                      "margin_mm": f.margin * 1e3, "median_stiffness": -f.solref[0], "ahat": f.ahat,
                      "fit_rel_err_max": f.force_rel_err_max}
                     for f in res.pairs]
    return CheckResult(
        metrics=metrics,
        thresholds={
            "tf_force_rel_err_max": ("<=", 0.10),
            "pf_force_rel_err_max": ("<=", 0.10),
            "tf_medial_share_err_max": ("<=", 10.0),
            "tf_cop_err_max_m": ("<=", 0.003),
            "law_vs_mujoco_rel_err_max": ("<=", 0.01),
        },
        notes=[
            "EF: Smith 2018 / Bei & Fregly 2004 law with the model's properties; MuJoCo: one "
            "contact per overlapping prism pair (multiccd off), force from mj_inverse at qvel = qacc = 0",
            "per-pair law: S_ij = scale[comp_j] min(A_i, A_j) K_ij / h_ij ahat, solimp width "
            "width_per_h[comp_j] h_ij, margin_ij = margin[comp_j] - (sag_i + sag_j) (A: patch areas, "
            "h: summed EF layer thickness, sag: hull height above the surface); scale, solimp shape "
            "and margin per tibial compartment (solimp_shape rows: d0, dw, width_per_h, mid, power, "
            "margin)",
            f"calibration wall time {res.wall_s:.1f} s",
        ],
        tables={"pairs": pair_rows, "samples": rows},
    )
