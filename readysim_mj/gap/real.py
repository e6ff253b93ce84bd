"""Real withheld-effect cases: the diagnosis on measured data whose effect the baseline lacks.

Each builder returns a :class:`RealCase` (measurement, table-level baseline and candidate
effects, training and held-out frames, windows); :func:`run_case` diagnoses it and summarises
the gap map's top places, the ranking and the best effect's held-out shrink with the number of
frames, trials and conditions behind each figure.

(a) :func:`case_dmri` lenhart2015 dynamic MRI. Measured: tibiofemoral secondary coordinates
    (knee_add/rot, knee_tx/ty/tz; knee_r convention) of the passive and inertia conditions.
    Baseline: secondary DOFs follow splines of flexion (cubic least-squares spline through the
    model's settled passive path, the "spline knee"). Candidates: knee deformability (the
    secondaries settled per frame by ligaments and contact under that condition's load,
    :func:`readysim_mj.knee.experiments.dynamic_mri`; a switch), MRI-to-model registration
    (constant per DOF), and a flexion-proportional shape error of the spline. Fitted on
    passive, judged on inertia. PF coordinates are left out (the MRI patella frame does not
    yet match the model's, see the knee-dmri check).
(b) :func:`case_fluoro` DM marker-only 6-DOF knee kinematics ("free" knee mode) against the
    implant's fluoroscopy over one gait cycle per trial (101 samples). Candidates: the knee's
    secondary DOFs prescribed (Walker 1988 splines, HSSR splines, rotations free with Walker
    translations; switches, each an IK run), implant-to-model frame registration (constant
    per DOF) and a soft-tissue artefact proportional to the estimated flexion. Fitted on og3,
    og4, judged on og5, og6.
(c) :func:`case_etibia` DM rigid-knee SO against the measured eTibia tibiofemoral force
    (total, medial, lateral; time-normalised stance), from
    :func:`readysim_mj.so.etibia.etibia_trials`. Candidates: muscle force scale (strength /
    co-contraction, a gain), co-activation floor (a constant compressive force per condyle),
    condylar load share (medial-lateral split of the predicted total) and a body-weight /
    ground-reaction error (a term per condyle proportional to the vertical GRF); condyle terms
    add to the total. Fitted on og3-og4, judged on og5-og6.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import DataMissingError, ModelError, ReadySimError
from readysim_mj.gap.channels import ChannelSet, Measurement, bin_windows, label_windows, pair
from readysim_mj.gap.effects import Effect, Param
from readysim_mj.gap.gapmap import gap_map, rank_cells
from readysim_mj.gap.tables import (
    TableInputs,
    covariate_effect,
    gain_effect,
    linear_effect,
    offset_effect,
    switch_effect,
    table_runner,
)

__all__ = ["RealCase", "case_dmri", "case_fluoro", "case_etibia", "run_case", "DMRI_NOISE",
           "FLUORO_NOISE", "ETIBIA_NOISE_N"]

#: assumed measurement noise sd: dynamic MRI (rad, m), fluoroscopy (rad, m), eTibia force (N)
DMRI_NOISE = (np.radians(0.5), 0.5e-3)
FLUORO_NOISE = (np.radians(0.5), 0.5e-3)
ETIBIA_NOISE_N = 30.0
TF_SECONDARY = ("knee_add_r", "knee_rot_r", "knee_tx_r", "knee_ty_r", "knee_tz_r")


@dataclass(frozen=True, eq=False)
class RealCase:
    name: str
    measured: Measurement
    inputs: TableInputs
    effects: tuple[Effect, ...]
    train: np.ndarray
    test: np.ndarray
    windows: dict[str, np.ndarray]
    units: dict[str, tuple[str, float]]  # channel id -> (display unit, scale from SI)
    counts: dict[str, Any]
    notes: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)


def _rot(name: str) -> bool:
    tail = name.split("_")[1] if "_" in name else name
    return not tail.startswith("t") or name in ("FE", "VV", "IE")


def _kin_set(group: str, cols: Sequence[str], values: np.ndarray, rot_sd: float, tr_sd: float,
             measured: bool) -> ChannelSet:
    rot = [(c in ("FE", "VV", "IE")) or (c not in ("AP", "SI", "ML") and _rot(c)) for c in cols]
    units = tuple("rad" if r else "m" for r in rot)
    noise = np.array([rot_sd if r else tr_sd for r in rot]) if measured else np.full(len(cols), np.nan)
    return ChannelSet(group, tuple(cols), units, np.asarray(values, float), noise)


def _units(cs: ChannelSet) -> dict[str, tuple[str, float]]:
    return {cid: (("deg", float(np.degrees(1.0))) if u == "rad" else ("mm", 1000.0) if u == "m" else (u, 1.0))
            for cid, u in zip(cs.ids(), cs.units, strict=True)}


# ------------------------------------------------------------------------------ (a) dynamic MRI


def _lsq_spline(x: np.ndarray, y: np.ndarray, interior: int = 2):
    """Cubic least-squares spline y(x) per column (``interior`` knots at quantiles of x)."""
    from scipy.interpolate import make_lsq_spline

    ok = np.all(np.isfinite(y), axis=1) & np.isfinite(x)
    xs, ys = x[ok], y[ok]
    o = np.argsort(xs)
    xs, ys = xs[o], ys[o]
    if xs.size < 6:
        raise ReadySimError(f"spline knee: {xs.size} settled frames, expected >= 6")
    # distinct abscissae (loading and unloading frames at the same flexion): small jitter-free merge
    xu, inv = np.unique(np.round(xs, 6), return_inverse=True)
    yu = np.array([ys[inv == k].mean(axis=0) for k in range(xu.size)])
    q = np.quantile(xu, np.linspace(0, 1, interior + 2)[1:-1])
    t = np.r_[[xu[0]] * 4, q, [xu[-1]] * 4]
    try:
        spl = make_lsq_spline(xu, yu, t, k=3)
    except (ValueError, np.linalg.LinAlgError):
        c = [np.polyfit(xu, yu[:, j], 3) for j in range(yu.shape[1])]
        return lambda z: np.column_stack([np.polyval(cj, np.clip(z, xu[0], xu[-1])) for cj in c])
    return lambda z: spl(np.clip(z, xu[0], xu[-1]))


def case_dmri(pkg: Any, data_dir: str | Path, step: int = 3) -> RealCase:
    """Case (a) on every ``step``-th frame of both dynamic-MRI conditions."""
    from readysim_mj.knee.experiments import dynamic_mri

    res = {}
    for c in ("passive", "inertia"):
        from readysim_mj.knee.experiments import measured_dmri

        n = len(measured_dmri(data_dir, c)["knee_flex_r"])
        res[c] = dynamic_mri(pkg, data_dir, c, frames=range(0, n, max(1, int(step))))
    names = res["passive"].names
    idx = [names.index(c) for c in TF_SECONDARY]
    meas = np.vstack([res[c].measured[:, idx] for c in res])
    settled = np.vstack([res[c].predicted[:, idx] for c in res])
    flex = np.concatenate([np.radians(res[c].flexion_deg) for c in res])
    cond = np.concatenate([np.full(len(res[c].flexion_deg), c) for c in res])
    conv = np.concatenate([res[c].converged for c in res])
    spline = _lsq_spline(flex[cond == "passive"], settled[cond == "passive"])
    base_vals = spline(flex)
    t = np.arange(len(flex), dtype=float)
    rot_sd, tr_sd = DMRI_NOISE
    m = _kin_set("kinematics", TF_SECONDARY, meas, rot_sd, tr_sd, True)
    b = _kin_set("kinematics", TF_SECONDARY, base_vals, rot_sd, tr_sd, False)
    measured = Measurement(t, {"kinematics": m}, {"condition": cond, "flexion": flex})
    base = {"kinematics": b}
    inputs = TableInputs(base, {"flexion": flex - float(np.mean(flex))})
    bounds = [np.radians(10.0) if _rot(c) else 0.01 for c in TF_SECONDARY]
    effects = (
        switch_effect("knee_deformability", "knee_deformability",
                      "Secondary knee DOFs settled per frame by ligaments and cartilage contact under "
                      "the condition's loads (inertia: the protocol's tibial load and the quadriceps "
                      "force balancing it) instead of following the passive spline of flexion.",
                      base, {"kinematics": settled}),
        offset_effect("mri_registration", "marker_misplacement",
                      "Constant offset per DOF between the MRI-segmented bone frames and the model's "
                      "knee frames (a registration error, the kinematics-level misplacement).",
                      base, "kinematics", bounds),
        covariate_effect("spline_shape", "knee_deformability",
                         "Spline shape error: the secondary DOFs drift in proportion to flexion "
                         "(per DOF, per rad of flexion about the mean).",
                         base, "kinematics", "flexion", [2 * x for x in bounds]),
    )
    train, test = cond == "passive", cond == "inertia"
    windows = {"all": np.ones(len(t), bool), **label_windows(cond, "condition_"),
               **bin_windows(flex, np.radians([0, 15, 30, 45, 60]), "flex", float(np.degrees(1.0)))}
    counts = {"frames_train": int(train.sum()), "frames_test": int(test.sum()), "conditions": 2,
              "train_conditions": ["passive"], "test_conditions": ["inertia"],
              "settled_converged_frames": int(conv.sum()), "frame_step": int(step)}
    notes = ("baseline: cubic least-squares spline (2 interior knots) of the model's passive settled "
             "path vs flexion; flexion is the measured one",
             f"noise assumed: {np.degrees(rot_sd):.1f} deg, {tr_sd * 1e3:.1f} mm (dynamic MRI)",
             "pf_* left out: the MRI patella frame does not match the model's yet (knee-dmri check)")
    return RealCase("a_lenhart2015_dynamic_mri", measured, inputs, effects, train, test, windows,
                    _units(m), counts, notes)


# ------------------------------------------------------------------------------ (b) fluoroscopy

FLUORO_MODES = (("knee_spline_walker1988", "spline", "walker1988",
                 "Secondary DOFs prescribed by Walker 1988 splines of flexion (IK fits flexion only)."),
                ("knee_spline_hssr", "spline", "hssr",
                 "Secondary DOFs prescribed by the HSSR splines of flexion (Table 5.2)."),
                ("knee_rotations_walker1988", "rotations", "walker1988",
                 "Knee rotations from markers, translations from Walker 1988 splines."))


def case_fluoro(pkg: Any, data_dir: str | Path, trials: Sequence[str] = ("og3", "og4", "og5", "og6"),
                train_trials: Sequence[str] = ("og3", "og4"), model: str = "DM",
                modes: Sequence[tuple[str, str, str, str]] = FLUORO_MODES, workers: int = 1) -> RealCase:
    """Case (b): free 6-DOF knee IK per trial vs fluoroscopy, switches = the other knee modes."""
    from readysim_mj.ik.accuracy import DOFS, GaitTrial, gait_trial_accuracy, read_knee_reference

    root = Path(data_dir) / "grand_challenge_DM"
    fl = root / "fluoroscopy" / "Fluoroscopic Gait Data.sto"
    if not fl.is_file():
        raise DataMissingError(f"case (b) needs {fl}")
    ref = read_knee_reference(fl, label="fluoroscopy")
    run_modes = (("free", "free", "walker1988"),) + tuple((m[0], m[1], m[2]) for m in modes)
    meas, pred, lab, pct = [], {m[0]: [] for m in run_modes}, [], []
    rms = {}
    for tn in trials:
        base = f"{model}_ngait_{tn}"
        ma = root / "motion_analysis"
        tr = GaitTrial(tn, ma / f"{base}_new.trc", ma / f"{base}_grf.sto", ma / f"{base}_external_loads.xml")
        for p in (tr.trc, tr.grf, tr.external_loads):
            if not p.is_file():
                raise DataMissingError(f"case (b) needs {p}")
        acc = gait_trial_accuracy(pkg, tr, ref, run_modes, workers=workers)
        for k in acc.kinematics:
            pred[k.label].append(k.values[:, [k.dofs.index(d) for d in DOFS]])
        p0 = acc.kinematics[0].percent
        meas.append(np.column_stack([np.interp(p0, ref.percent, ref.dof(d)) for d in DOFS]))
        lab += [tn] * len(p0)
        pct.append(p0)
        rms[tn] = acc.marker_rms
    lab_a = np.array(lab)
    M = np.vstack(meas)
    t = np.arange(M.shape[0], dtype=float)
    rot_sd, tr_sd = FLUORO_NOISE
    m = _kin_set("kinematics", DOFS, M, rot_sd, tr_sd, True)
    base_vals = np.vstack(pred["free"])
    b = _kin_set("kinematics", DOFS, base_vals, rot_sd, tr_sd, False)
    base = {"kinematics": b}
    fe_est = base_vals[:, 0]
    measured = Measurement(t, {"kinematics": m}, {"trial": lab_a, "percent": np.concatenate(pct)})
    inputs = TableInputs(base, {"flexion": fe_est - float(np.mean(fe_est))})
    bounds = [np.radians(30.0) if d in ("FE", "VV", "IE") else 0.08 for d in DOFS]
    effects = tuple(switch_effect(name, "knee_deformability", desc, base,
                                  {"kinematics": np.vstack(pred[name])}) for name, _, _, desc in modes)
    effects += (
        offset_effect("frame_registration", "marker_misplacement",
                      "Constant offset per DOF between the implant's fluoroscopy frames and the model's "
                      "knee frames (and any constant marker misplacement it stands for).",
                      base, "kinematics", bounds),
        covariate_effect("soft_tissue_artefact", "soft_tissue_artefact",
                         "Thigh and shank skin markers sliding with knee flexion: an error per DOF "
                         "proportional to the estimated flexion (about its mean).",
                         base, "kinematics", "flexion", bounds),
    )
    train = np.isin(lab_a, list(train_trials))
    test = ~train
    windows = {"all": np.ones(len(t), bool), **label_windows(lab_a, "trial_"),
               **bin_windows(M[:, 0], np.radians([-10, 10, 30, 50, 80]), "flex", float(np.degrees(1.0)))}
    ph = np.concatenate(pct)
    windows.update({"stance": ph < 60, "swing": ph >= 60})
    counts = {"frames_train": int(train.sum()), "frames_test": int(test.sum()),
              "trials_train": list(train_trials), "trials_test": [x for x in trials if x not in train_trials],
              "samples_per_trial": 101, "ik_runs": len(trials) * len(run_modes)}
    notes = ("baseline: 'free' knee mode (all 6 knee DOFs from markers), each trial's first right gait cycle "
             "time-normalised to 101 samples against the fluoroscopic gait cycle",
             f"noise assumed: {np.degrees(rot_sd):.1f} deg, {tr_sd * 1e3:.1f} mm (fluoroscopy)",
             "samples within a cycle are correlated: the t statistics (5-sample blocks) are optimistic",
             "marker RMS per trial and mode (mm): " + "; ".join(
                 f"{k}: " + ", ".join(f"{a} {v * 1e3:.1f}" for a, v in d.items()) for k, d in rms.items()))
    return RealCase("b_dm_marker_vs_fluoroscopy", measured, inputs, effects, train, test, windows,
                    _units(m), counts, notes)


# ------------------------------------------------------------------------------ (c) eTibia


def _part(d: Any, part: str) -> np.ndarray:
    if not isinstance(d, Mapping):
        raise ModelError("eTibia trial: expected predicted/measured as {part: (101,) N}")
    for k in (part, f"tf_{part}", f"{part}_n", f"tf_{part}_n"):
        if k in d:
            return np.asarray(d[k], float).ravel()
    raise ModelError(f"eTibia trial: no {part!r} force among {', '.join(map(str, d))}")


def case_etibia(data_dir: str | Path, trials: Sequence[str] = ("og3", "og4", "og5", "og6"),
                train_trials: Sequence[str] = ("og3", "og4"), etibia_trials: Any = None,
                **kwargs: Any) -> RealCase:
    """Case (c): rigid-knee SO tibiofemoral force vs eTibia (``etibia_trials``: the function,
    default :func:`readysim_mj.so.etibia.etibia_trials`, called with ``kwargs``)."""
    if etibia_trials is None:
        try:
            from readysim_mj.so.etibia import etibia_trials
        except ImportError:
            raise DataMissingError("case (c) needs readysim_mj.so.etibia.etibia_trials (not in this "
                                   "build)") from None
    ets = etibia_trials(data_dir, trials=tuple(trials), mode="rigid", **kwargs)
    cols = ("total", "medial", "lateral")
    P, M, G, lab, pct = [], [], [], [], []
    conv = {}
    for tr in ets:
        pr = np.column_stack([_part(tr.predicted, c) for c in cols])
        ms = np.column_stack([_part(tr.measured, c) for c in cols])
        gv = getattr(tr, "grf_vertical", None)
        gv = np.asarray(gv, float).ravel() if gv is not None else np.linalg.norm(np.asarray(tr.grf, float), axis=1)
        P.append(pr)
        M.append(ms)
        G.append(gv)
        lab += [str(tr.name)] * len(pr)
        pc = getattr(tr, "pct", None)
        pct.append(np.asarray(pc, float) if pc is not None else np.linspace(0, 100, len(pr)))
        conv[str(tr.name)] = float(getattr(tr, "converged_fraction", np.nan))
    lab_a = np.array(lab)
    Pm, Mm, Gm = np.vstack(P), np.vstack(M), np.concatenate(G)
    t = np.arange(len(lab_a), dtype=float)
    noise = np.full(3, ETIBIA_NOISE_N)
    m = ChannelSet("contact", cols, ("N",) * 3, Mm, noise)
    b = ChannelSet("contact", cols, ("N",) * 3, Pm, np.full(3, np.nan))
    base = {"contact": b}
    measured = Measurement(t, {"contact": m}, {"trial": lab_a, "percent": np.concatenate(pct)})
    bw = float(np.nanmax(Gm)) if np.isfinite(Gm).any() else 1000.0
    n = len(t)
    per_condyle = np.zeros((n, 3, 2))
    per_condyle[:, [0, 1], 0] = 1.0  # medial part adds to total and medial
    per_condyle[:, [0, 2], 1] = 1.0  # lateral part adds to total and lateral
    share = np.zeros((n, 3, 1))
    share[:, 1, 0], share[:, 2, 0] = Pm[:, 0], -Pm[:, 0]
    inputs = TableInputs(base, {"grf": Gm})
    effects = (
        gain_effect("muscle_force_scale", "muscle_strength",
                    "Muscle forces (hence the contact force) off by a factor: strength and "
                    "co-contraction of the knee-crossing muscles differ from the minimum-effort SO.",
                    base, "contact", (-0.7, 1.0)),
        linear_effect("coactivation_floor", "coactivation_floor",
                      "Antagonist co-activation: a compressive force per condyle the minimum-effort "
                      "SO leaves out, constant over the cycle (adds to the total).",
                      base, "contact", per_condyle,
                      (Param("medial", -bw, bw, 0.0, "N"), Param("lateral", -bw, bw, 0.0, "N"))),
        linear_effect("condylar_load_share", "cartilage_stiffness",
                      "Medial/lateral load split off (frontal alignment, condylar contact location or "
                      "cartilage stiffness): a share s of the predicted total moved from lateral to "
                      "medial, the total unchanged.", base, "contact", share,
                      (Param("medial_share_shift", -0.5, 0.5, 0.0),), ("contact:medial", "contact:lateral")),
        linear_effect("grf_weight_error", "segment_mass_inertia",
                      "A body-weight / ground-reaction error: a force per condyle proportional to the "
                      "right foot's vertical GRF (adds to the total).", base, "contact",
                      per_condyle * Gm[:, None, None],
                      (Param("medial", -1.0, 1.0, 0.0, "N/N"), Param("lateral", -1.0, 1.0, 0.0, "N/N"))),
    )
    train = np.isin(lab_a, list(train_trials))
    test = ~train
    ph = np.concatenate(pct)
    windows = {"all": np.ones(len(t), bool), **label_windows(lab_a, "trial_"),
               "first_peak": (ph >= 10) & (ph < 35), "midstance": (ph >= 35) & (ph < 50),
               "second_peak": (ph >= 50) & (ph < 65), "swing": ph >= 65}
    counts = {"frames_train": int(train.sum()), "frames_test": int(test.sum()),
              "trials_train": list(train_trials), "trials_test": [x for x in trials if x not in train_trials],
              "samples_per_trial": int(len(t) // max(len(ets), 1))}
    notes = (f"noise assumed: {ETIBIA_NOISE_N:.0f} N per eTibia channel",
             "SO converged fraction per trial: " + ", ".join(f"{k} {v:.2f}" for k, v in conv.items()))
    return RealCase("c_dm_rigid_so_vs_etibia", measured, inputs, effects, train, test, windows,
                    {f"contact:{c}": ("N", 1.0) for c in cols}, counts, notes)


# ------------------------------------------------------------------------------ run


def run_case(case: RealCase, top: int = 5) -> tuple[dict[str, Any], Any]:
    """Diagnose ``case``; return (summary, Diagnosis)."""
    from readysim_mj.gap.attribution import diagnose
    from readysim_mj.gap.report import summary_sentences

    diag = diagnose(case.inputs, case.measured, case.train, case.test, effects=case.effects,
                    runner=table_runner, max_fit=len(case.effects), max_select=len(case.effects))
    paired = pair(case.measured, diag.baseline.channels)
    cells = [c for c in gap_map(case.measured.time, paired, case.windows) if c.window != "all"]
    tops = []
    for c in rank_cells(cells, top):
        u, k = case.units.get(c.channel, ("", 1.0))
        tops.append({"channel": c.channel, "window": c.window, "frames": c.n, "excess": c.excess,
                     "rmse": c.rmse * k, "bias": c.bias * k, "unit": u, "nrmse_noise": c.nrmse_noise,
                     "nrmse_excursion": c.nrmse_excursion})
    ranking = [{"effects": "+".join(f.effects), "shrink": f.shrink, "t": f.t_stat, "claimed": f.claimed,
                "heldout_before": f.heldout_before, "heldout_after": f.heldout_after,
                "params": {n: float(v) for n, v in zip(f.param_names, f.params, strict=True)}}
               for f in diag.ranking]
    best = diag.selected or (diag.ranking[0] if diag.ranking else None)
    summary = {
        "case": case.name, "status": "run", **case.counts,
        "baseline_gap_heldout": diag.baseline_gap_test,
        "top_places": tops, "ranking": ranking,
        "best": "+".join(best.effects) if best else None,
        "best_claimed": bool(diag.selected is not None),
        "best_heldout_shrink": best.shrink if best else 0.0,
        "best_shrink_by_channel": best.shrink_by_channel if best else {},
        "confusable": diag.confusable, "sentences": summary_sentences(diag),
        "notes": list(case.notes) + diag.notes, "seconds": diag.seconds,
    }
    return summary, diag
