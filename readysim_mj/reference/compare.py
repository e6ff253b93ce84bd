"""`compare dissertation`: side-by-side table (markdown, CSV, JSON) and figures of our numbers
against the dissertation's records (see :mod:`readysim_mj.reference.experiments`)."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from readysim_mj.errors import ReadySimError
from readysim_mj.reference.experiments import ReproductionSet, reproduce
from readysim_mj.reference.records import Record

COLUMNS = ("record_id", "quantity", "unit", "abaqus", "ours", "difference", "holds", "wall_s",
           "abaqus_runtime_s", "echo", "note")


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def rows(rs: ReproductionSet) -> list[dict[str, Any]]:
    """One plain dict per reproduced record (COLUMNS)."""
    return [{k: asdict(r)[k] for k in COLUMNS} for r in rs.reproduced]


def _figures(rs: ReproductionSet, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs: list[Path] = []
    groups: dict[str, list[Any]] = {}
    for r in rs.reproduced:
        if isinstance(r.abaqus, float | int) and isinstance(r.ours, float | int):
            groups.setdefault(r.unit, []).append(r)
    for unit, items in sorted(groups.items()):
        fig, ax = plt.subplots(figsize=(5, 5))
        a = [float(r.abaqus) for r in items]
        o = [float(r.ours) for r in items]
        ax.scatter(a, o, s=14, label="ours vs dissertation")
        lo, hi = min(a + o), max(a + o)
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="identity")
        if unit == "h":
            ax.set_xscale("log")
            ax.set_yscale("log")
        ax.set_xlabel(f"dissertation (Abaqus) [{unit}]")
        ax.set_ylabel(f"ours (readysim-mj) [{unit}]")
        ax.set_title(f"{len(items)} records in {unit}")
        ax.legend(fontsize=8)
        p = out / f"compare_{unit.replace('%', 'pct')}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=100)
        plt.close(fig)
        figs.append(p)
    return figs


def compare_dissertation(out_dir: str | Path, run_dir: str | Path | None = None,
                         records: Sequence[Record] | None = None,
                         figures: bool = True,
                         results_dir: str | Path | None = None) -> dict[str, Any]:
    """Write ``comparison.md``, ``comparison.csv``, ``comparison.json`` (+ figures) to out_dir.

    Returns the JSON summary: counts, speedups (dissertation s per time point / ours),
    findings that do not hold, reproduced rows and the records not reproduced with reasons.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ReadySimError(f"cannot create output folder ({e})", out) from e
    rs = reproduce(records, run_dir, results_dir=results_dir)
    tab = rows(rs)
    fails = [r.record_id for r in rs.findings if r.holds is False]
    summary: dict[str, Any] = {
        "records": len(rs.reproduced) + len(rs.missing),
        "reproduced": len(rs.computed),
        "parameters_held": len(rs.reproduced) - len(rs.computed),
        "findings_checked": len(rs.findings),
        "findings_hold": sum(1 for r in rs.findings if r.holds),
        "findings_not_holding": fails,
        **rs.speedups,
        "sources": rs.sources,
        "rows": tab,
        "not_reproduced": [asdict(m) for m in rs.missing],
    }
    with open(out / "comparison.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for row in tab:
            w.writerow({k: _fmt(v) for k, v in row.items()})
    (out / "comparison.json").write_text(json.dumps(summary, indent=1, default=str))
    md = ["# readysim-mj vs the dissertation (Abaqus)", "",
          f"{summary['reproduced']} of {summary['records']} records reproduced by our experiments "
          f"(plus {summary['parameters_held']} model inputs held by construction); findings "
          f"checked {summary['findings_checked']}, hold {summary['findings_hold']}.", ""]
    for k in ("speedup_vs_abaqus_so", "speedup_vs_abaqus_ik"):
        if k in rs.speedups:
            md.append(f"- {k}: {rs.speedups[k]:.4g}x (dissertation wall time per time point / ours)")
    if fails:
        md.append(f"- findings that do not hold: {', '.join(fails)}")
    md += ["", "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    md += ["| " + " | ".join(_fmt(r[k]).replace("|", "/") for k in COLUMNS) + " |" for r in tab]
    md += ["", "## Not reproduced yet", "", "| record_id | reason |", "|---|---|"]
    md += [f"| {m.record_id} | {m.reason} |" for m in rs.missing]
    if figures:
        figs = _figures(rs, out)
        summary["figures"] = [p.name for p in figs]
        md += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figs]
    (out / "comparison.md").write_text("\n".join(md) + "\n")
    return summary
