"""`validate so-opensim` and `bench so`: inverse dynamics and rigid static optimization against
OpenSim 4.6 on gait10dof18musc subject01 walking.

Model: ``subject01.osim`` (the scaled model OpenSim's example computed OutputReference/IK and
OutputReference/ID with: ID/walk_Setup_ID.xml names ``../subject01.osim``). Kinematics:
OutputReference/IK/subject01_walk_IK.mot, low-passed at 6 Hz like OpenSim (a 3rd-order Butterworth
run forwards and backwards: ``order=6`` here). Loads: ExperimentalData/subject01_walk_grf.xml
(no contact threshold, as OpenSim). Reserves: gait10dof_Reserve_Actuators.xml. OpenSim's
AnalyzeTool with a StaticOptimization analysis (activation exponent 2, muscle physiology on)
runs in this process on the same inputs and time range.
"""

from __future__ import annotations

import re
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.checks.registry import CheckContext, CheckResult, register
from readysim_mj.errors import DataMissingError, ModelError, ReadySimError

TRIAL_DIR = "opensim_gait10dof18musc"
MODEL = "subject01.osim"
IK_MOT = "OutputReference/IK/subject01_walk_IK.mot"
GRF_XML = "ExperimentalData/subject01_walk_grf.xml"
RESERVES = "gait10dof_Reserve_Actuators.xml"
REF_ID = "OutputReference/ID/Results/subject01_walk_ID.sto"
CUTOFF_HZ = 6.0
OPENSIM_ORDER = 6  # OpenSim's Signal::LowpassIIR: 3rd order, forwards and backwards
FULL_RANGE = (0.0, 2.5)
QUICK_RANGE = (0.5, 0.8)
EDGE_S = 0.1  # ID comparison skips the filter's edge frames at both ends of the trial


def _paths(ctx: CheckContext) -> dict[str, Path]:
    root = ctx.require_data() / TRIAL_DIR
    paths = {"model": root / MODEL, "ik": root / IK_MOT, "grf": root / GRF_XML,
             "reserves": root / RESERVES, "ref_id": root / REF_ID}
    for k, p in paths.items():
        if not p.is_file():
            raise DataMissingError(f"the SO check needs {p} ({k})")
    return paths


def _pipeline(ctx: CheckContext, work: Path) -> dict[str, Any]:
    """Convert, read inputs, run our ID and SO; returns everything the checks report."""
    from readysim_mj.mjcf.build import ConvertOptions, convert_osim
    from readysim_mj.so import (
        SOSettings,
        inverse_dynamics,
        prepare_kinematics,
        read_loads,
        read_reserve_actuators,
        so_model,
        static_optimization,
    )

    paths = _paths(ctx)
    cache = ctx.cache_dir
    pkg = convert_osim(paths["model"], work / "pkg",
                       ConvertOptions(visual_meshes=False, cache_dir=cache))
    t_range = QUICK_RANGE if ctx.quick else FULL_RANGE
    kin_all = prepare_kinematics(paths["ik"], pkg.meta, cutoff_hz=CUTOFF_HZ, order=OPENSIM_ORDER)
    kin = prepare_kinematics(paths["ik"], pkg.meta, cutoff_hz=CUTOFF_HZ, order=OPENSIM_ORDER,
                             time_range=t_range)
    bodies = [pkg.model.body(i).name for i in range(pkg.model.nbody)]
    loads_all = read_loads(paths["grf"], kin_all.time, bodies, threshold_n=None)
    loads = read_loads(paths["grf"], kin.time, bodies, threshold_n=None)
    id_all = inverse_dynamics(pkg, kin_all, loads_all)
    idr = inverse_dynamics(pkg, kin, loads)
    reserves = read_reserve_actuators(paths["reserves"])
    som = so_model(pkg, reserves, SOSettings(cost="activation", exponent=2.0))
    so = static_optimization(som, kin, idr)
    static_optimization(som, kin, idr) if ctx.quick else None  # warm second pass for timing
    return {"paths": paths, "pkg": pkg, "kin": kin, "kin_all": kin_all, "id_all": id_all,
            "id": idr, "so": so, "som": som, "range": t_range}


def _id_errors(run: dict[str, Any]) -> tuple[dict[str, float], list[dict[str, Any]]]:
    from readysim_mj.io.table import read_table

    ref = read_table(run["paths"]["ref_id"])
    tr = ref.data[:, ref.column_index("time")]
    idr = run["id_all"]
    t = idr.time
    mid = (t >= t[0] + EDGE_S) & (t <= t[-1] - EDGE_S)
    out, rows = {}, []
    for j, c in enumerate(idr.coordinates):
        cols = [k for k in ref.columns if k in (f"{c}_moment", f"{c}_force")]
        if not cols:
            continue
        r = np.interp(t, tr, ref.data[:, ref.column_index(cols[0])])
        d = idr.generalized_forces[:, j] - r
        out[c] = float(np.sqrt(np.mean(d[mid] ** 2)))
        rows.append({"coordinate": c, "unit": idr.units[j], "rmse_mid": out[c],
                     "rmse_all_frames": float(np.sqrt(np.mean(d ** 2))),
                     "opensim_rms": float(np.sqrt(np.mean(r ** 2)))})
    return out, rows


def _setup_xml(paths: dict[str, Path], out_dir: Path, t_range: tuple[float, float]) -> Path:
    """An AnalyzeTool setup with one StaticOptimization analysis (written with ElementTree)."""
    doc = ET.Element("OpenSimDocument", Version="40000")
    tool = ET.SubElement(doc, "AnalyzeTool", name="so")

    def sub(parent: ET.Element, tag: str, text: str) -> ET.Element:
        e = ET.SubElement(parent, tag)
        e.text = text
        return e

    sub(tool, "model_file", str(paths["model"]))
    sub(tool, "replace_force_set", "false")
    sub(tool, "force_set_files", str(paths["reserves"]))
    sub(tool, "results_directory", str(out_dir))
    sub(tool, "output_precision", "12")
    sub(tool, "initial_time", repr(t_range[0]))
    sub(tool, "final_time", repr(t_range[1]))
    sub(tool, "solve_for_equilibrium_for_auxiliary_states", "false")
    aset = ET.SubElement(tool, "AnalysisSet", name="Analyses")
    objs = ET.SubElement(aset, "objects")
    so = ET.SubElement(objs, "StaticOptimization", name="StaticOptimization")
    for tag, text in (("on", "true"), ("start_time", repr(t_range[0])),
                      ("end_time", repr(t_range[1])), ("step_interval", "1"),
                      ("in_degrees", "true"), ("use_model_force_set", "true"),
                      ("activation_exponent", "2"), ("use_muscle_physiology", "true"),
                      ("optimizer_convergence_criterion", "0.0001"),
                      ("optimizer_max_iterations", "100")):
        sub(so, tag, text)
    ET.SubElement(aset, "groups")
    sub(tool, "external_loads_file", str(paths["grf"]))
    sub(tool, "coordinates_file", str(paths["ik"]))
    sub(tool, "lowpass_cutoff_frequency_for_coordinates", repr(CUTOFF_HZ))
    path = out_dir / "so_setup.xml"
    ET.ElementTree(doc).write(path, encoding="UTF-8", xml_declaration=True)
    return path


def run_opensim_so(paths: dict[str, Path], out_dir: Path, t_range: tuple[float, float]) -> dict[str, Any]:
    """OpenSim 4.6 AnalyzeTool + StaticOptimization; activations table and wall time."""
    from readysim_mj.io.table import read_table
    from readysim_mj.peer.opensim_peer import _opensim

    osim = _opensim()
    osim.Logger.setLevelString("warn")
    setup = _setup_xml(paths, out_dir, t_range)
    tool = osim.AnalyzeTool(str(setup))
    t0 = time.perf_counter()
    tool.run()
    wall = time.perf_counter() - t0
    act = sorted(out_dir.glob("*StaticOptimization_activation.sto"))
    if not act:
        raise DataMissingError(f"OpenSim's StaticOptimization wrote no activation file in {out_dir}")
    return {"activation": read_table(act[0]), "wall_s": wall}


def _compare(so: Any, table: Any) -> tuple[float, dict[str, float], int]:
    t_os = table.data[:, table.column_index("time")]
    per, errs = {}, []
    n = 0
    for i, name in enumerate(so.muscle_names):
        if not table.has_column(name):
            continue
        ref = np.interp(so.time, t_os, table.data[:, table.column_index(name)])
        inside = (so.time >= t_os[0] - 1e-9) & (so.time <= t_os[-1] + 1e-9)
        d = so.activation[inside, i] - ref[inside]
        per[name] = float(np.sqrt(np.mean(d ** 2)))
        errs.append(d)
        n = int(inside.sum())
    allerr = np.concatenate(errs) if errs else np.array([np.nan])
    return float(np.sqrt(np.mean(allerr ** 2))), per, n


def _opensim_geometry_diagnostic(run: dict[str, Any]) -> dict[str, Any]:
    """Our SO with OpenSim's muscle lengths and moment arms fed in (same frames): the share of
    the activation difference that comes from path geometry."""
    import mujoco

    from readysim_mj.muscles.hill import hill_force
    from readysim_mj.peer.opensim_peer import _opensim
    from readysim_mj.so.inverse_dynamics import map_state
    from readysim_mj.so.problem import frame_matrices

    osim = _opensim()
    model = osim.Model(str(run["paths"]["model"]))
    state = model.initSystem()
    coords = model.getCoordinateSet()
    kin, som = run["kin"], run["som"]
    muscles = model.getMuscles()
    ci = [coords.get(c) for c in kin.coordinates]
    names = som.muscle_names
    qpos, qvel, _, J = map_state(som.idm, kin.q, kin.qdot, kin.qddot)
    data = mujoco.MjData(som.idm.model)
    rot = [j for j, u in enumerate(som.idm.units) if u == "N m"]  # moment arms in m
    d_len, d_ma = [], []
    alt = np.zeros((kin.n, len(names)))
    import daqp

    for i in range(kin.n):
        for j, c in enumerate(ci):
            c.setValue(state, float(kin.q[i, j]), False)
            c.setSpeedValue(state, float(kin.qdot[i, j]))
        model.assemble(state)
        model.realizeVelocity(state)
        L = np.array([muscles.get(m).getLength(state) for m in names])
        V = np.array([muscles.get(m).getLengtheningSpeed(state) for m in names])
        R = np.zeros((len(names), kin.coordinates.__len__()))
        for k, m in enumerate(names):
            mus = muscles.get(m)
            for j, c in enumerate(ci):
                R[k, j] = mus.computeMomentArm(state, c)
        mats = frame_matrices(som, data, qpos[i], qvel[i], J[i])
        d_len.append(mats["L"] - L)
        d_ma.append((-mats["dLdq"] - R)[:, rot])
        st = hill_force(som.params, L, V, 1.0, tendon="rigid")
        F1 = st.active_force * np.cos(st.pennation)
        A = np.hstack([R.T * F1[None, :], mats["G"]])[som.rows]
        b = run["id"].generalized_forces[i][som.rows]
        n = A.shape[1]
        lo, hi = np.maximum(som.min_control, -1e20), np.minimum(som.max_control, 1e20)
        x, _, flag, _ = daqp.solve(np.eye(n) * 2.0, np.zeros(n), np.ascontiguousarray(A),
                                   np.concatenate([hi, b]), np.concatenate([lo, b]),
                                   np.concatenate([np.zeros(n, np.int32),
                                                   np.full(b.size, 5, np.int32)]))
        alt[i] = np.asarray(x)[: len(names)]
    dl = np.abs(np.array(d_len))
    dm = np.abs(np.array(d_ma))
    return {"activation": alt, "length_err_max_mm": float(1e3 * dl.max()),
            "length_err_mean_mm": float(1e3 * dl.mean()),
            "moment_arm_err_max_mm": float(1e3 * dm.max())}


@register("validate", "so-opensim")
def validate_so_opensim(ctx: CheckContext) -> CheckResult:
    """Inverse dynamics and rigid static optimization vs OpenSim 4.6 on gait10dof18musc walking."""
    with tempfile.TemporaryDirectory(prefix="so_check_") as td:
        work = Path(td)
        run = _pipeline(ctx, work)
        id_rmse, id_rows = _id_errors(run)
        os_dir = work / "opensim"
        os_dir.mkdir()
        osr = run_opensim_so(run["paths"], os_dir, run["range"])
        so = run["so"]
        rmse, per, n_cmp = _compare(so, osr["activation"])
        diag = _opensim_geometry_diagnostic(run)
        from types import SimpleNamespace

        rmse_geom, _, _ = _compare(SimpleNamespace(time=so.time, muscle_names=so.muscle_names,
                                                   activation=diag["activation"]),
                                   osr["activation"])
    rot = [c for c, u in zip(run["id_all"].coordinates, run["id_all"].units, strict=True) if u == "N m"]
    metrics: dict[str, Any] = {
        "frames": int(so.time.shape[0]),
        "frames_compared": n_cmp,
        "activation_rmse": rmse,
        "activation_rmse_with_opensim_geometry": rmse_geom,
        "activation_rmse_max_muscle": max(per.values()) if per else float("nan"),
        "joint_torque_residual_max_nm": float(np.max(np.abs(so.torque_residual))),
        "converged_fraction": float(np.mean(so.converged)),
        "id_rmse_nm_vs_opensim_max": max(id_rmse[c] for c in rot),
        "id_rmse_n_vs_opensim_max": max((v for c, v in id_rmse.items() if c not in rot), default=0.0),
        "path_length_err_max_mm": diag["length_err_max_mm"],
        "path_length_err_mean_mm": diag["length_err_mean_mm"],
        "moment_arm_err_max_mm": diag["moment_arm_err_max_mm"],
    }
    for c, v in id_rmse.items():
        metrics[f"id_rmse_vs_opensim_{c}"] = v
    return CheckResult(
        metrics=metrics,
        thresholds={"activation_rmse": ("<=", 0.05), "joint_torque_residual_max_nm": ("<=", 1.0)},
        notes=[f"time range {run['range'][0]}-{run['range'][1]} s; ID RMSE skips {EDGE_S} s at "
               "each trial end (filter padding differs there) and covers the whole trial",
               "activation_rmse_with_opensim_geometry: our SO fed OpenSim's muscle lengths, "
               "speeds and moment arms: what remains once path differences are removed"],
        tables={"id_rmse": id_rows,
                "activation_rmse_per_muscle": [{"muscle": k, "rmse": v} for k, v in per.items()]},
    )


@register("bench", "so")
def bench_so(ctx: CheckContext) -> CheckResult:
    """Per-frame time of our rigid SO vs OpenSim 4.6's StaticOptimization on gait10dof18musc,
    and of the deformable SO on DM og3 stance frames (serial and a 2-worker pool)."""
    with tempfile.TemporaryDirectory(prefix="so_bench_") as td:
        work = Path(td)
        run = _pipeline(ctx, work)
        os_dir = work / "opensim"
        os_dir.mkdir()
        osr = run_opensim_so(run["paths"], os_dir, run["range"])
    so = run["so"]
    n = so.time.shape[0]
    ms = 1e3 * so.frame_time_s
    os_ms = 1e3 * osr["wall_s"] / max(n, 1)
    med = float(np.median(ms))
    metrics: dict[str, Any] = {
        "frames": n, "rigid_median_ms": med, "rigid_p95_ms": float(np.percentile(ms, 95)),
        "opensim_ms_per_frame": os_ms, "ratio_rigid_vs_opensim": os_ms / med}
    notes = ["ours: per-frame muscle geometry + Hill forces + QP (DAQP), one process, after ID; "
             "OpenSim: AnalyzeTool.run wall time / frames (includes its model set-up and "
             "spline fitting)"]
    if not ctx.options.get("skip_deformable"):
        d = _deformable_bench(ctx)
        dmed = float(np.median(d["ms"]))
        metrics.update({
            "deformable_frames": d["frames"], "deformable_median_ms": dmed,
            "deformable_p95_ms": float(np.percentile(d["ms"], 95)),
            "deformable_cpu_median_ms": float(np.median(d["cpu_ms"])),
            "deformable_evaluations_median": float(np.median(d["evaluations"])),
            "deformable_converged_fraction": d["converged"],
            "rigid_dm_median_ms": float(np.median(d["rigid_ms"])),
            "rigid_dm_p95_ms": float(np.percentile(d["rigid_ms"], 95)),
            "ratio_deformable_vs_opensim": os_ms / dmed,
            "pool_speedup_2_workers": d["serial_wall"] / d["pool_wall"],
            "pool_identical_to_serial": bool(d["same"]),
            "deformable_serial_wall_s": d["serial_wall"], "deformable_pool_wall_s": d["pool_wall"],
        })
        notes.append("deformable: frames spread evenly over DM og3's right stance (so-etibia's "
                     "settled-knee IK, reserves and activation floor), per-frame wall "
                     "and CPU time of solve_frame_deformable (deformable_evaluations_median: its model "
                     "evaluations, the unit of SOSettings.frame_work_limit); rigid_dm_*: so-etibia's rigid SO "
                     "(its rigid-knee variant) on the same frames; pool speedup = serial / 2-process "
                     "wall over the same frames in 2 chunks (includes each worker loading the "
                     "package); ratio vs OpenSim compares with OpenSim's rigid SO per frame on "
                     "gait10dof18musc")
    return CheckResult(metrics=metrics, notes=notes)


# ------------------------------------------------------------------------- deformable mode

LENHART_DIR = "lenhart2015"
LENHART_TRIAL = "motion_analysis/overground_17"
LENHART_OSIM = "lenhart2015.osim"
DM_DIR = "grand_challenge_DM"
DM_TRIAL = "motion_analysis/DM_ngait_og3"
STANCE_THRESHOLD_N = 20.0


def _work_dir(ctx: CheckContext) -> Path:
    """Where the checks keep converted packages and tables (option work_dir)."""
    return Path(ctx.options.get("work_dir", Path(tempfile.gettempdir()) / "readysim_so_checks"))


def _converted(ctx: CheckContext, folder: str, model: str) -> Any:
    """The converted package (--option package=DIR, else converted under work_dir and reused
    while what made it is unchanged: checks.packages)."""
    from readysim_mj.checks.packages import check_package
    from readysim_mj.mjcf.package import load_package

    given = ctx.options.get(f"package_{model}") or ctx.options.get("package")
    if given:
        return load_package(given)
    src = ctx.require_data() / folder / f"{model}.osim"
    if not src.is_file():
        raise DataMissingError(f"the deformable SO check needs {src}")
    out = _work_dir(ctx) / model
    return check_package(ctx, src, out)


def _stance_inputs(pkg: Any, trc: Path, xml: Path, side_body: str, n_frames: int | None,
                   step: int, pad_s: float = 0.06, single_support: bool = False,
                   settled: Any = None) -> dict[str, Any]:
    """IK (run_ik, padded around the stance) -> 6 Hz kinematics of the first stance of
    ``side_body`` (vertical ground force > 20 N), every ``step``-th frame (or ``n_frames``
    spread over the stance) -> loads -> inverse dynamics. ``single_support``: ``n_frames``
    evenly from contralateral toe-off to heel strike instead (chapter 4's time points).
    ``settled`` (a SettledTable): the IK of so-etibia instead, for a knee whose secondary
    coordinates the markers cannot decide (DM): the knee in "settled" mode on that table,
    the lower-limb marker weights, zeros read as missing markers."""
    from dataclasses import replace

    from readysim_mj.ik.solve import run_ik
    from readysim_mj.io.table import Table
    from readysim_mj.io.trc import read_trc
    from readysim_mj.so import inverse_dynamics, prepare_kinematics, read_loads

    for p in (trc, xml):
        if not p.is_file():
            raise DataMissingError(f"the deformable SO check needs {p}")
    trial = read_trc(trc, zero_as_missing=settled is not None)
    bodies = [pkg.model.body(i).name for i in range(pkg.model.nbody)]
    t_all = np.asarray(trial.time, float)
    ld = read_loads(xml, t_all, bodies, threshold_n=STANCE_THRESHOLD_N)
    ks = [k for k, b in enumerate(ld.bodies) if b == side_body]
    fy = sum(ld.force[:, k, 1] for k in ks) if ks else np.zeros_like(t_all)
    on = np.flatnonzero(fy > STANCE_THRESHOLD_N)
    if on.size == 0:
        raise DataMissingError(f"no stance of {side_body} in {xml}")
    brk = np.flatnonzero(np.diff(on) > 1)
    seg = on[: brk[0] + 1] if brk.size else on
    t0, t1 = float(t_all[seg[0]]), float(t_all[seg[-1]])
    events = _contralateral_events(ld, t_all, side_body, (t0, t1))
    if settled is None:
        ik = run_ik(pkg, trial, time_range=(t0 - pad_s, t1 + pad_s))
    else:
        from readysim_mj.ik.accuracy import gait_marker_weights
        from readysim_mj.ik.knee_modes import run_knee_ik

        ik = run_knee_ik(pkg, trial, "settled", settled=settled, weights=gait_marker_weights(pkg, trial),
                         time_range=(t0 - pad_s, t1 + pad_s))
    tab = Table(columns=["time", *ik.coordinates], data=np.column_stack([ik.time, ik.q]),
                header={"name": "IK"}, in_degrees=False)
    if single_support:
        if events["cto"] is None or events["chs"] is None or n_frames is None:
            raise DataMissingError(f"no single support (contralateral toe-off and heel strike) "
                                   f"within the stance of {side_body} in {xml}")
        kin = prepare_kinematics(tab, pkg.meta, cutoff_hz=CUTOFF_HZ, step=1,
                                 time_range=(events["cto"], events["chs"]))
        idx = np.unique(np.round(np.linspace(0, kin.n - 1, n_frames)).astype(int))
        kin = replace(kin, time=kin.time[idx], q=kin.q[idx], qdot=kin.qdot[idx], qddot=kin.qddot[idx])
    else:
        if n_frames is not None:
            nst = int(np.sum((ik.time >= t0) & (ik.time <= t1)))
            step = max(1, nst // max(n_frames, 1))
        kin = prepare_kinematics(tab, pkg.meta, cutoff_hz=CUTOFF_HZ, time_range=(t0, t1), step=step)
        if n_frames is not None and kin.n > n_frames:
            kin = replace(kin, time=kin.time[:n_frames], q=kin.q[:n_frames],
                          qdot=kin.qdot[:n_frames], qddot=kin.qddot[:n_frames])
    loads = read_loads(xml, kin.time, bodies, threshold_n=STANCE_THRESHOLD_N)
    idr = inverse_dynamics(pkg, kin, loads)
    return {"kin": kin, "loads": loads, "id": idr, "stance": (t0, t1), "events": events,
            "ik_rms_max_mm": float(1e3 * np.nanmax(ik.rms))}


def _contralateral_events(ld: Any, t_all: np.ndarray, side_body: str,
                          stance: tuple[float, float]) -> dict[str, float | None]:
    """Contralateral toe-off (CTO: the other foot's vertical ground force falls to the stance
    threshold) and heel strike (CHS: it rises above it again) within ``stance``, from the
    force plates of the whole trial; None where the trial does not show the event."""
    other = side_body[:-1] + {"r": "l", "l": "r"}.get(side_body[-1], side_body[-1])
    ks = [k for k, b in enumerate(ld.bodies) if b == other]
    out: dict[str, float | None] = {"cto": None, "chs": None}
    if not ks or other == side_body:
        return out
    on = sum(ld.force[:, k, 1] for k in ks) > STANCE_THRESHOLD_N
    inside = (t_all >= stance[0]) & (t_all <= stance[1])
    off_i = np.flatnonzero(inside & ~on & np.r_[False, on[:-1]])  # on -> off transitions
    if off_i.size:
        out["cto"] = float(t_all[off_i[0]])
        on_i = np.flatnonzero(inside & on & np.r_[True, ~on[:-1]] & (t_all > out["cto"]))
        out["chs"] = float(t_all[on_i[0]]) if on_i.size else None
    return out


def _reserve_column(so: Any, coordinate: str) -> np.ndarray | None:
    """The reserve force on ``coordinate`` per frame (N m or N), None without one."""
    name = f"{coordinate}_reserve"
    return so.reserve_force[:, list(so.reserve_names).index(name)] if name in so.reserve_names else None


def _reserve_peak(so: Any, coordinate: str, rows: np.ndarray | None = None) -> float | None:
    """max |reserve on ``coordinate``| over ``rows`` (all frames when None); None without a
    reserve there, NaN over no frame."""
    col = _reserve_column(so, coordinate)
    if col is None:
        return None
    v = np.abs(col if rows is None else col[rows])
    return float(np.nanmax(v)) if v.size and np.any(np.isfinite(v)) else float("nan")


def _group_peak(so: Any, prefix: str, rows: np.ndarray | None = None) -> float | None:
    """Peak over ``rows`` (all frames when None) of the summed force of the ligament bundles
    named ``prefix``...; None without such bundles or without a finite value."""
    cols = [j for j, n in enumerate(so.ligament_names) if n.upper().startswith(prefix)]
    if not cols:
        return None
    tot = np.nansum(so.ligament_force[:, cols], axis=1)
    tot = tot if rows is None else tot[rows]
    return float(np.nanmax(tot)) if tot.size and np.any(np.isfinite(tot)) else None


# the muscle groups of the dissertation's gait results (chapter 4, 4.4: quadriceps, hamstrings,
# "gastrocnemii and soleus", iliopsoas; chapter 6, 6.4.3: gastrocnemii, gluteus maximus) by the
# stems of lenhart2015's muscle names (side suffix and bundle number dropped: glmax1_r -> glmax)
GAIT_GROUPS: dict[str, tuple[str, ...]] = {
    "quadriceps": ("recfem", "vasint", "vaslat", "vasmed"),
    "hamstrings": ("bflh", "bfsh", "semimem", "semiten"),
    "plantarflexors": ("gasmed", "gaslat", "soleus"),
    "gastrocnemii": ("gasmed", "gaslat"),
    "iliopsoas": ("iliacus", "psoas"),
    "gluteus_maximus": ("glmax",),
}
CH4_TIME_POINTS = 7  # the dissertation's gait time points (4.3.3), contralateral toe-off to heel strike
TWO_PEAK_DIP = 0.9  # the TF curve has two peaks when it dips below 90 % of the smaller one between them


def _group_columns(muscle_names: Any, side: str) -> dict[str, list[int]]:
    """GAIT_GROUPS -> the indices of ``muscle_names`` (those ending in ``side``) in each group
    present; a muscle's stem is its name without the side suffix and bundle number."""
    stems = [re.sub(r"\d+$", "", n[: -len(side)]) if n.endswith(side) else None for n in muscle_names]
    cols = {g: [j for j, s in enumerate(stems) if s in members] for g, members in GAIT_GROUPS.items()}
    return {g: c for g, c in cols.items() if c}


def _gait_metrics(so: Any, stance: tuple[float, float], events: dict[str, float | None],
                  side: str) -> dict[str, Any]:
    """The dissertation's gait quantities from a stance SO result, converged frames only:
    muscle-group force peaks (and % of stance) over the stance and over single support
    (``*_ss``: CTO to CHS, the window of chapter 4's 7 time points), group forces and the TF
    medial share at CTO and CHS (the frame nearest the event), the first and second TF peaks
    (first and second half of stance), the dip between them and whether the curve has two
    peaks (dip < TWO_PEAK_DIP x the smaller peak), the hamstrings' mean activation peak
    timing; knee loads over single support. NaN where no converged frame qualifies."""
    t = np.asarray(so.time, float)
    ok = np.asarray(so.converged, bool)
    nan = float("nan")
    span = max(stance[1] - stance[0], 1e-12)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    cto, chs = events.get("cto"), events.get("chs")
    ss = ok & (t >= (cto if cto is not None else np.inf) - dt / 2) & \
        (t <= (chs if chs is not None else -np.inf) + dt / 2)

    def pct(ti: float) -> float:
        return 100.0 * (ti - stance[0]) / span

    def peak(v: np.ndarray, rows: np.ndarray) -> tuple[float, float]:
        w = np.where(rows & np.isfinite(v), v, -np.inf)
        return (float(w.max()), pct(float(t[int(np.argmax(w))]))) if np.isfinite(w.max()) else (nan, nan)

    def at(v: np.ndarray, te: float | None) -> float:
        if te is None or not t.size:
            return nan
        i = int(np.argmin(np.abs(t - te)))
        return float(v[i]) if ok[i] and abs(t[i] - te) <= dt and np.isfinite(v[i]) else nan

    out: dict[str, Any] = {"cto_s": cto, "chs_s": chs,
                           "cto_pct_stance": pct(cto) if cto is not None else None,
                           "chs_pct_stance": pct(chs) if chs is not None else None}
    for g, cols in _group_columns(so.muscle_names, side).items():
        f = np.sum(so.muscle_force[:, cols], axis=1)
        for tag, rows in (("", ok), ("_ss", ss)):
            out[f"{g}_peak_n{tag}"], out[f"{g}_peak_pct_stance{tag}"] = peak(f, rows)
        out[f"{g}_at_cto_n"], out[f"{g}_at_chs_n"] = at(f, cto), at(f, chs)
        if g == "hamstrings":
            a = np.mean(so.activation[:, cols], axis=1)
            for tag, rows in (("", ok), ("_ss", ss)):
                out[f"hamstrings_activation_peak_pct_stance{tag}"] = peak(a, rows)[1]
    with np.errstate(invalid="ignore", divide="ignore"):
        share = 100.0 * so.tf_medial_n / (so.tf_medial_n + so.tf_lateral_n)
    out["tf_medial_share_cto_pct"], out["tf_medial_share_chs_pct"] = at(share, cto), at(share, chs)
    mid = stance[0] + span / 2
    (p1, w1), (p2, w2) = peak(so.tf_total_bw, ok & (t < mid)), peak(so.tf_total_bw, ok & (t >= mid))
    out.update(tf_peak1_bw=p1, tf_peak1_pct_stance=w1, tf_peak2_bw=p2, tf_peak2_pct_stance=w2)
    between = ok & (t >= stance[0] + w1 * span / 100) & (t <= stance[0] + w2 * span / 100)
    dip = float(np.nanmin(so.tf_total_bw[between])) if np.isfinite(p1 + p2) and between.any() else nan
    out["tf_dip_bw"] = dip
    out["tf_two_peaks"] = bool(np.isfinite(dip) and dip < TWO_PEAK_DIP * min(p1, p2))
    out["tf_peak_bw_ss"] = peak(so.tf_total_bw, ss)[0]
    out["pf_peak_bw_ss"] = peak(so.pf_total_bw, ss)[0]
    for lig in ("ACL", "PCL", "MCL", "LCL"):
        out[f"{lig.lower()}_peak_n_ss"] = _group_peak(so, lig, ss)
    return out


@register("validate", "so-healthy",
          "deformable SO on lenhart2015 overground_17 stance: TF peak 2-4.5 BW, converged >= 98%")
def validate_so_healthy(ctx: CheckContext) -> CheckResult:
    """Deformable-knee static optimization over the right stance of lenhart2015 overground_17:
    IK (run_ik), 6 Hz kinematics, inverse dynamics with the force plates, deformable SO.
    Options: executor, workers, chunk, frame_work_limit (model evaluations), min_activation (the
    activations' floor; default the one lenhart2015.osim declares, ``declared_activation_floor``),
    step (marker frames per SO frame),
    out_dir (the result's STO/CSV/JSON), checkpoints=DIR (the per-frame checkpoints, so a
    killed validation continues with resume=1), work_dir (the converted package).
    protocol=ch4: the dissertation's chapter 4 protocol instead (4.3.3): CH4_TIME_POINTS time
    points evenly from contralateral toe-off to heel strike, the cost sum (F/PCSA)^3; its result
    is filed as ``so-healthy@ch4`` (metric ``variant``) beside the stance run."""
    from readysim_mj.parallel import DEFAULT_CHUNK
    from readysim_mj.so import SOSettings, declared_activation_floor, static_optimization

    t_start = time.perf_counter()
    pkg = _converted(ctx, LENHART_DIR, "lenhart2015")
    root = ctx.require_data() / LENHART_DIR
    step = int(ctx.options.get("step", 4))  # 200 Hz markers -> 50 Hz
    protocol = str(ctx.options.get("protocol", "stance"))
    if protocol not in ("stance", "ch4"):
        raise ReadySimError(f"so-healthy protocol {protocol!r}, expected 'stance' or 'ch4'")
    ch4 = protocol == "ch4"
    n_pts = (3 if ctx.quick else CH4_TIME_POINTS) if ch4 else (4 if ctx.quick else None)
    inp = _stance_inputs(pkg, root / f"{LENHART_TRIAL}.trc", root / f"{LENHART_TRIAL}_ext_loads.xml",
                         "calcn_r", n_pts, step, single_support=ch4)
    cost = {"cost": "stress", "exponent": 3.0} if ch4 else {}
    budget = ctx.options.get("frame_work_limit")
    # the chain length (frames per warm-started chain, the parallel unit): the package default
    # (32) by default. Two chains of 17 would keep a 2-worker pool busy, but measured with
    # the cold start at 1.605 s the second chain converged its first two frames with the
    # quadriceps off and then failed 1.645-1.685 s on their CPU budget (the 32-frame chain,
    # quadriceps on there, converged 1.605-1.645 s in 2-22 s CPU each)
    chunk = int(ctx.options["chunk"]) if "chunk" in ctx.options else None
    # the activations' floor the model declares (lenhart2015.osim: minimum_activation 0.01 on
    # every muscle). Measured at 0 (session 12): with the vasti off at heel strike the patella,
    # held by nothing, rolled to pf_flex 1.1-1.3 rad at 1.305-1.325 s, and from there no knee
    # solve under a small quadriceps force converged, so the activations oscillated between
    # the two branches (QP proposals 0.006-0.09): 29 of 34 frames converged; at 0.01 the first
    # 6 frames (1.265-1.365 s) converged in 51 s, 0.4-1.8 thousand evaluations each
    floor = (float(ctx.options["min_activation"]) if "min_activation" in ctx.options
             else declared_activation_floor(root / LENHART_OSIM))
    settings = SOSettings(mode="deformable", executor=str(ctx.options.get("executor", "serial")),
                          workers=int(ctx.options["workers"]) if "workers" in ctx.options else None,
                          chunk=chunk, min_activation=floor, **cost,
                          **({} if budget is None else {"frame_work_limit": int(budget)}))
    t_so = time.perf_counter()
    resume = str(ctx.options.get("resume", "0")).lower() in ("1", "true", "yes")
    so = static_optimization(pkg, inp["kin"], inp["id"], settings, out_dir=ctx.options.get("checkpoints"),
                             resume=resume)
    so_wall = time.perf_counter() - t_so
    if "out_dir" in ctx.options:
        from readysim_mj.so import write_so_result

        write_so_result(so, ctx.options["out_dir"], "so_healthy")
    bw = so.body_weight_n
    prim = [j for j, c in enumerate(so.coordinates) if c not in so.secondary_names]
    def peak(a: np.ndarray, rows: np.ndarray | None = None) -> float:
        v = a if rows is None else a[rows]
        return float(np.nanmax(v)) if np.any(np.isfinite(v)) else float("nan")

    ok = so.converged
    tf_bw = peak(so.tf_total_bw, ok)  # converged frames only: an unconverged frame is no result
    metrics: dict[str, Any] = {
        **({"variant": "ch4"} if ch4 else {}),
        "frames": int(so.time.shape[0]),
        "stance_s": list(inp["stance"]),
        "body_weight_n": bw,
        "min_activation": floor,
        "converged_fraction": float(np.mean(so.converged)),
        "tf_peak_bw": tf_bw,
        "tf_peak_bw_upper": tf_bw,
        "tf_peak_n": peak(so.tf_total_n, ok),
        "tf_medial_peak_bw": peak(so.tf_medial_bw, ok),
        "tf_lateral_peak_bw": peak(so.tf_lateral_bw, ok),
        "pf_peak_bw": peak(so.pf_total_bw, ok),
        "pf_peak_n": peak(so.pf_total_n, ok),
        "tf_peak_bw_all_frames": peak(so.tf_total_bw),
        "tf_median_bw_all_frames": float(np.nanmedian(so.tf_total_bw)),
        "pf_peak_bw_all_frames": peak(so.pf_total_bw),
        "secondary_residual_median": float(np.nanmedian(np.nanmax(np.abs(so.secondary_residual), axis=1))),
        "acl_peak_n": _group_peak(so, "ACL"), "pcl_peak_n": _group_peak(so, "PCL"),
        "mcl_peak_n": _group_peak(so, "MCL"), "lcl_peak_n": _group_peak(so, "LCL"),
        "ligament_total_peak_n": float(np.nanmax(np.nansum(so.ligament_force, axis=1))),
        "secondary_residual_max": float(np.nanmax(np.abs(so.secondary_residual))),
        "primary_residual_max": float(np.nanmax(np.abs(so.torque_residual[:, prim]))),
        "reserve_max": float(np.nanmax(np.abs(so.reserve_force))),
        # the knee's flexion moment left to its 1 N m reserve instead of the muscles (the pelvis
        # residuals, in reserve_max, carry the loads' dynamic inconsistency and no muscle acts there)
        "knee_reserve_max_nm": _reserve_peak(so, "knee_flex_r", ok),
        "knee_reserve_max_nm_all_frames": _reserve_peak(so, "knee_flex_r"),
        "iterations_median": float(np.median(so.iterations)),
        "iterations_mean": float(np.mean(so.iterations)),
        "cpu_s_per_iteration_median": float(np.nanmedian(so.cpu_time_s / np.maximum(so.iterations, 1))),
        # frames the passes after the chained run converged (so.deformable._passes)
        **{f"converged_by_{k}": int(sum(bool(c) and str(t).startswith(f"{k} pass")
                                        for c, t in zip(so.converged, so.status, strict=True)))
           for k in ("backward", "restart")},
        "chunk": chunk if chunk is not None else DEFAULT_CHUNK,
        "frame_ms_median": float(np.median(so.frame_time_s) * 1e3),
        "cpu_ms_median": float(np.nanmedian(so.cpu_time_s) * 1e3),
        "so_wall_s": so_wall,
        "ik_rms_max_mm": inp["ik_rms_max_mm"],
        "total_wall_s": time.perf_counter() - t_start,
        "resumed": resume,  # so_wall_s / total_wall_s then time the reload, not the frames
        **_gait_metrics(so, inp["stance"], inp["events"], "_r"),
    }
    kr = _reserve_column(so, "knee_flex_r")
    t0, t1 = inp["stance"]
    groups = {g: np.sum(so.muscle_force[:, c], axis=1) for g, c in _group_columns(so.muscle_names, "_r").items()}
    rows = [{"time": float(so.time[i]), "pct_stance": 100.0 * (float(so.time[i]) - t0) / (t1 - t0),
             "converged": bool(so.converged[i]),
             "knee_reserve_nm": float(kr[i]) if kr is not None else float("nan"),
             "tf_bw": float(so.tf_total_bw[i]), "tf_medial_bw": float(so.tf_medial_bw[i]),
             "tf_lateral_bw": float(so.tf_lateral_bw[i]), "pf_bw": float(so.pf_total_bw[i]),
             **{f"{g}_n": float(v[i]) for g, v in groups.items()},
             "iterations": int(so.iterations[i]), "status": so.status[i][:120]}
            for i in range(so.time.shape[0])]
    ligs = [{"ligament": n, "peak_n": float(np.nanmax(so.ligament_force[:, j]))}
            for j, n in enumerate(so.ligament_names) if np.any(np.isfinite(so.ligament_force[:, j]))]
    ligs.sort(key=lambda r: -r["peak_n"])
    return CheckResult(
        metrics=metrics,
        thresholds={"tf_peak_bw": (">=", 2.0), "tf_peak_bw_upper": ("<=", 4.5),
                    "converged_fraction": (">=", 0.98)},
        notes=[f"right stance {inp['stance'][0]:.3f}-{inp['stance'][1]:.3f} s (calcn_r vertical "
               f"force > {STANCE_THRESHOLD_N:g} N), "
               + (f"protocol ch4: {so.time.shape[0]} time points from CTO to CHS, cost sum (F/PCSA)^3"
                  if ch4 else f"every {step}th 200 Hz frame" + (" (quick: 4 frames)" if ctx.quick else "")),
               "secondary equilibrium tolerances (SOSettings.eq_tol_force / eq_tol_torque) and "
               "primary residual_tol decide 'converged'; unconverged frames report their best "
               "iterate, flagged; tf/pf peaks are over converged frames (NaN when none), "
               "*_all_frames include the unconverged ones"],
        tables={"frames": rows, "ligament_peaks": ligs[:20]},
    )


def _deformable_bench(ctx: CheckContext) -> dict[str, Any]:
    """Deformable SO on a few right-stance frames of DM og3: serial per-frame times, and a
    2-worker process pool against serial on the same frames and chunking."""
    from dataclasses import replace

    from readysim_mj.so import SOSettings
    from readysim_mj.so import etibia as et
    from readysim_mj.so.deformable import deformable_frames

    pkg = _converted(ctx, DM_DIR, "DM")
    root = ctx.require_data() / DM_DIR
    n = 4 if ctx.quick else 8
    # so-etibia's frames: its settled-knee IK (DM's markers cannot place the knee's secondary
    # coordinates: free, they put knee_add at -22 deg and knee_rot at 46 deg, and no frame's
    # equilibrium converged from there), its reserves and activation floor
    su = et.setup(ctx.require_data(), cache_dir=_work_dir(ctx), package=pkg)
    inp = _stance_inputs(pkg, root / f"{DM_TRIAL}_new.trc", root / f"{DM_TRIAL}_external_loads.xml",
                         "calcn_r", n, 1, settled=su.table)
    kin, idr = inp["kin"], inp["id"]
    rigid_ms = _rigid_dm_ms(su, kin, inp["loads"])
    reserves = et.setup_reserves(su)
    st = SOSettings(mode="deformable", min_activation=et.DEFORMABLE_MIN_ACTIVATION)
    chunk = max(1, (kin.n + 1) // 2)
    t0 = time.perf_counter()
    run_s, _ = deformable_frames(pkg, kin, idr, reserves, st, chunk=chunk)
    serial_wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_p, _ = deformable_frames(pkg, kin, idr, reserves, replace(st, executor="process", workers=2),
                                 chunk=chunk)
    pool_wall = time.perf_counter() - t0
    ms = 1e3 * run_s.stack("solve_s").astype(float)
    cpu = 1e3 * run_s.stack("cpu_s").astype(float)
    same = all(np.array_equal(run_s.stack(k), run_p.stack(k), equal_nan=True)
               for k in ("activation", "secondary", "tf_total_n", "evaluations"))
    return {"frames": kin.n, "ms": ms, "cpu_ms": cpu, "serial_wall": serial_wall,
            "evaluations": run_s.stack("evaluations").astype(float),
            "pool_wall": pool_wall, "same": same, "rigid_ms": rigid_ms,
            "converged": float(np.mean(run_s.stack("converged").astype(bool)))}


def _rigid_dm_ms(su: Any, kin: Any, loads: Any) -> np.ndarray:
    """Per-frame time (ms) of so-etibia's rigid SO (its rigid-knee variant, reserves and cost)
    on the deformable bench's DM frames: the coordinates the variant keeps, ID on it, SO."""
    from dataclasses import replace

    from readysim_mj.so import SOSettings, id_model, inverse_dynamics, so_model, static_optimization
    from readysim_mj.so import etibia as et

    names = [c["name"] for c in su.variant.meta["coordinates"]]
    missing = [c for c in names if c not in kin.coordinates]
    if missing:
        raise ModelError(f"the DM frames lack the rigid variant's coordinates {missing}")
    cols = [kin.coordinates.index(c) for c in names]
    kv = replace(kin, coordinates=tuple(names), q=kin.q[:, cols], qdot=kin.qdot[:, cols],
                 qddot=kin.qddot[:, cols])
    som = so_model(su.variant, et.setup_reserves(su, su.variant), SOSettings(**et.SO_COST))
    so = static_optimization(som, kv, inverse_dynamics(id_model(su.variant), kv, loads))
    return 1e3 * np.asarray(so.frame_time_s, float)
