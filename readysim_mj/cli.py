"""The `readysim-mj` command line: a thin layer over the stages' functions.

Every verb catches :class:`readysim_mj.errors.ReadySimError` and prints its
message (file, place, what was expected) with exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from readysim_mj import __version__
from readysim_mj.errors import ReadySimError


def _write_json_atomic(doc: dict, path: str | Path) -> None:
    """Write JSON next to its destination, then rename: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=2, sort_keys=False)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _cmd_inspect(args: argparse.Namespace) -> int:
    from readysim_mj.io.dispatch import describe, read_any

    for f in args.files:
        obj = read_any(f)
        print(describe(obj, f))
    return 0


def _cmd_check(kind: str, args: argparse.Namespace) -> int:
    from readysim_mj.checks import CheckContext, available_checks, find_data_dir, run_check
    from readysim_mj.checks.registry import format_report

    if args.name in (None, "list"):
        for n, h in available_checks(kind).items():
            print(f"{n:24s} {h}")
        return 0
    options = {}
    for kv in args.option or []:
        if "=" not in kv:
            raise ReadySimError(f"--option {kv!r}: expected KEY=VALUE")
        k, v = kv.split("=", 1)
        options[k] = v
    if getattr(args, "model", None):
        options["model"] = args.model
    ctx = CheckContext(data_dir=find_data_dir(args.data), options=options, quick=args.quick)
    doc = run_check(kind, args.name, ctx)
    print(format_report(doc))
    if args.json:
        _write_json_atomic(doc, args.json)
        print(f"wrote {args.json}")
    return 0 if doc["passed"] else 1


def _cmd_convert(args: argparse.Namespace) -> int:
    from readysim_mj.mjcf.build import ConvertOptions, convert_osim

    src = Path(args.model)
    if src.suffix.lower() == ".inp":
        from readysim_mj.mjcf.inp_convert import convert_inp

        pkg = convert_inp(src, Path(args.out), units=args.units)
    else:
        opts = ConvertOptions(
            geometry_dirs=tuple(Path(g) for g in args.geometry or ()),
            visual_meshes=not args.no_visual,
            marker_set=Path(args.markers) if args.markers else None,
            cache_dir=Path(args.cache) if args.cache else None,
        )
        pkg = convert_osim(src, Path(args.out), opts)
    m = pkg.model
    kinds: dict[str, int] = {}
    for r in pkg.meta.get("report", []):
        kinds[r["kind"]] = kinds.get(r["kind"], 0) + 1
    print(f"wrote {pkg.path}: {m.nbody - 1} bodies, {m.njnt} joints, {m.ntendon} tendons, {m.nu} actuators, "
          f"{len(pkg.meta.get('markers', []))} markers, {m.neq} equality constraints")
    print("conversion report: " + (", ".join(f"{v} {k}" for k, v in sorted(kinds.items())) or "nothing to report"))
    for r in pkg.meta.get("report", []):
        if r["kind"] in ("approximation", "unsupported"):
            err = f" (error {r['error']:.3g} {r['unit'] or ''})" if r.get("error") is not None else ""
            print(f"  {r['kind']}: {r['item']}: {r['detail']}{err}")
    return 0


def _load_package_or_convert(path: Path, marker_set: Path | None = None):
    """A package folder, ``default`` (the built-in model), or an .osim converted on the fly into
    a temporary package."""
    from readysim_mj.mjcf.package import load_package

    if str(path) == "default" and not path.exists():
        from readysim_mj.mjcf.default_model import load_default

        return load_default()
    if path.is_dir():
        return load_package(path)
    if path.suffix.lower() == ".osim":
        from readysim_mj.mjcf.build import ConvertOptions, convert_osim

        out = Path(tempfile.mkdtemp(prefix="readysim_pkg_"))
        return convert_osim(path, out / "package", ConvertOptions(visual_meshes=False, marker_set=marker_set))
    raise ReadySimError("expected a package folder, an .osim file or 'default'", path)


def _cmd_ik(args: argparse.Namespace) -> int:
    from readysim_mj.ik import run_ik, settings_from_setup, write_marker_errors, write_mot
    from readysim_mj.io.trc import read_trc

    pkg = _load_package_or_convert(Path(args.package))
    trial = read_trc(args.trial)
    kwargs: dict = {}
    if args.setup:
        from readysim_mj.io.setup_xml import read_ik_setup

        kwargs.update(settings_from_setup(read_ik_setup(args.setup)))
    if args.time:
        kwargs["time_range"] = (float(args.time[0]), float(args.time[1]))
    if args.knee:
        from readysim_mj.ik.knee_modes import run_knee_ik

        result = run_knee_ik(pkg, trial, mode=args.knee, source=args.spline, workers=args.workers, **kwargs)
    else:
        result = run_ik(pkg, trial, workers=args.workers, **kwargs)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = Path(args.trial).stem
    write_mot(result, out / f"{stem}_ik.mot")
    write_marker_errors(result, out / f"{stem}_marker_errors.csv")
    import numpy as np

    print(f"IK of {result.n_frames} frames: marker RMS {1e3 * float(np.nanmean(result.rms)):.2f} mm "
          f"(max {1e3 * float(np.nanmax(result.max)):.2f} mm), converged {int(np.sum(result.converged))}/{result.n_frames}")
    print(f"wrote {out / f'{stem}_ik.mot'} and {out / f'{stem}_marker_errors.csv'}")
    if args.rrd:
        from readysim_mj.api import record

        print(f"wrote {record(pkg, result, path=args.rrd, trial=trial)}")
    return 0


def _cmd_scale(args: argparse.Namespace) -> int:
    from readysim_mj.scale import format_factor_table, scale_model

    setup = None
    if args.setup:
        from readysim_mj.io.setup_xml import read_scale_setup

        setup = read_scale_setup(args.setup)
    marker_set = setup.marker_set_file.path if setup is not None and setup.marker_set_file else None
    pkg = _load_package_or_convert(Path(args.package), marker_set)
    result = scale_model(pkg, args.static, args.mass, setup=setup, config=args.config, uniform=args.uniform,
                         mass_distribution=args.mass_distribution, model_pose=args.model_pose, out_dir=Path(args.out))
    print(format_factor_table(result))
    for w in result.warnings:
        print(f"warning: {w}")
    print(f"wrote {result.package_path}")
    if args.rrd:
        print(f"wrote {_record_static(result, args.rrd)}")
    return 0


def _record_static(result, path) -> Path:
    """The scaled model at its static-trial pose with the averaged static markers (one frame)."""
    import numpy as np

    from readysim_mj.viz import RecordFrames, record

    names, values = result.static_coordinates or ((), np.zeros(0))
    st = result.static
    frames = RecordFrames(time=np.zeros(1), q=np.asarray(values, float)[None, :], coordinates=tuple(names),
                          markers=tuple(st.markers), marker_xyz=np.asarray(st.mean, float)[None])
    return record(result.package, frames, path)


def _cmd_view(args: argparse.Namespace) -> int:
    from readysim_mj.viz import view

    path = Path(args.file)
    if not path.is_file():
        raise ReadySimError("recording not found", path)
    view(path, wait=True)
    return 0


def _cmd_so(args: argparse.Namespace) -> int:
    import mujoco
    import numpy as np

    from readysim_mj.so import inverse_dynamics, prepare_kinematics, read_loads, static_optimization
    from readysim_mj.so.problem import SOSettings, read_reserve_actuators, write_so_result

    pkg = _load_package_or_convert(Path(args.package))
    rng = (float(args.time[0]), float(args.time[1])) if args.time else None
    kin = prepare_kinematics(args.ik, pkg.meta, cutoff_hz=args.cutoff, time_range=rng, step=args.step)
    bodies = [mujoco.mj_id2name(pkg.model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(pkg.model.nbody)]
    loads = read_loads(args.loads, kin.time, bodies) if args.loads else None
    idr = inverse_dynamics(pkg, kin, loads)
    reserves = read_reserve_actuators(args.reserves) if args.reserves else None
    settings = SOSettings(cost=args.cost, exponent=args.exponent, mode=args.mode,
                          executor=args.executor, workers=args.workers, chunk=args.chunk,
                          min_activation=args.min_activation)
    res = static_optimization(pkg, kin, idr, reserves=reserves, settings=settings,
                              out_dir=Path(args.out) / "so_frames" if args.mode == "deformable" else None,
                              resume=args.resume)
    paths = write_so_result(res, Path(args.out))
    if args.rrd:
        from readysim_mj.viz import RecordFrames, record

        q = res.solved_q(kin.coordinates, kin.q)
        lig = args.mode == "deformable" and len(res.ligament_names) > 0
        frames = RecordFrames(time=res.time, q=q, coordinates=tuple(kin.coordinates),
                              muscles=tuple(res.muscle_names), activations=res.activation,
                              muscle_forces=res.muscle_force, reserves=tuple(res.reserve_names),
                              reserve_values=res.reserve_force,
                              ligaments=tuple(res.ligament_names) if lig else (),
                              ligament_forces=res.ligament_force if lig else None)
        paths["recording"] = record(pkg, frames, args.rrd)
    print(f"static optimization ({args.mode}) of {len(res.time)} frames: {int(np.sum(res.converged))} converged, "
          f"max torque residual {float(np.nanmax(np.abs(res.torque_residual))):.3g}")
    for p in paths.values():
        print(f"wrote {p}")
    return 0


def _cmd_knee_calibrate(args: argparse.Namespace) -> int:
    from readysim_mj.knee.calibrate import calibrate_contact

    flex = tuple(float(x) for x in args.flexions.split(","))
    res = calibrate_contact(Path(args.package), Path(args.out) if args.out else None, flexions_deg=flex,
                            levels=args.levels)
    for p in res.pairs:
        print(f"{p.name}: per-pair elastic-foundation law {p.law}, margin {p.margin:.4g} m; force error vs the "
              f"elastic foundation max {p.force_rel_err_max:.3f}, rms {p.force_rel_err_rms:.3f} over "
              f"{p.n_samples} poses")
    print(f"wrote {res.package.path} ({res.wall_s:.1f} s)")
    return 0


def _cmd_knee_passive(args: argparse.Namespace) -> int:
    import csv

    import numpy as np

    from readysim_mj.knee.experiments import passive_flexion

    pkg = _load_package_or_convert(Path(args.package))
    sw = passive_flexion(pkg, np.arange(args.start, args.stop + 1e-9, args.step), quad_tone=args.quad_tone)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "passive_flexion.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["knee_flex_deg", *sw.secondary_names, "tf_force_n", "tf_medial_n", "tf_lateral_n",
                    "pf_force_n", "converged"])
        for i, ang in enumerate(sw.angles_deg):
            w.writerow([f"{ang:g}", *[f"{v:.6g}" for v in sw.secondary[i]], f"{sw.tf_force[i]:.4g}",
                        f"{sw.tf_medial[i]:.4g}", f"{sw.tf_lateral[i]:.4g}", f"{sw.pf_force[i]:.4g}",
                        bool(sw.converged[i])])
    print(f"passive flexion: {len(sw.angles_deg)} angles, {int(np.sum(sw.converged))} converged "
          f"(quadriceps tone {sw.quad_tone:g} N); wrote {out / 'passive_flexion.csv'}")
    if args.rrd:
        from readysim_mj.viz import RecordFrames, record

        coords = ("knee_flex_r", *sw.secondary_names)
        q = np.column_stack([np.radians(sw.angles_deg), sw.secondary])
        frames = RecordFrames(time=np.arange(len(sw.angles_deg), dtype=float), q=q, coordinates=coords,
                              ligaments=tuple(sw.ligament_names), ligament_forces=sw.ligament_force)
        print(f"wrote {record(pkg, frames, args.rrd)} (time axis: sweep step)")
    return 0


def _cmd_ik_accuracy(args: argparse.Namespace) -> int:
    from readysim_mj.ik.accuracy import (
        DEFAULT_MODES,
        GaitTrial,
        format_table,
        gait_trial_accuracy,
        read_knee_reference,
    )

    pkg = _load_package_or_convert(Path(args.package))
    ref = read_knee_reference(args.reference, label=Path(args.reference).stem)
    modes = [m for m in DEFAULT_MODES if args.modes is None or m[0] in args.modes.split(",")]
    rows = {}
    for trc in args.trials:
        stem = Path(trc).stem.replace("_new", "")
        grf = Path(args.grf_pattern.format(trial=stem)) if args.grf_pattern else Path(trc).with_name(stem + "_grf.sto")
        xml = Path(args.loads_pattern.format(trial=stem)) if args.loads_pattern else Path(trc).with_name(
            stem + "_external_loads.xml")
        acc = gait_trial_accuracy(pkg, GaitTrial(stem, Path(trc), grf, xml, foot_body=args.foot), ref, modes,
                                  workers=args.workers)
        rows[stem] = acc.report
    print(format_table(rows, "nrmse", title="RMSE / reference excursion per DOF and knee mode (Table 5.1 layout)"))
    print(format_table(rows, "nrmse_centred", title="the same with each mode's mean error removed"))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from readysim_mj.pipeline import run_pipeline

    run_pipeline(Path(args.config), resume=args.resume)
    return 0


def _cmd_compare_dissertation(args: argparse.Namespace) -> int:
    from readysim_mj.reference.compare import compare_dissertation

    out = compare_dissertation(Path(args.out), run_dir=Path(args.run) if args.run else None,
                               results_dir=Path(args.results) if args.results else None)
    print(f"{out['reproduced']} of {out['records']} records with a number of ours; findings checked "
          f"{out['findings_checked']}, holding {out['findings_hold']}; wrote {args.out}/comparison.md")
    return 0


def _cmd_compare_abaqus(args: argparse.Namespace) -> int:
    from readysim_mj.reference.abaqus_export import compare_abaqus, summary

    res = compare_abaqus(Path(args.export), Path(args.run), Path(args.map), Path(args.out) if args.out else None)
    print(json.dumps(summary(res), indent=1, default=float))
    return 0


def _cmd_muscles_fit(args: argparse.Namespace) -> int:
    from readysim_mj.muscles.fit import fit_package

    res = fit_package(Path(args.package), Path(args.out) if args.out else None, quick=args.quick)
    print(f"fitted {len(res.fits)} MuJoCo muscles to the Hill model: RMS of (F_mujoco - F_hill)/F0 median "
          f"{res.median:.4f}, max {res.max:.4f} ({res.wall_s:.1f} s); wrote {res.package_path}")
    for f in res.fits:
        if not f.matched:
            print(f"  {f.name}: not matched ({f.reason})")
    return 0


def _cmd_muscles_calibrate(args: argparse.Namespace) -> int:
    from readysim_mj.muscles.strength import cli_muscles_calibrate

    return cli_muscles_calibrate(args)


def _cmd_muscles_chapter3(args: argparse.Namespace) -> int:
    from readysim_mj.muscles.chapter3 import cli_chapter3

    return cli_chapter3(args)


def _gap_twin_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--package", default="default", help="package folder or 'default' (built-in model)")
    p.add_argument("--effect", action="append", metavar="NAME=MAGNITUDE",
                   help="withheld effect (repeatable; NAME.param=VALUE sets one parameter)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--marker-mm", type=float, default=2.0, help="marker noise sd (mm)")
    p.add_argument("--kin-deg", type=float, default=0.5, help="knee rotation noise sd (deg)")
    p.add_argument("--kin-mm", type=float, default=0.5, help="knee translation noise sd (mm)")
    p.add_argument("--force-pct", type=float, default=5.0, help="torque/activation noise (%% of RMS)")
    p.add_argument("--frames-per-cycle", type=int, default=40)
    p.add_argument("--truth-contact", choices=("ef", "model"), default="ef",
                   help="knee contact law of the truth for ligament/cartilage/deformability effects: "
                        "the elastic foundation (default) or the model's own")
    p.add_argument("--diagnose", action="store_true", help="also diagnose it into OUT/diagnosis")
    p.add_argument("-o", "--out", required=True, help="twin folder to write")


def _gap_diagnose_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("twin", help="a folder written by 'gap twin'")
    p.add_argument("--package", default=None, help="baseline package (default: the one the twin names)")
    p.add_argument("--effects", default=None, help="comma-separated candidate effects (default: all)")
    p.add_argument("--workers", type=int, default=1, help="processes for screening and fits")
    p.add_argument("-o", "--out", required=True, help="report folder")


def _cmd_gap_twin(args: argparse.Namespace) -> int:
    from readysim_mj.gap.cli import cli_gap_twin

    return cli_gap_twin(args)


def _cmd_gap_diagnose(args: argparse.Namespace) -> int:
    from readysim_mj.gap.cli import cli_gap_diagnose

    return cli_gap_diagnose(args)


def _cmd_demo(args: argparse.Namespace) -> int:
    from readysim_mj.demo import run_demo

    return run_demo(out_dir=Path(args.out))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="readysim-mj",
        description="Subject-specific lower-limb musculoskeletal simulation with a deformable knee, on MuJoCo.",
    )
    p.add_argument("--version", action="version", version=f"readysim-mj {__version__}")
    sub = p.add_subparsers(dest="verb", metavar="VERB")

    pi = sub.add_parser("inspect", help="summarise any supported file (TRC, MOT/STO, CSV, OpenSim XML, .osim, VTP/STL, C3D)")
    pi.add_argument("files", nargs="+", help="files to summarise")
    pi.set_defaults(func=_cmd_inspect)

    for kind, helptext in (("validate", "run a named validation check"), ("bench", "run a named benchmark")):
        pc = sub.add_parser(kind, help=helptext + " ('list' lists them)")
        pc.add_argument("name", nargs="?", help="check name, or 'list'")
        pc.add_argument("--json", metavar="PATH", help="write the result document here")
        pc.add_argument("--data", metavar="DIR", help="shared data folder (default: ../shared/data beside the repository)")
        pc.add_argument("--model", help="model the check runs on, where it takes one")
        pc.add_argument("--quick", action="store_true", help="reduced version (fewer poses, frames, trials), as the tests run")
        pc.add_argument("--option", action="append", metavar="KEY=VALUE", help="check-specific option")
        pc.set_defaults(func=lambda a, k=kind: _cmd_check(k, a))

    pv = sub.add_parser("convert", help="convert an OpenSim .osim (or Abaqus .inp knee) into a ModelPackage")
    pv.add_argument("model", help="MODEL.osim or KNEE.inp")
    pv.add_argument("-o", "--out", required=True, help="output package folder")
    pv.add_argument("--geometry", action="append", metavar="DIR", help="extra folder to search for meshes")
    pv.add_argument("--markers", metavar="XML", help="a MarkerSet XML whose markers are added")
    pv.add_argument("--no-visual", action="store_true", help="leave out the visual bone meshes")
    pv.add_argument("--cache", metavar="DIR", help="cache for convex decompositions and path fits")
    pv.add_argument("--units", default="m", choices=["m", "mm"], help="length unit of an .inp file")
    pv.set_defaults(func=_cmd_convert)

    pk = sub.add_parser("ik", help="marker inverse kinematics of a trial (TRC) on a package or .osim")
    pk.add_argument("--rrd", metavar="PATH", help="also write a rerun recording (readysim-mj view PATH)")
    pk.add_argument("package", help="package folder or .osim")
    pk.add_argument("trial", help="marker trial (.trc)")
    pk.add_argument("-o", "--out", required=True, help="output folder")
    pk.add_argument("--setup", metavar="XML", help="OpenSim IK setup: marker weights, coordinate tasks, time range")
    pk.add_argument("--time", nargs=2, metavar=("START", "END"), help="time range (s)")
    pk.add_argument("--workers", type=int, default=1, help="process-pool workers (frames split in chunks)")
    pk.add_argument("--knee", choices=["free", "rotations", "spline", "settled", "model"],
                    help="knee mode: secondary DOFs from markers (free), splines, or the settled equilibrium")
    pk.add_argument("--spline", default="walker1988", choices=["walker1988", "hssr"],
                    help="spline source of the rotations/spline modes")
    pk.set_defaults(func=_cmd_ik)

    ps = sub.add_parser("scale", help="scale a package to a subject from a static marker trial")
    ps.add_argument("--rrd", metavar="PATH", help="also write a rerun recording (readysim-mj view PATH)")
    ps.add_argument("package", help="package folder or .osim")
    ps.add_argument("static", help="static trial (.trc)")
    ps.add_argument("--mass", type=float, required=True, help="subject mass (kg)")
    g = ps.add_mutually_exclusive_group()
    g.add_argument("--setup", metavar="XML", help="OpenSim Scale setup (marker pairs, weights, time range)")
    g.add_argument("--config", metavar="TOML", help="scale config (marker pairs per segment and axis)")
    ps.add_argument("--uniform", action="store_true", help="one factor per segment instead of per axis")
    ps.add_argument("--mass-distribution", default="proportional", choices=["proportional", "hanavan"])
    ps.add_argument("--model-pose", default="default", choices=["default", "static"],
                    help="measure model distances at the default pose (OpenSim) or the static trial's IK pose")
    ps.add_argument("-o", "--out", required=True, help="output package folder")
    ps.set_defaults(func=_cmd_scale)

    po = sub.add_parser("so", help="static optimization of muscle forces over an IK motion")
    po.add_argument("--rrd", metavar="PATH", help="also write a rerun recording (readysim-mj view PATH)")
    po.add_argument("package", help="package folder or .osim")
    po.add_argument("--ik", required=True, metavar="MOT", help="IK coordinates (.mot)")
    po.add_argument("--loads", metavar="XML", help="OpenSim ExternalLoads XML (force plates)")
    po.add_argument("--reserves", metavar="XML", help="reserve/residual actuators (OpenSim ForceSet XML)")
    po.add_argument("--mode", default="rigid", choices=["rigid", "deformable"])
    po.add_argument("--cost", default="activation", choices=["activation", "stress"],
                    help="sum a^p (OpenSim) or sum (F/PCSA)^p (the dissertation)")
    po.add_argument("--exponent", type=float, default=2.0)
    po.add_argument("--cutoff", type=float, default=6.0, help="low-pass cut-off of the coordinates (Hz)")
    po.add_argument("--time", nargs=2, metavar=("START", "END"))
    po.add_argument("--step", type=int, default=1, help="keep every STEP-th frame")
    po.add_argument("--executor", default="serial",
                    help="deformable frames: serial, process (a local pool), dask (local cluster) or dask://HOST:PORT")
    po.add_argument("--workers", type=int, default=None, help="pool / local Dask workers")
    po.add_argument("--chunk", type=int, default=None,
                    help="deformable: frames per warm-started chain, the unit a worker takes "
                         "(default 32; the results depend on it, not on the workers)")
    po.add_argument("--min-activation", type=float, default=0.0, metavar="A",
                    help="lower bound of the activations (muscle tone; default 0). A deformable "
                         "knee wants the floor its .osim declares (lenhart2015, DM: 0.01): with "
                         "the quadriceps off the patella is held by nothing and rolls off")
    po.add_argument("--resume", action="store_true",
                    help="deformable: continue a killed run from its per-frame checkpoints")
    po.add_argument("-o", "--out", required=True, help="output folder")
    po.set_defaults(func=_cmd_so)

    pkn = sub.add_parser("knee", help="deformable-knee tools")
    knee_sub = pkn.add_subparsers(dest="knee_verb", metavar="KNEE_VERB", required=True)
    pkc = knee_sub.add_parser("calibrate", help="fit MuJoCo soft contact to the elastic foundation, per pair")
    pkc.add_argument("package", help="package folder (with contact meshes)")
    pkc.add_argument("-o", "--out", help="write the calibrated package here (default: replace in place)")
    pkc.add_argument("--flexions", default="0,30,60,90", help="knee flexions of the sweep, deg (comma-separated)")
    pkc.add_argument("--levels", type=int, default=7, help="force levels per flexion")
    pkc.set_defaults(func=_cmd_knee_calibrate)
    pkp = knee_sub.add_parser("passive", help="passive flexion sweep with the secondary DOFs settled")
    pkp.add_argument("--rrd", metavar="PATH", help="also write a rerun recording (readysim-mj view PATH)")
    pkp.add_argument("package", help="package folder or .osim")
    pkp.add_argument("-o", "--out", required=True)
    pkp.add_argument("--start", type=float, default=0.0)
    pkp.add_argument("--stop", type=float, default=120.0)
    pkp.add_argument("--step", type=float, default=5.0)
    pkp.add_argument("--quad-tone", type=float, default=20.0, help="quadriceps tone holding the patella (N)")
    pkp.set_defaults(func=_cmd_knee_passive)

    pr = sub.add_parser("run", help="whole pipeline from a TOML config: scale -> IK -> SO -> recording -> report")
    pr.add_argument("config", help="pipeline config (.toml)")
    pr.add_argument("--resume", action="store_true", help="reuse finished stages and frame checkpoints in the run folder")
    pr.set_defaults(func=_cmd_run)

    pcm = sub.add_parser("compare", help="compare with the dissertation's Abaqus results or a user's Abaqus export")
    cmp_sub = pcm.add_subparsers(dest="compare_verb", metavar="WHAT", required=True)
    pcd = cmp_sub.add_parser("dissertation", help="side-by-side table and figures vs the dissertation's numbers")
    pcd.add_argument("-o", "--out", required=True)
    pcd.add_argument("--run", help="a pipeline run folder whose results join the comparison")
    pcd.add_argument("--results", help="a folder of `readysim-mj validate|bench NAME --json FILE` outputs "
                     "(ik-fluoro, chapter3, strength, so-healthy, bench so ...) whose numbers join it")
    pcd.set_defaults(func=_cmd_compare_dissertation)
    pca = cmp_sub.add_parser("abaqus", help="time series exported from an Abaqus .odb vs a run of ours")
    pca.add_argument("export", help="exported CSV (time plus channels)")
    pca.add_argument("--run", required=True, help="pipeline run folder")
    pca.add_argument("--map", required=True, help="TOML mapping export columns to our channels")
    pca.add_argument("-o", "--out", help="write the table and overlay plots here")
    pca.set_defaults(func=_cmd_compare_abaqus)

    pmu = sub.add_parser("muscles", help="muscle tools")
    mus_sub = pmu.add_subparsers(dest="muscles_verb", metavar="MUSCLES_VERB", required=True)
    pmf = mus_sub.add_parser("fit", help="tune the MuJoCo muscle actuators to the Hill model")
    pmf.add_argument("package", help="package folder")
    pmf.add_argument("-o", "--out", help="write the fitted package here (default: in place)")
    pmf.add_argument("--quick", action="store_true", help="a coarser pose grid")
    pmf.set_defaults(func=_cmd_muscles_fit)
    pmc = mus_sub.add_parser("calibrate", help="adjust tendon slack lengths and max isometric forces to "
                             "isometric torque curves (Anderson 2007 or a CSV), chapter 3 protocol")
    pmc.add_argument("package", help="model package folder")
    pmc.add_argument("--target", default="anderson",
                     help="'anderson' (Anderson 2007, needs --sex --age --mass --height) or a CSV "
                          "with columns flexion_deg, extension_nm, flexion_nm")
    pmc.add_argument("--sex", default="mean", help="male, female or mean (Anderson target)")
    pmc.add_argument("--age", default="0", help="age in years or group 0 (18-25), 1 (55-65), 2 (65+)")
    pmc.add_argument("--mass", type=float, default=None, help="body mass [kg] (Anderson target)")
    pmc.add_argument("--height", type=float, default=None, help="height [m] (Anderson target)")
    pmc.add_argument("--data", default=None, help="shared data folder (default: ../shared/data)")
    pmc.add_argument("-o", "--out", required=True, help="output package folder")
    pmc.add_argument("--quick-fit", action="store_true", help="coarser MuJoCo actuator refit")
    pmc.set_defaults(func=_cmd_muscles_calibrate)
    pm3 = mus_sub.add_parser("chapter3", help="max isometric flexion/extension with the deformable vs the "
                             "prescribed knee: torques, passive vs active moment arms, tibial AP translation")
    pm3.add_argument("package", help="model package folder (a converted lenhart2015 or another deformable knee)")
    pm3.add_argument("--out", default="chapter3", help="output folder for chapter3.md/.json/.png/_curves.csv")
    pm3.add_argument("--angles", default=None, help="knee flexion angles in deg, comma separated "
                     "(default: 5,15,30,45,60,75,90,105,120)")
    pm3.add_argument("--quick", action="store_true", help="three angles only")
    pm3.add_argument("--df", type=float, default=10.0, help="force perturbation of the moment arms [N]")
    pm3.add_argument("--no-moment-arms", action="store_true", help="torques and AP translation only")
    pm3.set_defaults(func=_cmd_muscles_chapter3)

    pg = sub.add_parser("gap", help="sim-to-real gap diagnosis")
    gap_sub = pg.add_subparsers(dest="gap_verb", metavar="GAP_VERB", required=True)
    pgt = gap_sub.add_parser("twin", help="write 'measured' data of a richer model with effects withheld "
                             "(--diagnose: also diagnose it with the baseline model)")
    _gap_twin_arguments(pgt)
    pgt.set_defaults(func=_cmd_gap_twin)
    pgd = gap_sub.add_parser("diagnose", help="diagnose a saved twin (or measurement) with the baseline model")
    _gap_diagnose_arguments(pgd)
    pgd.set_defaults(func=_cmd_gap_diagnose)

    pw = sub.add_parser("view", help="open a .rrd recording in the rerun viewer (needs a desktop)")
    pw.add_argument("file", help="recording (.rrd)")
    pw.set_defaults(func=_cmd_view)

    pka = sub.add_parser("ik-accuracy", help="knee kinematics of each knee mode vs a reference over gait cycles "
                         "(also spelled 'ik accuracy')")
    pka.add_argument("package", help="package folder or .osim")
    pka.add_argument("--trials", nargs="+", required=True, metavar="TRC", help="gait trials (.trc)")
    pka.add_argument("--reference", required=True, help="reference knee kinematics (.sto, time = %% of cycle)")
    pka.add_argument("--grf-pattern", help="force-plate file per trial, e.g. 'data/{trial}_grf.sto'")
    pka.add_argument("--loads-pattern", help="ExternalLoads XML per trial, e.g. 'data/{trial}_external_loads.xml'")
    pka.add_argument("--foot", default="calcn_r", help="body whose force plate defines the gait cycle")
    pka.add_argument("--modes", help="comma-separated subset of free,rotW,rotH,splW,splH,settled,model")
    pka.add_argument("--workers", type=int, default=1)
    pka.set_defaults(func=_cmd_ik_accuracy)

    pd = sub.add_parser("demo", help="run the built-in demo end to end")
    pd.add_argument("-o", "--out", default="readysim_demo", help="output folder (default: ./readysim_demo)")
    pd.set_defaults(func=_cmd_demo)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:2] == ["ik", "accuracy"]:  # the two-word spelling of ik-accuracy
        argv = ["ik-accuracy", *argv[2:]]
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except ReadySimError as e:
        print(f"readysim-mj: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("readysim-mj: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
