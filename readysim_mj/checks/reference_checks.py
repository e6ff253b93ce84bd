"""`validate reference`: how much of the dissertation we reproduce, and which findings hold."""

from __future__ import annotations

from pathlib import Path

from readysim_mj.checks.registry import CheckContext, CheckResult, register


def _default_run_dir(ctx: CheckContext) -> Path | None:
    opt = ctx.options.get("run") or ctx.options.get("run_dir")
    if opt:
        return Path(opt)
    here = Path(__file__).resolve().parents[2] / "runs"
    if here.is_dir():
        for p in sorted(here.iterdir()):
            if (p / "summary.json").is_file() and (p / "state.json").is_file():
                return p
    return None


def _default_results_dir(ctx: CheckContext) -> Path | None:
    opt = ctx.options.get("results") or ctx.options.get("results_dir")
    if opt:
        return Path(opt)
    here = Path(__file__).resolve().parents[2] / "runs" / "results"
    return here if here.is_dir() else None


@register("validate", "reference", "dissertation records reproduced, findings that hold, speedups")
def validate_reference(ctx: CheckContext) -> CheckResult:
    """Dissertation records we reproduce, findings that hold, and speedups vs Abaqus."""
    from readysim_mj.reference.experiments import reproduce

    run = _default_run_dir(ctx)
    results = _default_results_dir(ctx)
    rs = reproduce(run_dir=run, results_dir=results)
    fails = [r.record_id for r in rs.findings if r.holds is False]
    metrics = {
        "records": len(rs.reproduced) + len(rs.missing),
        "reproduced": len(rs.computed),
        "parameters_held": len(rs.reproduced) - len(rs.computed),
        "findings_checked": len(rs.findings),
        "findings_hold": sum(1 for r in rs.findings if r.holds),
        "findings_not_holding": fails,
        "speedup_vs_abaqus_so": rs.speedups.get("speedup_vs_abaqus_so", float("nan")),
        "speedup_vs_abaqus_ik": rs.speedups.get("speedup_vs_abaqus_ik", float("nan")),
    }
    notes = [f"run folder: {run}" if run else "no pipeline run folder (options run=DIR): "
             "run times, IK RMSE and contact not compared",
             f"check results folder: {results}" if results else "no check results folder "
             "(option results=DIR of `validate NAME --json` outputs): chapter 3/4/5 experiments "
             "not compared",
             "reproduced counts numbers our experiments computed; parameters_held counts "
             "Table 3.1 inputs the default model carries by construction (not reproductions)"]
    notes.append("speedup_vs_abaqus_so: the dissertation's SO coupled to the deformable Abaqus knee "
                 "(ch4: 60 h / 13 time points) per time point / ours per frame, from "
                 + rs.sources.get("speed:speedup_vs_abaqus_so", "nothing (no bench so / run folder)"))
    notes.append("speedup_vs_abaqus_ik: the dissertation's kinematics estimation in Abaqus "
                 "(ch6: 40 h / 36 time points) per time point / ours per frame, from "
                 + rs.sources.get("speed:speedup_vs_abaqus_ik", "nothing (no bench ik / run folder)"))
    thresholds = {"records": (">=", 60), "reproduced": (">=", 25)}
    tables = {"reproduced": [{"record_id": r.record_id, "abaqus": r.abaqus, "ours": r.ours,
                              "difference": r.difference, "holds": r.holds, "echo": r.echo,
                              "note": r.note} for r in rs.reproduced],
              "not_reproduced": [{"record_id": m.record_id, "reason": m.reason} for m in rs.missing]}
    return CheckResult(metrics=metrics, thresholds=thresholds, notes=notes, tables=tables)
