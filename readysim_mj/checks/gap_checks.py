"""Checks of the sim-to-real gap diagnosis: withheld-effect twins, real cases, timing."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from readysim_mj.checks.registry import CheckContext, CheckResult, register

# (label, effect specs): every family of the effect library withheld at least once (checked by
# the gap-twins check), two with two effects, one null twin, magnitudes from small to large.
TWIN_SUITE: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("null", ()),
    ("sta", ("soft_tissue_artefact=0.02",)),
    ("misplaced_knee", ("marker_misplacement=0.015",)),
    ("mass_large", ("segment_mass_inertia=0.4",)),
    ("cop_small", ("cop_offset=0.015",)),
    ("strength", ("muscle_strength=0.5",)),
    ("coact", ("coactivation_floor=0.06",)),
    ("tendon", ("tendon_compliance=0.06",)),
    ("vasti", ("multi_fibre_vasti=1.2",)),
    ("ligaments", ("ligament_stiffness=1.0",)),
    ("cartilage", ("cartilage_stiffness=-0.6",)),
    ("knee_deformable", ("knee_deformability=0.5",)),
    ("cop+strength", ("cop_offset=0.03", "muscle_strength=0.4")),
    ("mass+sta", ("segment_mass_inertia=0.3", "soft_tissue_artefact=0.02")),
)
QUICK_SUITE = (TWIN_SUITE[0], TWIN_SUITE[4], TWIN_SUITE[6])


def run_twin_suite(suite: Sequence[tuple[str, Sequence[str]]], seed: int = 7,
                   effect_names: Sequence[str] | None = None,
                   workers: int = 1) -> tuple[dict[str, Any], list[dict]]:
    from readysim_mj.gap.attribution import diagnose
    from readysim_mj.gap.twins import make_twin, parse_effect_spec, score_twin
    from readysim_mj.mjcf.default_model import load_default

    pkg = load_default()
    rows = []
    for k, (label, specs) in enumerate(suite):
        twin = make_twin(pkg, parse_effect_spec(list(specs)), seed=seed + k)
        diag = diagnose(twin.inputs, twin.measurement, twin.train, twin.test, effect_names,
                        workers=workers)
        row = {"twin": label, **score_twin(twin, diag)}
        ct = twin.meta.get("contact_truth")
        if ct:
            row["truth_contact"] = f"elastic foundation, layer modulus x {ct['ef_modulus_scale']:.3g}"
        ks = twin.meta.get("knee_settle")
        if ks:
            row["truth_knee"] = (f"settled {ks['frames_settled']} frames ({ks['frames_converged']} to "
                                 f"tolerance), contact {ks['contact_model']}")
        rows.append(row)
    withheld = [r for r in rows if r["withheld"] != "none"]
    single = [r for r in withheld if "+" not in r["withheld"]]
    nulls = [r for r in rows if r["withheld"] == "none"]
    errs = [r["param_rel_err"] for r in single if "param_rel_err" in r]
    metrics = {
        "twins": len(rows),
        "top1_accuracy": float(np.mean([r["top1"] for r in withheld])) if withheld else float("nan"),
        "localization_accuracy": float(np.mean([r["localized"] for r in withheld])) if withheld else float("nan"),
        "median_heldout_shrink": float(np.median([r["shrink"] for r in single])) if single else float("nan"),
        "null_false_positive": int(sum(r["false_positive"] for r in nulls)),
        "param_recovery_median_rel_err": float(np.median(errs)) if errs else float("nan"),
    }
    return metrics, rows


@register("validate", "gap-twins")
def check_gap_twins(ctx: CheckContext) -> CheckResult:
    """Withheld-effect twins on the built-in model: the diagnosis finds what was withheld."""
    suite = QUICK_SUITE if ctx.quick else TWIN_SUITE
    metrics, rows = run_twin_suite(suite, int(ctx.options.get("seed", 7)),
                                   workers=int(ctx.options.get("workers", 1)))
    from readysim_mj.gap.effects import families, get_effect

    withheld = {e.split("=")[0].split(".")[0] for _, specs in suite for e in specs}
    fams = {get_effect(e).family for e in withheld}
    missing = [f for f in families() if f not in fams]
    metrics["families_not_withheld"] = len(missing)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    return CheckResult(
        metrics=metrics,
        thresholds={"top1_accuracy": (">=", 0.8), "localization_accuracy": (">=", 0.8),
                    "median_heldout_shrink": (">=", 0.6), "null_false_positive": ("==", 0),
                    "param_recovery_median_rel_err": ("<=", 0.25),
                    **({} if ctx.quick else {"twins": (">=", 10), "families_not_withheld": ("==", 0)})},
        notes=([f"effect families not withheld in this suite: {', '.join(missing)}"] if missing else [])
        + ["knee_deformable twin: truth settles the secondary knee DOFs per frame by ligaments and "
           "contact (knee.equilibrium.solve_secondary); the baseline prescribes them by splines of "
           "flexion"] * (not ctx.quick)
        + ["knee twins (truth_contact: cartilage, ligaments, knee deformability): the truth's knee "
           "balances the elastic foundation of the primitive pairs (knee.ef_forces.primitive_layer: "
           "triangulated faces, two linear layers matching the soft contact at 1 mm), the baseline "
           "MuJoCo's soft contact; part of their gap is the two laws' shape (F ~ d^2 vs F ~ d), "
           "which no candidate removes"]
        * any(r.get("truth_contact") for r in rows),
        tables={"twins": [{k: (round(r[k], 4) if isinstance(r.get(k), float) else r.get(k)) for k in keys}
                          for r in rows]},
    )


def _real_package(ctx: CheckContext, key: str, model: str, work: str):
    """A package for a real case: --option KEY=DIR, else the folder the knee/IK checks convert
    into (converted there when absent or made by another converter version: checks.packages)."""
    from pathlib import Path

    from readysim_mj.checks.packages import check_package
    from readysim_mj.errors import DataMissingError
    from readysim_mj.mjcf.package import load_package

    given = ctx.options.get(key)
    if given:
        return load_package(given)
    data = ctx.require_data()
    out = Path(ctx.options.get("work_dir", work)) / model
    src = data / ("grand_challenge_DM" if model == "DM" else model) / f"{model}.osim"
    if not src.is_file():
        raise DataMissingError(f"the gap-real check needs {src}")
    return check_package(ctx, src, out)


def _case_builders(ctx: CheckContext):
    from readysim_mj.gap.real import case_dmri, case_etibia, case_fluoro

    data = ctx.require_data()
    step = int(ctx.options.get("dmri_step", 12 if ctx.quick else 3))
    trials = ("og3", "og5") if ctx.quick else ("og3", "og4", "og5", "og6")
    train = ("og3",) if ctx.quick else ("og3", "og4")
    return [
        ("a_lenhart2015_dynamic_mri", lambda: case_dmri(
            _real_package(ctx, "lenhart_package", "lenhart2015", "/tmp/readysim_knee_checks"), data, step)),
        ("b_dm_marker_vs_fluoroscopy", lambda: case_fluoro(
            _real_package(ctx, "dm_package", "DM", "/tmp/readysim_ik_fluoro"), data, trials, train,
            workers=int(ctx.options.get("workers", 1)))),
        ("c_dm_rigid_so_vs_etibia", lambda: case_etibia(
            data, trials, train, quick=ctx.quick or str(ctx.options.get("etibia_quick", "0")) not in ("0", ""),
            cache_dir=ctx.cache_dir,
            workers=int(ctx.options.get("workers", 1)),
            **({"package": ctx.options["etibia_package"]} if ctx.options.get("etibia_package") else {}))),
    ]


@register("validate", "gap-real")
def check_gap_real(ctx: CheckContext) -> CheckResult:
    """Real cases of the gap diagnosis (lenhart2015 dynamic MRI, DM fluoroscopy, DM eTibia).

    Options: lenhart_package, dm_package, etibia_package (package folders), dmri_step (every n-th MRI frame,
    default 3), etibia_quick=1 (eTibia trials with markers down-sampled by 4), workers,
    cases=a,b (a subset)."""
    from readysim_mj.errors import DataMissingError, ReadySimError
    from readysim_mj.gap.real import run_case

    only = {c for c in str(ctx.options.get("cases", "")).split(",") if c}
    metrics: dict[str, Any] = {}
    cases, places, ranking, notes = [], [], [], []
    run = 0
    for name, build in _case_builders(ctx):
        key = name[0]
        if only and key not in only and name not in only:
            cases.append({"case": name, "status": "skipped (--option cases=...)"})
            continue
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            case = build()
            summary, _ = run_case(case)
        except (DataMissingError, ImportError) as exc:
            cases.append({"case": name, "status": "not run", "reason": str(exc)})
            continue
        except ReadySimError as exc:
            cases.append({"case": name, "status": "failed", "reason": str(exc)})
            continue
        run += 1
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        metrics[f"{key}_best_heldout_shrink"] = summary["best_heldout_shrink"]
        metrics[f"{key}_best_claimed"] = summary["best_claimed"]
        metrics[f"{key}_baseline_gap_heldout"] = summary["baseline_gap_heldout"]
        metrics[f"{key}_frames_train"] = summary["frames_train"]
        metrics[f"{key}_frames_test"] = summary["frames_test"]
        metrics[f"{key}_wall_s"] = wall
        metrics[f"{key}_cpu_s"] = cpu
        for f in summary["ranking"]:
            metrics[f"{key}_shrink_{f['effects']}"] = f["shrink"]
        counts = {k: v for k, v in summary.items() if k.startswith(("frames_", "trials_", "conditions",
                                                                       "train_", "test_", "samples_",
                                                                       "settled_", "frame_step", "ik_runs"))}
        cases.append({"case": name, "status": "run", "best": summary["best"],
                      "best_heldout_shrink": round(summary["best_heldout_shrink"], 4),
                      "best_claimed": summary["best_claimed"],
                      "baseline_gap_heldout": round(summary["baseline_gap_heldout"], 3),
                      **{k: (", ".join(v) if isinstance(v, list) else v) for k, v in counts.items()},
                      "wall_s": round(wall, 1), "cpu_s": round(cpu, 1)})
        for p in summary["top_places"]:
            places.append({"case": key, **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in p.items()}})
        for i, f in enumerate(summary["ranking"], 1):
            ranking.append({"case": key, "rank": i, "effect": f["effects"], "shrink": round(f["shrink"], 4),
                            "t": round(f["t"], 2), "claimed": f["claimed"],
                            "heldout_before": round(f["heldout_before"], 3),
                            "heldout_after": round(f["heldout_after"], 3),
                            "params": ", ".join(f"{k.split('.', 1)[1]}={v:.4g}" for k, v in f["params"].items())})
        notes += [f"{key}: {s}" for s in summary["sentences"]]
        notes += [f"{key}: {s}" for s in summary["notes"]]
        if summary["confusable"]:
            notes.append(f"{key}: confusable {summary['confusable']}")
    metrics["cases_run"] = run
    return CheckResult(metrics=metrics, thresholds={"cases_run": (">=", 1 if only else 3)},
                       notes=notes, tables={"cases": cases, "top_places": places, "ranking": ranking})


@register("bench", "gap")
def bench_gap(ctx: CheckContext) -> CheckResult:
    """Wall time of a full diagnosis of one gait trial with all candidate effects."""
    import resource

    from readysim_mj.gap.attribution import diagnose
    from readysim_mj.gap.twins import make_twin, parse_effect_spec
    from readysim_mj.mjcf.default_model import load_default

    workers = int(ctx.options.get("workers", 2))
    pkg = load_default()
    twin = make_twin(pkg, parse_effect_spec(["cop_offset=0.02"]), seed=3,
                     frames_per_cycle=20 if ctx.quick else 40)

    def cpu() -> float:
        a = resource.getrusage(resource.RUSAGE_SELF)
        b = resource.getrusage(resource.RUSAGE_CHILDREN)
        return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime

    t0, c0 = time.perf_counter(), cpu()
    diag = diagnose(twin.inputs, twin.measurement, twin.train, twin.test, workers=workers)
    wall, cpu_s = time.perf_counter() - t0, cpu() - c0
    evals = sum(f.evaluations for f in diag.fits)
    return CheckResult(
        metrics={"wall_s": wall, "cpu_s": cpu_s, "frames": twin.measurement.n,
                 "candidates": len(diag.screens), "fits": len(diag.fits), "workers": workers,
                 "fit_evaluations": evals, "selected": "+".join(diag.selected.effects) if diag.selected else "none"},
        thresholds={"wall_s": ("<", 600.0)},
        notes=[f"screening and single-effect fits over {workers} process(es); forward selection serial",
               "cpu_s: this process and its finished worker processes (user + system)"],
        tables={"screening": [{"effect": s.effect, "gain": s.predicted_gain, "s": s.seconds}
                              for s in diag.screens],
                "fits": [{"effect": "+".join(f.effects), "shrink": f.shrink, "evaluations": f.evaluations,
                          "s": f.seconds} for f in diag.fits]})
