"""The run report: ``report.md`` and PNG figures (matplotlib, Agg backend), one set per trial.

Figures (x axis: time in s, the right foot's stance phases shaded where a force plate on a
right-side body carries load; every axis labelled with its unit, every curve in a legend):

- ``NAME_joint_angles.png``: hip, knee and ankle flexion and the secondary knee coordinates
  (deg; translations mm);
- ``NAME_muscle_forces.png``: the most loaded muscles (N);
- ``NAME_contact_forces.png``: articular contact force per pair (BW), with the vertical
  component of each external load (BW);
- ``NAME_ligament_forces.png``: the most loaded ligament bundles (N);
- ``NAME_marker_errors.png``: RMS and maximum marker error per frame (mm), and each marker's
  RMS error over the trial (mm).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["figure_names", "stance_intervals", "write_report"]

TOP_MUSCLES = 8
TOP_LIGAMENTS = 8
JOINT_SETS = (
    ("primary", ("hip_flex_r", "hip_add_r", "hip_rot_r", "knee_flex_r", "ankle_flex_r",
                 "hip_flexion_r", "knee_angle_r", "ankle_angle_r")),
    ("knee rotations", ("knee_add_r", "knee_rot_r")),
    ("knee translations", ("knee_tx_r", "knee_ty_r", "knee_tz_r")),
)
FIGURES = ("joint_angles", "muscle_forces", "contact_forces", "ligament_forces", "marker_errors")


def figure_names(trial: str) -> tuple[str, ...]:
    """File names of one trial's figures."""
    return tuple(f"{trial}_{f}.png" for f in FIGURES)


def stance_intervals(loads: Any, side: str = "_r", threshold_n: float = 20.0) -> list[tuple[float, float]]:
    """(start, end) times (s) where the vertical force on a body ending in ``side`` exceeds
    ``threshold_n`` (the force plates' y component, world Y-up)."""
    if loads is None or loads.k == 0:
        return []
    on = np.zeros(loads.time.shape[0], bool)
    for k in range(loads.k):
        if loads.bodies[k].endswith(side):
            on |= loads.force[:, k, 1] > threshold_n
    out = []
    t = loads.time
    i = 0
    while i < on.shape[0]:
        if on[i]:
            j = i
            while j + 1 < on.shape[0] and on[j + 1]:
                j += 1
            out.append((float(t[i]), float(t[j])))
            i = j + 1
        else:
            i += 1
    return out


def _axes_time(ax: Any, stance: Sequence[tuple[float, float]], ylabel: str, title: str) -> None:
    for k, (a, b) in enumerate(stance):
        ax.axvspan(a, b, color="0.9", zorder=0, label="right stance" if k == 0 else None)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best", ncol=2)


def _empty(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=9, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def _joint_angles(plt: Any, tr: Any, stance: Any, path: Path) -> None:
    kin = tr.kinematics
    rot = dict(zip(tr.ik.coordinates, tr.ik.rotational, strict=True))
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for ax, (title, names) in zip(axes, JOINT_SETS, strict=True):
        present = [c for c in names if c in kin.coordinates]
        for c in present:
            v = kin.q[:, kin.coordinates.index(c)]
            ax.plot(kin.time, np.rad2deg(v) if rot.get(c, True) else 1e3 * v, label=c)
        unit = "mm" if title == "knee translations" else "deg"
        if not present:
            _empty(ax, f"no {title} coordinates in this model")
        _axes_time(ax, stance, f"angle ({unit})" if unit == "deg" else "translation (mm)",
                   f"{title} (IK, low-passed)")
    fig.suptitle(f"{tr.name}: joint kinematics", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _top(values: np.ndarray, names: Sequence[str], k: int) -> list[int]:
    if values.size == 0:
        return []
    peak = np.nanmax(np.abs(values), axis=0)
    return [int(j) for j in np.argsort(peak)[::-1][:k] if peak[j] > 0]


def _pose(tr: Any) -> str:
    """Where the knee loads were taken: the IK pose, or the deformable SO's solved pose."""
    return "solved knee pose" if getattr(tr.so, "mode", "rigid") == "deformable" else "IK pose"


def _muscle_forces(plt: Any, tr: Any, stance: Any, path: Path) -> None:
    so = tr.so
    fig, ax = plt.subplots(figsize=(8, 4.5))
    idx = _top(so.muscle_force, so.muscle_names, TOP_MUSCLES)
    for j in idx:
        ax.plot(so.time, so.muscle_force[:, j], label=so.muscle_names[j])
    if not idx:
        _empty(ax, "no muscle force (no muscles in the model, or all zero)")
    _axes_time(ax, stance, "muscle force (N)", f"static optimization ({so.settings.cost} cost, "
               f"p = {so.settings.exponent:g}): the {len(idx)} most loaded muscles")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _contact_forces(plt: Any, tr: Any, stance: Any, path: Path) -> None:
    kn = tr.knee
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    bw = kn.body_weight_n
    from readysim_mj.pipeline.run import REACTION_NAME

    pairs = [j for j, n in enumerate(kn.contact_names) if n != REACTION_NAME]
    for j in pairs:
        axes[0].plot(kn.time, kn.contact_magnitude[:, j] / bw, label=kn.contact_names[j])
    if len(pairs) > 1:
        axes[0].plot(kn.time, np.sum(kn.contact_magnitude[:, pairs], axis=1) / bw, "k--", lw=1,
                     label="sum of pairs")
    if kn.tf_reaction_n is not None:
        for c, part, style in ((0, "total", "-"), (1, "medial", ":"), (2, "lateral", "-.")):
            axes[0].plot(kn.time, kn.tf_reaction_n[:, c] / bw, "r" + style, lw=1.2,
                         label=f"TF joint reaction, {part}")
    if not kn.contact_names:
        _empty(axes[0], "no articular contact in this model")
    what = f"articular contact |F| ({kn.contact_law}) at the {_pose(tr)}" if pairs else "knee loads"
    if kn.tf_reaction_n is not None:
        what += "; the rigid SO's TF joint reaction"
    _axes_time(axes[0], stance, "contact force (BW)", f"{what} (BW = {bw:.0f} N)")
    loads = tr.loads
    for k in range(loads.k if loads is not None else 0):
        axes[1].plot(loads.time, loads.force[:, k, 1] / bw, label=f"{loads.names[k]} ({loads.bodies[k]})")
    if loads is None or loads.k == 0:
        _empty(axes[1], "no force plates")
    _axes_time(axes[1], stance, "vertical force (BW)", "external loads, vertical component "
               "(force plates; the body each acts on in brackets)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _ligament_forces(plt: Any, tr: Any, stance: Any, path: Path) -> None:
    kn = tr.knee
    fig, ax = plt.subplots(figsize=(8, 4.5))
    idx = _top(kn.ligament_force, kn.ligament_names, TOP_LIGAMENTS)
    for j in idx:
        ax.plot(kn.time, kn.ligament_force[:, j], label=kn.ligament_names[j])
    if not idx:
        _empty(ax, "no ligament carries load (or the model has none)")
    _axes_time(ax, stance, "ligament force (N)", f"the {len(idx)} most loaded ligament bundles "
               f"(Blankevoort law at the {_pose(tr)})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _marker_errors(plt: Any, tr: Any, stance: Any, path: Path) -> None:
    ik = tr.ik
    fig, axes = plt.subplots(2, 1, figsize=(8, 7))
    axes[0].plot(ik.time, 1e3 * ik.rms, label="RMS over markers")
    axes[0].plot(ik.time, 1e3 * ik.max, label="maximum", alpha=0.8)
    _axes_time(axes[0], stance, "marker error (mm)", "marker IK error per frame")
    with np.errstate(invalid="ignore"):
        per = 1e3 * np.sqrt(np.nanmean(ik.marker_errors**2, axis=0))
    order = np.argsort(np.nan_to_num(per))[::-1]
    axes[1].bar(np.arange(len(order)), per[order], color="tab:blue", label="RMS over frames")
    axes[1].set_xticks(np.arange(len(order)))
    axes[1].set_xticklabels([ik.markers[j] for j in order], rotation=90, fontsize=6)
    axes[1].set_ylabel("marker error (mm)")
    axes[1].set_xlabel("marker")
    axes[1].set_title("RMS error per marker over the trial", fontsize=10)
    axes[1].grid(True, axis="y", alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _fmt(v: Any, f: str) -> str:
    if isinstance(v, float) and not np.isfinite(v):
        return "-"
    return f.format(v)


def write_report(result: Any, out_dir: str | Path) -> tuple[Path, tuple[Path, ...]]:
    """Write ``report.md`` and ``figures/*.png`` of a PipelineResult into ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    from readysim_mj.pipeline.run import progress

    out = Path(out_dir)
    fdir = out / "figures"
    fdir.mkdir(parents=True, exist_ok=True)
    cfg = result.config
    figs: list[Path] = []
    jobs = []
    for tr in result.trials:
        stance = stance_intervals(tr.loads, "_r", cfg.so.load_threshold_n or 20.0)
        for fn, name in zip((_joint_angles, _muscle_forces, _contact_forces, _ligament_forces, _marker_errors),
                            figure_names(tr.name), strict=True):
            jobs.append((fn, tr, stance, fdir / name))
    for fn, tr, stance, p in progress(jobs, len(jobs), "figures"):
        fn(plt, tr, stance, p)
        figs.append(p)

    s = cfg.subject
    lines = ["# readysim-mj run report", ""]
    lines.append(f"Config: `{cfg.path}`" if cfg.path else "Config: built in code")
    lines += ["", "## Subject and model", ""]
    lines.append("| item | value |")
    lines.append("|---|---|")
    lines.append(f"| mass | {result.mass_kg:.2f} kg{' (model)' if s.mass_kg is None else ''} |")
    for label, v, unit in (("height", s.height_m, " m"), ("sex", s.sex, ""), ("age", s.age_years, " years")):
        lines.append(f"| {label} | {'-' if v is None else f'{v}{unit}'} |")
    src = "built-in default model" if cfg.model.kind == "default" else f"`{cfg.model.path}`"
    lines.append(f"| model | {src} ({cfg.model.kind}) |")
    m = result.package.model
    lines.append(f"| model size | {m.nbody - 1} bodies, {len(result.package.meta.get('coordinates', []))} "
                 f"coordinates, {len(result.package.meta.get('muscles', []))} muscles, "
                 f"{len(result.package.meta.get('ligaments', []))} ligament bundles |")
    lines.append(f"| IK knee mode | {cfg.ik.knee} |")
    lines.append(f"| SO | {cfg.so.mode}, {cfg.so.cost} cost, p = {cfg.so.exponent:g}, "
                 f"{cfg.so.cutoff_hz:g} Hz low-pass, executor {cfg.so.executor} |")
    lines += ["", "## Scaling", ""]
    if result.scale_table:
        lines.append("| segment | axis | factor | source | pairs |")
        lines.append("|---|---|---|---|---|")
        for r in result.scale_table:
            lines.append(f"| {r['segment']} | {r['axis']} | {r['factor']:.4f} | {r['source']} | {r['pairs']} |")
        for w in result.scale_warnings:
            lines.append(f"- warning: {w}")
    else:
        lines.append("No scaling step (the model is used as it is).")
    lines += ["", "## Summary", ""]
    head = ["trial", "frames", "time (s)", "IK RMS (mm)", "IK max (mm)", "IK converged", "SO converged",
            "peak muscle", "peak muscle (N)", "peak reserve (N m or N)", "peak contact (BW)",
            "peak TF (BW)", "TF from", "peak ligament (N)"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for r in result.summary:
        lines.append("| " + " | ".join([
            r["trial"], str(r["frames"]), r["time_s"], _fmt(r["ik_rms_mm"], "{:.2f}"), _fmt(r["ik_max_mm"], "{:.1f}"),
            r["ik_converged"], r["so_converged"], r["peak_muscle"], _fmt(r["peak_muscle_N"], "{:.0f}"),
            _fmt(r["peak_reserve_Nm"], "{:.1f}"), _fmt(r["peak_contact_BW"], "{:.2f}"),
            _fmt(r.get("peak_tf_BW", float("nan")), "{:.2f}"), str(r.get("tf_source", "-")),
            _fmt(r["peak_ligament_N"], "{:.0f}")]) + " |")
    lines += ["", "## Stages", ""]
    lines.append("| stage | seconds |")
    lines.append("|---|---|")
    for k, v in result.stage_s.items():
        lines.append(f"| {k} | {v:.1f} |")
    for tr in result.trials:
        for k, v in tr.stage_s.items():
            lines.append(f"| {tr.name}: {k} | {v:.1f} |")
    if result.reused:
        lines.append("")
        lines.append("Reused from an earlier run (--resume): " + ", ".join(result.reused))
    for tr in result.trials:
        lines += ["", f"## Trial {tr.name}", ""]
        lines.append(f"Markers `{cfg_trial(cfg, tr.name).markers}`; force plates "
                     f"`{cfg_trial(cfg, tr.name).loads or 'none'}`. Shaded: right-foot stance.")
        if tr.recording is not None:
            lines.append(f"Recording: `{tr.recording.relative_to(out) if tr.recording.is_relative_to(out) else tr.recording}`"
                         f" (open with `readysim-mj view`).")
        for n in tr.notes:
            lines.append(f"- {n}")
        for name in figure_names(tr.name):
            title = name[len(tr.name) + 1 : -4].replace("_", " ")
            lines += ["", f"### {title}", "", f"![{title}](figures/{name})"]
    if result.notes:
        lines += ["", "## Notes", ""]
        lines += [f"- {n}" for n in result.notes]
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return report, tuple(figs)


def cfg_trial(cfg: Any, name: str) -> Any:
    """The TrialConfig called ``name``."""
    for t in cfg.trials:
        if t.name == name:
            return t
    raise KeyError(name)
