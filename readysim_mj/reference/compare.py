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
from readysim_mj.reference.experiments import ReproductionSet, read_results_folder, reproduce
from readysim_mj.reference.records import Record, load_records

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


# a gait record's quantity (by its id) -> (the so-healthy frames-table column, factor to the
# record's unit, panel); chapter 4 and 6 gait stance records only
GAIT_CURVES: dict[str, tuple[str, float, str]] = {
    ".gait.tf_contact.": ("tf_bw", 100.0, "knee"), ".gait.pf_contact.": ("pf_bw", 100.0, "knee"),
    ".gait.quadriceps.": ("quadriceps_n", 1.0, "muscles"),
    ".gait.hamstrings.": ("hamstrings_n", 1.0, "muscles"),
    ".gait.plantarflexors.": ("plantarflexors_n", 1.0, "muscles"),
    ".gait.gastrocnemii.": ("gastrocnemii_n", 1.0, "muscles"),
    ".gait.iliopsoas.": ("iliopsoas_n", 1.0, "muscles"),
}


def _gait_figure(doc: dict[str, Any], records: Sequence[Record], out: Path) -> Path | None:
    """Our gait stance curves (``validate so-healthy``'s frames table, converged frames) with the
    dissertation's gait numbers over them: a record of an event (CTO, CHS) as a marker at that
    event of our trial, a peak without an event as a dashed level. None without the table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = [r for r in doc.get("tables", {}).get("frames", []) if r.get("converged")]
    if not frames or "pct_stance" not in frames[0]:
        return None
    m = doc.get("metrics", {})
    events = {"CTO": m.get("cto_pct_stance"), "CHS": m.get("chs_pct_stance")}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    panels = {"knee": (axes[0], "%BW"), "muscles": (axes[1], "N")}
    x = [float(r["pct_stance"]) for r in frames]
    drawn: set[str] = set()
    colours: dict[str, Any] = {}
    for key, (col, f, panel) in GAIT_CURVES.items():
        if col not in frames[0]:
            continue
        ax = panels[panel][0]
        (line,) = ax.plot(x, [f * float(r[col]) for r in frames], lw=1.5, label=f"ours: {col[:-2] if col.endswith('_n') else col}")
        colours[key] = line.get_color()
        drawn.add(key)
    for r in records:
        key = next((k for k in GAIT_CURVES if k in r.id), None)
        if key not in drawn or not isinstance(r.value, float | int):
            continue
        ax = panels[GAIT_CURVES[key][2]][0]
        who = r.condition.get("model") or r.condition.get("subject") or ""
        ev = events.get(str(r.condition.get("event", "")))
        if ev is not None:
            ax.plot([ev], [float(r.value)], "o", mfc="none", color=colours[key], ms=7)
            ax.annotate(f"{who} {r.condition['event']}", (ev, float(r.value)), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
        else:
            ax.axhline(float(r.value), ls="--", lw=0.7, color=colours[key])
            what = r.condition.get("event") or r.condition.get("when") or "peak"
            ax.annotate(f"{who} {what}", (1.0, float(r.value)), fontsize=6,
                        xytext=(0, 2), textcoords="offset points")
    for name, ev in events.items():
        for ax, _ in panels.values():
            if ev is not None:
                ax.axvline(ev, color="0.6", lw=0.6)
                ax.text(ev, ax.get_ylim()[1], name, fontsize=7, ha="center", va="bottom")
    for title, (ax, unit) in panels.items():
        ax.set_xlabel("% of stance (our trial)")
        ax.set_ylabel(unit)
        ax.set_title(f"gait {title}: lines ours, markers / dashes the dissertation", fontsize=9)
        ax.legend(fontsize=7)
    p = out / "compare_gait_curves.png"
    fig.tight_layout()
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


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
        if results_dir is not None:
            doc = read_results_folder(results_dir).docs.get("so-healthy")
            g = _gait_figure(doc, records if records is not None else load_records(), out) if doc else None
            figs += [g] if g is not None else []
        summary["figures"] = [p.name for p in figs]
        md += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figs]
    (out / "comparison.md").write_text("\n".join(md) + "\n")
    return summary
