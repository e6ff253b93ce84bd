"""Reproduction experiments: our comparable number for each dissertation record we can compute.

Each experiment maps record ids to our value (in the record's printed unit). Sources today:
the built-in default model (Table 3.1 muscle parameters, model S1) and a pipeline run folder
(``summary.json``, ``state.json``, ``trials/*/knee_loads.csv``: run times, IK marker RMSE,
TF contact in BW). Records no experiment covers are listed with the reason.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import FormatError, MissingFileError
from readysim_mj.reference.records import Record, Value, load_records

# dissertation muscle name -> default-model muscle name (right leg)
TABLE3_1_MUSCLES: dict[str, str] = {
    "rectus_femoris": "recfem_r",
    "vastus_medialis_i": "vasmed_i_r",
    "vastus_medialis_m": "vasmed_m_r",
    "vastus_medialis_s": "vasmed_s_r",
    "vastus_lateralis_i": "vaslat_i_r",
    "vastus_lateralis_s": "vaslat_s_r",
    "vastus_intermedius": "vasint_r",
    "biceps_femoris_long": "bflh_r",
    "biceps_femoris_short": "bfsh_r",
    "semimembranosus": "semimem_r",
    "semitendinosus": "semiten_r",
    "gastrocnemius_medial": "gasmed_r",
    "gastrocnemius_lateral": "gaslat_r",
}
# Table 3.1 field -> (meta key, factor from SI to the printed unit)
TABLE3_1_FIELDS: dict[str, tuple[str, float]] = {
    "F0": ("max_isometric_force", 1.0),
    "Lopt": ("optimal_fiber_length", 1e3),
    "Lts": ("tendon_slack_length", 1e3),
    "pennation": ("pennation_angle_at_optimal", 180.0 / math.pi),
}
# dissertation run time (record) and how many time points it covered
SO_RUNTIME = ("ch4.runtime.total", 13)
IK_RUNTIME = ("ch6.runtime.ik", 36)
RUNTIME_STAGE: dict[str, tuple[str, str]] = {  # record -> (stage, time-points record/count)
    "ch4.runtime.total": ("so", "13"),
    "ch6.runtime.ik": ("ik", "36"),
    "ch6.runtime.so": ("so", "36"),
    "ch6.runtime.total": ("ik+so", "36"),
    "ch6.runtime.ik_plus_so": ("ik|so", "36"),
}


@dataclass(frozen=True)
class Reproduction:
    """One record with our number beside it.

    abaqus / ours: in the record's printed ``unit`` (ours may be a tuple matching abaqus);
    difference: ours - abaqus (scalar records), or the distance outside a (lo, hi) range
    (0 inside); holds: the qualitative finding holds (None when the record is not a finding
    or none is checked); wall_s: our experiment's wall time (s); abaqus_runtime_s: the
    dissertation's run time for the same work where given.
    """

    record_id: str
    quantity: str
    unit: str
    abaqus: Value
    ours: float | tuple[float, ...]
    difference: float | None
    holds: bool | None
    wall_s: float
    abaqus_runtime_s: float | None = None
    note: str = ""
    echo: bool = False  # a model input our model holds by construction, not an output of ours


@dataclass(frozen=True)
class NotReproduced:
    record_id: str
    quantity: str
    reason: str


@dataclass(frozen=True)
class ReproductionSet:
    reproduced: tuple[Reproduction, ...]
    missing: tuple[NotReproduced, ...]
    speedups: dict[str, float]  # speedup_vs_abaqus_so / _ik (dissertation s per time point / ours)
    sources: dict[str, str]

    @property
    def findings(self) -> tuple[Reproduction, ...]:
        return tuple(r for r in self.reproduced if r.holds is not None)

    @property
    def computed(self) -> tuple[Reproduction, ...]:
        """Records with a number an experiment of ours produced (parameter echoes excluded)."""
        return tuple(r for r in self.reproduced if not r.echo)


def difference(abaqus: Value, ours: float | tuple[float, ...]) -> float | None:
    """ours - abaqus for scalars; for a (lo, hi) record range, distance of ours outside it."""
    if abaqus is None:
        return None
    if isinstance(abaqus, tuple):
        if isinstance(ours, tuple) and len(ours) == len(abaqus):
            return float(max(abs(o - a) for o, a in zip(ours, abaqus, strict=True)))
        if len(abaqus) == 2 and not isinstance(ours, tuple):
            lo, hi = min(abaqus), max(abaqus)
            return float(ours - hi if ours > hi else (ours - lo if ours < lo else 0.0))
        return None
    if isinstance(ours, tuple):
        return None
    return float(ours - abaqus)


# ---------------------------------------------------------------- experiments

Experiment = Callable[[dict[str, Record], "RunFolder | None"], list[Reproduction]]


def table3_1_parameters(recs: dict[str, Record], run: RunFolder | None = None) -> list[Reproduction]:
    """Table 3.1 muscle parameters as the default model holds them (model S1).

    S2 records are reproduced only where the dissertation shares the value between models
    (condition ``shared_by_models``); S2's own tendon slack lengths are not in our model.
    """
    from readysim_mj.mjcf.default_model import load_default

    t0 = time.perf_counter()
    meta = {m["name"]: m for m in load_default().meta["muscles"]}
    wall = time.perf_counter() - t0
    out = []
    for rid, r in recs.items():
        parts = rid.split(".")
        if len(parts) != 5 or parts[:2] != ["ch3", "table3_1"]:
            continue
        _, _, model, muscle, fld = parts
        if muscle not in TABLE3_1_MUSCLES or fld not in TABLE3_1_FIELDS or r.value is None:
            continue
        if model != "S1" and not r.condition.get("shared_by_models"):
            continue
        m = meta.get(TABLE3_1_MUSCLES[muscle])
        if m is None:
            continue
        key, f = TABLE3_1_FIELDS[fld]
        ours = round(float(m[key]) * f, 6)
        out.append(Reproduction(rid, r.quantity, r.unit, r.value, ours, difference(r.value, ours),
                                None, wall, None, f"default model {m['name']}.{key}", echo=True))
    return out


@dataclass(frozen=True)
class RunFolder:
    """What a pipeline run folder says: stage seconds, trials summary, knee loads per trial."""

    path: Path
    stage_s: dict[str, float]
    trials: tuple[dict[str, Any], ...]
    contact_bw: dict[str, tuple[np.ndarray, np.ndarray]]  # trial -> (time s, |F| BW)


def read_run_folder(path: str | Path) -> RunFolder:
    """Read ``summary.json``, ``state.json`` and ``trials/*/knee_loads.csv`` of a pipeline run."""
    from readysim_mj.io.table import read_csv_table

    p = Path(path)
    for name in ("summary.json", "state.json"):
        if not (p / name).is_file():
            raise MissingFileError(f"pipeline run folder has no {name} (expected a folder "
                                   "written by `readysim-mj run`)", p / name)
    try:
        summary = json.loads((p / "summary.json").read_text())
        state = json.loads((p / "state.json").read_text())
        trials = tuple(summary["trials"])
        stage_s = {k: float(v["s"]) for k, v in state["stages"].items() if "s" in v}
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise FormatError(f"unreadable run summary/state ({e}); expected the pipeline's JSON", p) from e
    contact = {}
    for t in trials:
        f = p / "trials" / str(t.get("trial")) / "knee_loads.csv"
        if f.is_file():
            tab = read_csv_table(f)
            # the rigid SO's TF joint reaction where the run has one, else the knee pair's |F|
            for col in ("tf_reaction_total_BW", "knee_contact_magnitude_BW"):
                if tab.has_column(col):
                    contact[str(t["trial"])] = (tab.time, tab.column(col))
                    break
    return RunFolder(p, stage_s, trials, contact)


def per_frame_seconds(run: RunFolder, stage: str) -> float | None:
    """Seconds per frame of stage ``ik`` or ``so`` summed over trials (None if absent)."""
    s = n = 0.0
    for t in run.trials:
        key = f"{stage}/{t.get('trial')}"
        if key in run.stage_s and t.get("frames"):
            s += run.stage_s[key]
            n += float(t["frames"])
    return s / n if n > 0 else None


def _count_peaks(y: np.ndarray, prominence: float) -> int:
    """Local maxima standing ``prominence`` above the lower of the minima on either side."""
    from scipy.signal import find_peaks

    return int(len(find_peaks(np.asarray(y, float), prominence=prominence)[0]))


def run_experiments(recs: dict[str, Record], run: RunFolder | None) -> list[Reproduction]:
    """Run times, IK marker RMSE, gait TF contact (BW) and its shape from a pipeline run."""
    if run is None:
        return []
    out: list[Reproduction] = []
    per = {st: per_frame_seconds(run, st) for st in ("ik", "so")}
    for rid, (stage, npts) in RUNTIME_STAGE.items():
        r = recs.get(rid)
        if r is None or r.value is None:
            continue
        n = int(npts)
        if stage in ("ik", "so"):
            if per[stage] is None:
                continue
            ours: float | tuple[float, ...] = per[stage] * n / 3600.0
        elif stage == "ik+so":
            if per["ik"] is None or per["so"] is None:
                continue
            ours = (per["ik"] + per["so"]) * n / 3600.0
        else:
            if per["ik"] is None or per["so"] is None:
                continue
            ours = (per["ik"] * n / 3600.0, per["so"] * n / 3600.0)
        if r.unit != "h":
            continue
        tot = sum(ours) if isinstance(ours, tuple) else ours
        out.append(Reproduction(rid, r.quantity, r.unit, r.value, ours, difference(r.value, ours),
                                None, tot * 3600.0, sum(r.values) * 3600.0,
                                f"our {stage} s/frame x {n} time points"))
    rms = [float(t["ik_rms_mm"]) for t in run.trials if t.get("ik_rms_mm") is not None]
    ik_wall = sum(run.stage_s.get(f"ik/{t.get('trial')}", 0.0) for t in run.trials)
    if rms:
        lo, hi = min(rms), max(rms)
        for rid in ("ch6.ik.marker_rmse_range", "ch6.finding.ik_rmse_success"):
            r = recs.get(rid)
            if r is None or len(r.values) != 2:
                continue
            a, b = min(r.values), max(r.values)
            holds = (a <= lo and hi <= b) if r.kind == "finding" else None
            out.append(Reproduction(rid, r.quantity, r.unit, r.value, (lo, hi),
                                    max(0.0, hi - b) + max(0.0, a - lo), holds, ik_wall, None,
                                    "RMS marker error per trial (summary.json ik_rms_mm); "
                                    "other subject/trials than the dissertation's"))
    # the TF force (the rigid SO's joint reaction, or the TF pairs); older run folders: any pair's peak
    tf = (t.get("peak_tf_BW", t.get("peak_contact_BW")) for t in run.trials)
    peaks = [float(v) for v in tf if v is not None and np.isfinite(v)]
    knee_wall = sum(run.stage_s.get(f"knee/{t.get('trial')}", 0.0) for t in run.trials)
    if peaks:
        for rid in ("ch4.S1.gait.tf_contact.peak", "ch4.S2.gait.tf_contact.peak",
                    "ch6.subject1.gait.tf_contact.peak", "ch6.subject2.gait.tf_contact.peak"):
            r = recs.get(rid)
            if r is None or r.value is None or isinstance(r.value, tuple) or r.unit != "%BW":
                continue
            ours = 100.0 * max(peaks)
            out.append(Reproduction(rid, r.quantity, r.unit, r.value, ours,
                                    difference(r.value, ours), None, knee_wall, None,
                                    "peak TF force over our gait trials (the rigid SO's joint "
                                    "reaction; older run folders: the knee pair's |F|)"))
    r = recs.get("ch6.finding.gait_tf_two_peaks")
    if r is not None and run.contact_bw:
        t, y = next(iter(run.contact_bw.values()))
        n = _count_peaks(y, prominence=0.1 * float(np.nanmax(y) - np.nanmin(y)))
        out.append(Reproduction(r.id, r.quantity, r.unit, r.value, float(n), None, n == 2,
                                knee_wall, None, "prominent peaks (10 % of range) of our TF "
                                "contact magnitude over the first gait trial"))
    return out


# ---------------------------------------------------------------- check results

@dataclass(frozen=True)
class ResultsFolder:
    """JSON documents written by ``readysim-mj validate|bench NAME --json FILE`` in one folder,
    by check name (benchmarks as ``bench:NAME``; a check whose metrics name a ``model`` also as
    ``NAME@MODEL``, one whose metrics name a ``variant`` (another protocol) only as
    ``NAME@VARIANT``); the newest file wins for a repeated name."""

    path: Path
    docs: dict[str, dict[str, Any]]

    def metric(self, check: str, name: str) -> float | None:
        v = self.docs.get(check, {}).get("metrics", {}).get(name)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            return None
        return float(v)

    def flag(self, check: str, name: str) -> bool | None:
        v = self.docs.get(check, {}).get("metrics", {}).get(name)
        return v if isinstance(v, bool) else None

    def table(self, check: str, name: str) -> list[dict[str, Any]]:
        t = self.docs.get(check, {}).get("tables", {}).get(name)
        return list(t) if isinstance(t, list) else []

    def source(self, check: str) -> str:
        return f"validate {check} ({self.docs[check].get('_file', '?')})"


def read_results_folder(path: str | Path) -> ResultsFolder:
    """Every ``*.json`` check document in ``path`` (files that are not check documents are
    skipped; a check document that cannot be parsed is an error naming the file)."""
    p = Path(path)
    if not p.is_dir():
        raise MissingFileError("results folder not found (expected a folder of "
                               "`readysim-mj validate NAME --json FILE` outputs)", p)
    docs: dict[str, dict[str, Any]] = {}
    for f in sorted(p.glob("*.json"), key=lambda q: q.stat().st_mtime):
        try:
            doc = json.loads(f.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise FormatError(f"unreadable check result ({e}); expected the JSON written by "
                              "`readysim-mj validate NAME --json FILE`", f) from e
        if not (isinstance(doc, dict) and isinstance(doc.get("name"), str)
                and isinstance(doc.get("metrics"), dict)):
            continue
        doc["_file"] = f.name
        key = doc["name"] if doc.get("kind", "validate") == "validate" else f"bench:{doc['name']}"
        variant = doc["metrics"].get("variant")
        if isinstance(variant, str):  # a check run with another protocol: kept apart
            docs[f"{key}@{variant}"] = doc
            continue
        docs[key] = doc
        model = doc["metrics"].get("model")
        if isinstance(model, str):  # checks run per model (strength) are also kept per model
            docs[f"{key}@{model}"] = doc
    return ResultsFolder(p, docs)


ResultExperiment = Callable[[dict[str, Record], ResultsFolder], list[Reproduction]]

# dissertation knee model (ch5) -> our IK knee mode in `validate ik-fluoro`
CH5_MODES: dict[str, str] = {"6DOF": "free", "3DOF": "rotH", "1DOFSP": "splH"}


def _rep(r: Record, ours: float | tuple[float, ...], holds: bool | None, note: str,
         wall: float = 0.0) -> Reproduction:
    return Reproduction(r.id, r.quantity, r.unit, r.value, ours,
                        None if r.kind == "finding" else difference(r.value, ours),
                        holds, wall, None, note)


def ch5_knee_kinematics(recs: dict[str, Record], res: ResultsFolder) -> list[Reproduction]:
    """Chapter 5 from ``validate ik-fluoro`` (DM, gait og3-og6 vs fluoroscopy).

    Our subject DM is new to the Table 5.2 splines (as the dissertation's test cohort) and the
    only activity is gait: Table 5.1 GAIT cells (training cohort) and Table 5.3 GAIT cells
    (test cohort) get our mean normalised RMSE over the four trials; 6DOF = free markers,
    3DOF = rotations from markers + translations by the Table 5.2 polynomials, 1DOFSP =
    flexion from markers + all secondary DOFs by the Table 5.2 polynomials. Translations are
    compared with each mode's mean offset removed (implant and model knee origins differ).
    """
    if "ik-fluoro" not in res.docs:
        return []
    wall = res.metric("ik-fluoro", "wall_s") or 0.0
    src = res.source("ik-fluoro")

    def nr(model: str, dof: str) -> float | None:
        # translations: the implant's and the model's knee origins differ, so each mode's
        # mean offset is removed (the check's nrmse_centred); rotations as measured
        suffix = "_centred" if dof in ("AP", "SI", "ML") else ""
        return res.metric("ik-fluoro", f"mean_{CH5_MODES[model]}_{dof}_nrmse{suffix}")

    out: list[Reproduction] = []
    for rid, r in recs.items():
        parts = rid.split(".")
        if len(parts) == 5 and parts[:2] in (["ch5", "table5_1"], ["ch5", "table5_3"]) \
                and parts[4] == "GAIT" and parts[2] in CH5_MODES:
            v = nr(parts[2], parts[3])
            if v is not None:
                raw = res.metric("ik-fluoro", f"mean_{CH5_MODES[parts[2]]}_{parts[3]}_nrmse")
                off = (f", mean offset removed (with it: {raw:.3g})" if raw is not None else
                       ", mean offset removed") if parts[3] in ("AP", "SI", "ML") else ""
                out.append(_rep(r, v, None, f"DM gait og3-og6, mode {CH5_MODES[parts[2]]}{off}; {src}",
                                wall))
    markers = ("6DOF", "3DOF", "1DOFSP")
    vals = {(m, d): nr(m, d) for m in markers for d in ("FE", "VV", "IE", "AP", "SI", "ML")}
    if any(v is None for v in vals.values()):
        return out
    v = {k: float(x) for k, x in vals.items() if x is not None}
    finds = {
        "ch5.finding.splines_beat_6dof_ap_si": (
            (v["6DOF", "AP"], v["6DOF", "SI"], v["1DOFSP", "AP"], v["1DOFSP", "SI"]),
            v["1DOFSP", "AP"] < v["6DOF", "AP"] and v["1DOFSP", "SI"] < v["6DOF", "SI"]),
        "ch5.finding.fe_accurate": (
            max(v[m, "FE"] for m in markers), max(v[m, "FE"] for m in markers) <= 0.82),
        "ch5.finding.vv_markers_poor": (
            (v["3DOF", "VV"], v["6DOF", "VV"]), min(v["3DOF", "VV"], v["6DOF", "VV"]) > 1.0),
        "ch5.finding.6dof_best_ie": (
            tuple(v[m, "IE"] for m in markers), v["6DOF", "IE"] <= min(v[m, "IE"] for m in markers)),
        "ch5.finding.splines_limited_subject_specific": (
            (v["1DOFSP", "VV"], v["1DOFSP", "ML"]),
            min(v["1DOFSP", "VV"], v["1DOFSP", "ML"])
            > max(v["1DOFSP", "IE"], v["1DOFSP", "AP"], v["1DOFSP", "SI"])),
    }
    for rid, (ours, holds) in finds.items():
        if rid in recs:
            out.append(_rep(recs[rid], ours, bool(holds), f"DM gait, normalised RMSE; {src}", wall))
    return out


# chapter 3 muscle label (validate chapter3 metric suffix) -> the dissertation's muscle name
CH3_MUSCLES: dict[str, str] = {
    "RF": "rectus_femoris", "VM": "vastus_medialis", "VL": "vastus_lateralis",
    "VI": "vastus_intermedius", "SM": "semimembranosus", "ST": "semitendinosus",
    "BFL": "biceps_femoris_long", "BFS": "biceps_femoris_short",
}


CH3_MIN_CONVERGED = 0.75  # share of the angles whose deformable max-isometric state converged


def ch3_isometric(recs: dict[str, Record], res: ResultsFolder) -> list[Reproduction]:
    """Chapter 3 deformable vs prescribed knee from ``validate chapter3`` (lenhart2015 as the
    healthy knee, held against both of the dissertation's models S1 and S2); only when its
    deformable max-isometric states converged at CH3_MIN_CONVERGED of the angles in both
    tasks (an unconverged state's torque is no result)."""
    if "chapter3" not in res.docs:
        return []
    n_ang = res.metric("chapter3", "angles")
    conv = [res.metric("chapter3", f"converged_{t}_deformable") for t in ("extension", "flexion")]
    if not n_ang or None in conv or min(conv) < CH3_MIN_CONVERGED * n_ang:
        return []
    m = {k: res.metric("chapter3", k) for k in (
        "quad_ma_rms_change_mm", "ham_ma_rms_change_mm", "flex_torque_increase_pct",
        "ext_torque_change_pct", "tibia_ap_peak_mm", "tibia_ap_max_mm", "wall_s")}
    wall = m["wall_s"] or 0.0
    note = f"lenhart2015 knee; {res.source('chapter3')}"
    out: list[Reproduction] = []
    simple = {
        "ch3.isometric.quadriceps.mean_rms_moment_arm_change": "quad_ma_rms_change_mm",
        "ch3.isometric.hamstrings.mean_rms_moment_arm_change": "ham_ma_rms_change_mm",
        "ch3.deformable.S1.flexion.max_torque_change": "flex_torque_increase_pct",
        "ch3.deformable.S2.flexion.max_torque_change": "flex_torque_increase_pct",
        "ch3.tibial_ap.S1.flexion.peak": "tibia_ap_peak_mm",
        "ch3.tibial_ap.S2.flexion.peak": "tibia_ap_peak_mm",
    }
    for model in ("S1", "S2"):
        simple.update({
            f"ch3.deformable.{model}.extension.torque_change_60deg": "ext_torque_change_60deg_pct",
            f"ch3.deformable.{model}.extension.torque_rms_difference": "ext_torque_rms_diff_nm",
            f"ch3.deformable.{model}.flexion.torque_rms_difference": "flex_torque_rms_diff_nm",
            f"ch3.deformable.{model}.extension.muscle_force_change": "ext_muscle_force_change_pct",
            f"ch3.deformable.{model}.flexion.muscle_force_change": "flex_muscle_force_change_pct",
            f"ch3.deformable.{model}.flexion.torque_change_30deg": "flex_torque_change_30deg_pct",
            f"ch3.tibial_ap.{model}.extension.peak": "tibia_ap_ext_peak_mm",
        })
        for label, muscle in CH3_MUSCLES.items():
            simple[f"ch3.table3_2.{model}.{muscle}.rms_moment_arm_change"] = f"ma_rms_change_mm_{label}"
            simple[f"ch3.isometric.{model}.{muscle}.peak_moment_arm"] = f"ma_active_peak_mm_{label}"
            simple[f"ch3.passive.{model}.{muscle}.peak_moment_arm"] = f"ma_passive_peak_mm_{label}"
    for rid, key in simple.items():
        v = m[key] if key in m else res.metric("chapter3", key)
        if rid in recs and v is not None:
            extra = "; peak over the protocol's angles" if "peak_moment_arm" in rid else ""
            out.append(_rep(recs[rid], float(v), None, note + extra, wall))
    # the group's mean RMS change as % of its muscles' mean passive peak moment arm (3.4.3; the
    # text's 6.7 % follows from its quadriceps peaks, its hamstrings' 28.0 % from neither set)
    for group, labels, key in (("quadriceps", ("RF", "VM", "VL", "VI"), "quad_ma_rms_change_mm"),
                               ("hamstrings", ("SM", "ST", "BFL", "BFS"), "ham_ma_rms_change_mm")):
        peaks = [res.metric("chapter3", f"ma_passive_peak_mm_{lb}") for lb in labels]
        rid = f"ch3.isometric.{group}.mean_rms_moment_arm_change_pct"
        if rid in recs and m[key] is not None and None not in peaks:
            out.append(_rep(recs[rid], 100.0 * m[key] / float(np.mean(peaks)), None,
                            note + "; % of the mean passive peak moment arm of the group", wall))
    q, h, fl, ex = (m["quad_ma_rms_change_mm"], m["ham_ma_rms_change_mm"],
                    m["flex_torque_increase_pct"], m["ext_torque_change_pct"])
    f = recs.get("ch3.finding.hamstring_moment_arms_change_more")
    if f is not None and q is not None and h is not None:
        out.append(_rep(f, (h, q), h > q, note, wall))
    f = recs.get("ch3.finding.deformable_raises_flexion_torque")
    if f is not None and fl is not None and ex is not None:
        out.append(_rep(f, fl, fl > 0 and abs(ex) <= 1.0, note + "; holds: flexion up, "
                        "extension within 1 %", wall))
    f = recs.get("ch3.finding.extension_torque_similar")
    if f is not None and ex is not None:
        out.append(_rep(f, ex, abs(ex) <= 1.0, note + "; holds: |change| <= 1 %", wall))
    f = recs.get("ch3.finding.posterior_tibial_translation_flexion")
    frac = res.metric("chapter3", "tibia_ap_flex_posterior_fraction")
    worst = m["tibia_ap_max_mm"] if m["tibia_ap_max_mm"] is not None else m["tibia_ap_peak_mm"]
    if f is not None and frac is not None:
        out.append(_rep(f, frac, frac >= 1.0, note + "; ours: the fraction of angles with a "
                        "posterior tibial translation in isometric flexion (holds at 1)", wall))
    elif f is not None and worst is not None:
        out.append(_rep(f, worst, worst < 0.0, note + "; ours: the most anterior tibial "
                        "translation over angles in isometric flexion (holds when < 0)", wall))
    return out


def ch3_strength(recs: dict[str, Record], res: ResultsFolder) -> list[Reproduction]:
    """Chapter 3 model torques from ``validate strength`` on the built-in default model (model
    S1's Table 3.1 muscles) after calibration: peak extension torque and angle, peak flexion
    angle, RMS to the target (ours: Anderson 2007 scaled to the dissertation's cohort, theirs:
    the mean of their 12 subjects), prescribed knee."""
    key = "strength@default"
    if key not in res.docs:
        return []
    wall = res.metric(key, "calibrate_wall_s") or 0.0
    note = f"default model after calibration (prescribed knee), target Anderson 2007; {res.source(key)}"
    pick = {
        "ch3.model.S1.extension.peak_torque": "ext_peak_nm_after",
        "ch3.model.S1.extension.peak_angle": "ext_peak_angle_after_deg",
        "ch3.model.S1.flexion.peak_angle": "flex_peak_angle_after_deg",
        "ch3.model.S1.extension.rms_vs_mean": "ext_rms_nm",
        "ch3.model.S1.flexion.rms_vs_mean": "flex_rms_nm",
        "ch3.discussion.S1.flexion.rms_vs_mean": "flex_rms_nm",  # the text's second value of it
    }
    out: list[Reproduction] = []
    for rid, metric in pick.items():
        v = res.metric(key, metric)
        if rid in recs and v is not None:
            out.append(_rep(recs[rid], v, None, note, wall))
    return out


# so-healthy metric -> (records, factor to the record's unit); converged frames only. Chapter 4's
# 7 gait time points span single support (CTO to CHS), so its records take the metrics over that
# window (*_ss) or at its events; chapter 6's span the stance, so its records take the stance's
GAIT_LOADS: dict[str, tuple[tuple[str, ...], float]] = {
    "tf_peak_bw_ss": (("ch4.S1.gait.tf_contact.peak", "ch4.S2.gait.tf_contact.peak"), 100.0),
    "pf_peak_bw_ss": (("ch4.S1.gait.pf_contact.peak", "ch4.S2.gait.pf_contact.peak"), 100.0),
    "pf_peak_bw": (("ch6.subject1.gait.pf_contact.peak", "ch6.subject2.gait.pf_contact.peak"), 100.0),
    "acl_peak_n_ss": (("ch4.S1.gait.acl.peak_force", "ch4.S2.gait.acl.peak_force"), 1.0),
    "pcl_peak_n_ss": (("ch4.S1.gait.pcl.peak_force", "ch4.S2.gait.pcl.peak_force"), 1.0),
    "pcl_peak_n": (("ch6.subject1.gait.pcl.peak_force", "ch6.subject2.gait.pcl.peak_force"), 1.0),
    "mcl_peak_n_ss": (("ch4.S1.gait.mcl.peak_force", "ch4.S2.gait.mcl.peak_force"), 1.0),
    "quadriceps_peak_n_ss": (("ch4.S1.gait.quadriceps.peak_force", "ch4.S2.gait.quadriceps.peak_force"), 1.0),
    "quadriceps_peak_n": (("ch6.subject1.gait.quadriceps.peak_force",
                           "ch6.subject2.gait.quadriceps.peak_force"), 1.0),
    "hamstrings_peak_n_ss": (("ch4.S1.gait.hamstrings.peak_force", "ch4.S2.gait.hamstrings.peak_force"), 1.0),
    "plantarflexors_at_cto_n": (("ch4.S1.gait.plantarflexors.force_cto",
                                 "ch4.S2.gait.plantarflexors.force_cto"), 1.0),
    "plantarflexors_peak_n_ss": (("ch4.S1.gait.plantarflexors.peak_force",
                                  "ch4.S2.gait.plantarflexors.peak_force"), 1.0),
    "iliopsoas_at_chs_n": (("ch4.S1.gait.iliopsoas.force_chs", "ch4.S2.gait.iliopsoas.force_chs"), 1.0),
    "gastrocnemii_peak_n": (("ch6.subject1.gait.gastrocnemii.peak_force",
                             "ch6.subject2.gait.gastrocnemii.peak_force"), 1.0),
    "tf_peak1_bw": (("ch6.subject1.gait.tf_contact.peak1", "ch6.subject2.gait.tf_contact.peak1"), 100.0),
    "tf_peak2_bw": (("ch6.subject1.gait.tf_contact.peak2", "ch6.subject2.gait.tf_contact.peak2"), 100.0),
    "hamstrings_activation_peak_pct_stance_ss": (("ch4.gait.activation.hamstrings_peak_timing",), 1.0),
}
# so-healthy's TF medial share at an event -> records of the (medial, lateral) split in %
GAIT_SPLITS: dict[str, tuple[str, ...]] = {
    "tf_medial_share_cto_pct": ("ch4.S1.gait.tf_contact.medial_lateral_cto",
                                "ch4.S2.gait.tf_contact.medial_lateral_cto"),
    "tf_medial_share_chs_pct": ("ch4.S1.gait.tf_contact.medial_lateral_chs",
                                "ch4.S2.gait.tf_contact.medial_lateral_chs"),
}
GAIT_MIN_CONVERGED = 0.98  # the so-healthy check's own bar: below it the peaks are no result


def ch4_seconds_per_point(res: ResultsFolder) -> float | None:
    """Wall seconds per time point of the chapter 4 protocol's own deformable run
    (``so-healthy@ch4``); None without one, when it did not converge on GAIT_MIN_CONVERGED of
    its frames, or when it was resumed (its wall time is a reload)."""
    key = "so-healthy@ch4"
    wall, n_fr, conv = (res.metric(key, m) for m in ("so_wall_s", "frames", "converged_fraction"))
    if wall is None or not n_fr or conv is None or conv < GAIT_MIN_CONVERGED or wall <= 0 \
            or res.flag(key, "resumed") is True:
        return None
    return wall / n_fr


def ch4_gait_loads(recs: dict[str, Record], res: ResultsFolder) -> list[Reproduction]:
    """Gait stance muscle and knee loads from ``validate so-healthy`` (lenhart2015
    overground_17, deformable SO) against the dissertation's models S1/S2 (ch4) and subjects
    (ch6), and the two gait findings (the medial shift of the TF contact from CTO to CHS, the
    two-peak TF curve). Chapter 4's records come from the run with its protocol
    (``so-healthy@ch4``: 7 time points CTO..CHS, stress cubed) when there is one, else from the
    stance run's single-support metrics; chapter 6's from the stance run. A run counts only
    when it converged on at least 98 % of its frames."""
    from readysim_mj.checks.so_checks import TWO_PEAK_DIP  # the verdict's own bar

    def usable(key: str) -> bool:
        conv = res.metric(key, "converged_fraction")
        return conv is not None and conv >= GAIT_MIN_CONVERGED

    stance = "so-healthy" if usable("so-healthy") else None
    ch4 = "so-healthy@ch4" if usable("so-healthy@ch4") else stance
    notes: dict[str, tuple[str, float]] = {}
    for key in {k for k in (stance, ch4) if k is not None}:
        resumed = res.flag(key, "resumed") is True
        # a resumed run times the reload of its checkpoints, not the frames: no wall time then
        wall = float("nan") if resumed else (res.metric(key, "total_wall_s") or 0.0)
        what = "chapter 4 protocol, 7 time points CTO-CHS, stress cubed" if key.endswith("@ch4") else "stance"
        notes[key] = (f"lenhart2015 overground_17 {what}, deformable SO"
                      f"{' (resumed from checkpoints)' if resumed else ''}; {res.source(key)}", wall)

    def source(rid: str) -> str | None:
        return ch4 if rid.startswith("ch4.") else stance

    out: list[Reproduction] = []

    def add(rid: str, ours: float | tuple[float, ...], holds: bool | None = None, extra: str = "") -> None:
        key = source(rid)
        if rid in recs and key is not None:
            note, wall = notes[key]
            out.append(_rep(recs[rid], ours, holds, note + extra, wall))

    for metric, (rids, f) in GAIT_LOADS.items():
        for rid in rids:
            key = source(rid)
            v = None if key is None else res.metric(key, metric)
            if v is not None:
                add(rid, v * f)
    for metric, rids in GAIT_SPLITS.items():
        for rid in rids:
            key = source(rid)
            v = None if key is None else res.metric(key, metric)
            if v is not None:
                add(rid, (v, 100.0 - v))
    if ch4 is not None:
        # run time per SO iteration (ours: one linearisation of the deformable frame, CPU) and the
        # iterations of the dissertation's 13 time points (ours: the mean per frame x 13)
        per_it, it_mean = res.metric(ch4, "cpu_s_per_iteration_median"), res.metric(ch4, "iterations_mean")
        if per_it is not None:
            add("ch4.runtime.per_iteration", per_it / 60.0, None, "; ours: CPU per linearisation of a frame (median)")
        if it_mean is not None:
            add("ch4.runtime.max_iterations", 13.0 * it_mean, None,
                "; ours: mean linearisations per frame x 13 time points")
        per_pt = ch4_seconds_per_point(res) if ch4.endswith("@ch4") else None
        if per_pt is not None:
            add("ch4.runtime.total", per_pt * 13.0 / 3600.0, None,
                f"; ours: the SO's wall time per time point ({per_pt:.1f} s) x 13")
        cto, chs = (res.metric(ch4, m) for m in GAIT_SPLITS)
        if cto is not None and chs is not None:
            add("ch4.finding.gait_ml_shift_medial", (cto, chs), chs > cto and chs > 50.0,
                "; ours: medial share at CTO, at CHS (%); holds: it grows and ends above 50 %")
    if stance is not None:
        two = res.flag(stance, "tf_two_peaks")
        p1, dip, p2 = (res.metric(stance, m) for m in ("tf_peak1_bw", "tf_dip_bw", "tf_peak2_bw"))
        if two is not None and None not in (p1, dip, p2):
            add("ch6.finding.gait_tf_two_peaks", (100.0 * p1, 100.0 * dip, 100.0 * p2), two,
                "; ours: first peak, dip, second peak (%BW); holds: the dip is below "
                f"{100 * TWO_PEAK_DIP:g} % of the smaller peak")
    return out


RESULT_EXPERIMENTS: tuple[ResultExperiment, ...] = (ch5_knee_kinematics, ch3_isometric, ch3_strength,
                                                    ch4_gait_loads)

EXPERIMENTS: tuple[Experiment, ...] = (table3_1_parameters, run_experiments)


FLUORO_ONLY_GAIT = ("the shared fluoroscopy holds DM's gait only: no extension, pivot or "
                    "step-down trials")
NOT_SHARED_SUBJECTS = "the dissertation's subjects' marker trials are not in the shared data"


def _reason(r: Record) -> str:
    """Why a record has no number of ours (the first rule that matches)."""
    rid = r.id
    rules: tuple[tuple[bool, str], ...] = (
        ("chair" in rid or r.condition.get("activity") == "chair rise",
         "no chair-rise trial in the shared data (gait only: lenhart2015 overground_17, DM og3-og6)"),
        (".emg." in rid, "the subjects' EMG timing (a measurement of theirs; our gait trial has no EMG)"),
        ("protocol" in rid, "protocol parameter (input of the dissertation's study, no output of ours)"),
        (rid.startswith("ch3.table3_1.S2"), "model S2's own tendon slack length: the default model "
                                            "carries S1's"),
        (rid.startswith("ch3.table3_1"), "muscle not in the default model"),
        (rid.startswith("ch3.exp."), "the dissertation's dynamometer measurement of its 12 subjects "
                                     "(our strength target is the Anderson 2007 curves)"),
        (rid.startswith("ch3.model.S2"), "model S2 (the dissertation's second knee) is not in the "
                                         "shared data; the default model is S1's"),
        ("muscle_force_change_30deg" in rid, "validate chapter3 reports the flexors' force summed "
                                             "over the angles, not at 30 deg"),
        ("sensitivity" in rid, "the +-5 deg IE sensitivity run is not part of validate chapter3"),
        ("max_moment_arm_change_range" in rid, "validate chapter3 does not report the per-muscle "
                                               "change of the maximum moment arm"),
        (rid == "ch3.finding.model_within_one_sd", "needs the cohort's SD curves (the text gives "
                                                   "no numbers for them)"),
        (rid.startswith("ch3.") and ("moment_arm" in rid or "deformable" in rid or "tibial_ap" in rid),
         "validate chapter3's deformable max-isometric states did not converge at "
         f"{CH3_MIN_CONVERGED:.0%} of the angles (or no such result)"),
        (rid.startswith("ch5.") and rid.rsplit(".", 1)[-1] in ("EXT", "PIV", "STEPD"), FLUORO_ONLY_GAIT),
        (rid.startswith(("ch5.max_mean_error", "ch5.abstract", "ch5.mean_error")) or
         (rid.startswith("ch5.") and rid.endswith(".MEAN")),
         "a maximum or mean over the dissertation's four activities; " + FLUORO_ONLY_GAIT),
        (rid.startswith(("ch5.table5_2", "ch5.spline")), "the dissertation cohort's in vivo splines "
                                                         "(its fluoroscopy is not in the shared data)"),
        (rid.startswith(("ch6.table6_1", "appC.tutorial")) or "scale_factors" in rid,
         NOT_SHARED_SUBJECTS + " (their scale factors)"),
        ("min_marker_rmse" in rid, NOT_SHARED_SUBJECTS + " (our IK RMSE range: ch6.ik.marker_rmse_range)"),
        (rid == "ch6.ik.marker_weight.bony", "IK protocol weight (an input; the built-in model's "
                                            "marker set gives these markers the same weight 5)"),
        (rid == "ch6.runtime.user_setup", "a person's set-up time, not a computed quantity"),
        ("runtime" in rid and "iteration" in rid, "iteration counts of the dissertation's IK/SO "
                                                  "loop; our run folder records stage times only"),
        ("runtime" in rid, "needs a pipeline run folder (--run) with stage times"),
        (r.kind == "finding", "no experiment checks this finding yet"),
    )
    return next((why for hit, why in rules if hit), "no experiment of ours computes this quantity yet")


def reproduce(records: Sequence[Record] | None = None, run_dir: str | Path | None = None,
              experiments: Sequence[Experiment] = EXPERIMENTS,
              results_dir: str | Path | None = None,
              result_experiments: Sequence[ResultExperiment] = RESULT_EXPERIMENTS) -> ReproductionSet:
    """Run every experiment against the records; list the rest with why they are not covered.

    run_dir: a pipeline run folder; results_dir: a folder of check JSON documents
    (``validate ik-fluoro``, ``chapter3``, ``strength``, ``so-healthy``, ``bench so`` ...).
    An experiment output wins over a parameter echo of the same record.
    """
    recs = {r.id: r for r in (records if records is not None else load_records())}
    run = read_run_folder(run_dir) if run_dir is not None else None
    res = read_results_folder(results_dir) if results_dir is not None else None
    got: dict[str, Reproduction] = {}
    if res is not None:
        for rexp in result_experiments:
            for rep in rexp(recs, res):
                got.setdefault(rep.record_id, rep)
    for exp in experiments:
        for rep in exp(recs, run):
            got.setdefault(rep.record_id, rep)
    missing = tuple(NotReproduced(r.id, r.quantity, _reason(r)) for r in recs.values()
                    if r.id not in got)
    speed: dict[str, float] = {}
    speed_src: dict[str, str] = {}
    if res is not None:
        per_pt, rec = ch4_seconds_per_point(res), recs.get(SO_RUNTIME[0])
        if per_pt is not None and rec is not None and rec.value is not None:
            # the dissertation's own protocol (deformable SO, gait time points): per time point
            speed["speedup_vs_abaqus_so"] = float(sum(rec.values) * 3600.0 / SO_RUNTIME[1] / per_pt)
            speed_src["speedup_vs_abaqus_so"] = "so-healthy@ch4 so_wall_s / frames (deformable SO)"
    ik_run = per_frame_seconds(run, "ik") if run is not None else None
    rec = recs.get(IK_RUNTIME[0])
    if ik_run and rec is not None and rec.value is not None:
        # a whole gait trial's marker IK with the knee's secondary motion from its equilibrium
        # (the pipeline's IK stage) before bench ik's rigid-knee frames
        speed["speedup_vs_abaqus_ik"] = float(sum(rec.values) * 3600.0 / IK_RUNTIME[1] / ik_run)
        speed_src["speedup_vs_abaqus_ik"] = "run folder ik s/frame"
    if res is not None:
        for key, (rid, npts), check, metric, to_s in (
                ("speedup_vs_abaqus_so", SO_RUNTIME, "bench:so", "deformable_median_ms", 1e-3),
                ("speedup_vs_abaqus_so", SO_RUNTIME, "bench:so", "rigid_median_ms", 1e-3),
                ("speedup_vs_abaqus_ik", IK_RUNTIME, "bench:ik", "ours_fps", None)):
            v = res.metric(check, metric)
            r = recs.get(rid)
            if key in speed or v is None or v <= 0 or r is None or r.value is None:
                continue
            ours_s = v * to_s if to_s is not None else 1.0 / v
            speed[key] = float(sum(r.values) * 3600.0 / npts / ours_s)
            speed_src[key] = f"{check} {metric}"
    if run is not None:
        for key, (rid, npts), stage in (("speedup_vs_abaqus_so", SO_RUNTIME, "so"),):
            ours = per_frame_seconds(run, stage)
            r = recs.get(rid)
            if ours and key not in speed and r is not None and r.value is not None:
                speed[key] = float(sum(r.values) * 3600.0 / npts / ours)
                speed_src[key] = f"run folder {stage} s/frame"
    sources = {"model": "readysim_mj.mjcf.default_model.load_default()"}
    if run is not None:
        sources["run"] = str(run.path)
    if res is not None:
        sources.update({f"check:{k}": res.source(k) for k in sorted(res.docs)})
    sources.update({f"speed:{k}": v for k, v in speed_src.items()})
    return ReproductionSet(tuple(got.values()), missing, speed, sources)
