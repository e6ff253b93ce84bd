"""Check: the dissertation's chapter 3 experiment on lenhart2015 (deformable vs prescribed knee)."""

from __future__ import annotations

import math
from pathlib import Path

from readysim_mj.checks.registry import CheckContext, CheckResult, register

#: extension torque change (deformable vs prescribed, maxima) that still counts as "similar" [%]
EXT_CHANGE_LIMIT_PCT = 5.0


def lenhart_package(data_dir: Path, work_dir: Path | None = None, cache_dir: Path | None = None):
    """The converted lenhart2015 package, cached as the knee checks cache it (one conversion
    shared by the knee and chapter 3 checks): ``work_dir/lenhart2015`` (default
    /tmp/readysim_knee_checks)."""
    from readysim_mj.checks.knee_checks import _package

    opts = {} if work_dir is None else {"work_dir": str(work_dir)}
    if cache_dir is not None:
        opts["cache_dir"] = str(cache_dir)
    return _package(CheckContext(Path(data_dir), opts), "lenhart2015")


@register("validate", "chapter3")
def chapter3(ctx: CheckContext) -> CheckResult:
    """Chapter 3 on lenhart2015: hamstring vs quadriceps moment-arm change under max isometric
    effort, flexion/extension torque with the deformable vs the prescribed knee, tibial AP."""
    from readysim_mj.checks.knee_checks import _package
    from readysim_mj.muscles.chapter3 import (
        QUICK_ANGLES_DEG,
        chapter3_experiment,
        chapter3_metrics,
        chapter3_table,
        dissertation_values,
        write_chapter3_report,
    )

    pkg = _package(ctx, ctx.options.get("model", "lenhart2015"))
    angles = QUICK_ANGLES_DEG if ctx.quick else None
    r = chapter3_experiment(pkg, angles, levels=2 if ctx.quick else 3)
    m = chapter3_metrics(r)
    m["ham_minus_quad_ma_change_mm"] = m["ham_ma_rms_change_mm"] - m["quad_ma_rms_change_mm"]
    m["abs_ext_torque_change_pct"] = abs(m["ext_torque_change_pct"])
    for k, v in r.cpu_s.items():
        m[f"cpu_s_{k}"] = v
    out = ctx.options.get("out")
    if out:
        write_chapter3_report(r, out)
    ref = dissertation_values()
    notes = [
        "moment arms: effective, -d tau/dF (tau: knee-flexion generalized force holding the pose, the "
        f"secondary coordinates re-solved after +{r.dF:g}..+{(2 if ctx.quick else 3) * r.dF:g} N on the "
        "muscle, Theil-Sen slope); passive = about the passive-flexion state (a = 0.05), active = about "
        "the max-isometric state of the muscle's own task (quadriceps: extension, hamstrings: flexion); "
        "IE rotation held at its passive value in both; RMS over the angles whose max-isometric "
        "state converged and was reproduced by the moment arms' re-solve (flexion balance within "
        "1 N m; quad/ham_ma_angles_used), *_all_mm over every finite angle",
        f"pass: ham > quad moment-arm change, flexion torque larger with the deformable knee, |extension "
        f"change| <= {EXT_CHANGE_LIMIT_PCT:g}% (maxima over the angles)",
        "dissertation (Hume ch. 3, 3.4.4-3.4.5, Table 3.2): RMS change 9.8 mm hamstrings vs 2.9 mm "
        "quadriceps; flexion +14.6 / +17.9 %; extension -0.5 / +0.4 % at 60 deg; AP -16.6 / -15.5 mm "
        "at 90 deg (isometric flexion)",
        "muscle forces: the Hill reference at the pose (readysim_mj.muscles.dynamometer); the package's "
        "strength is not calibrated here (see validate strength)",
        f"angles: {', '.join(f'{a:g}' for a in r.angles_deg)} deg" + (" (quick)" if ctx.quick else ""),
    ]
    if any(not math.isfinite(v) for v in (m["ham_ma_rms_change_mm"], m["quad_ma_rms_change_mm"])):
        notes.append("some moment arms failed (NaN): see converged_* metrics")
    table = [{"metric": k, "ours": m.get(k), **{kk: vv for kk, vv in d.items() if kk != "where"},
              "source": d["where"]} for k, d in ref.items() if k in m]
    notes.append("ours vs dissertation:\n" + chapter3_table(m))
    return CheckResult(
        m,
        {"ham_minus_quad_ma_change_mm": (">", 0.0), "flex_torque_increase_pct": (">", 0.0),
         "abs_ext_torque_change_pct": ("<=", EXT_CHANGE_LIMIT_PCT)},
        notes,
        {"comparison": table},
    )
