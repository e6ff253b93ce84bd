"""`readysim-mj run CONFIG.toml`: model -> scale -> IK -> SO -> knee loads -> recording -> report.

Every stage writes its outputs into the run folder (``[output] dir``) and records, in
``state.json``, a key: the hash of its settings, of the files it reads and of the key of
the stage before it. ``resume=True`` reuses a stage whose key is unchanged and whose outputs
are on disk; IK and SO run frame by frame through :func:`readysim_mj.parallel.run_frames`,
whose per-frame checkpoints (``trials/NAME/ik_frames``, ``so_frames``) let a killed run go on
from the last finished frame. ``resume=False`` starts every stage over.

Run folder::

    state.json              stage keys and timings
    model/                  the converted package (.osim source)
    scaled/                 the scaled package; scale_factors.csv, scale.json
    trials/NAME/            NAME_ik.mot, NAME_marker_errors.csv, NAME_ik.npz,
                            so_activation.sto, so_force.sto, so_frames.csv, so_summary.json,
                            so.npz, knee_loads.csv, knee_loads.npz, NAME.rrd
    report.md, figures/*.png, summary.json

Knee loads: ligament tensions (MuJoCo's tendon springs, the Blankevoort law) and articular
contact forces (the knee solver's contact law: the elastic foundation of the contact meshes,
else MuJoCo's soft contact) at each frame's pose: the IK pose in rigid mode, the solved
secondary pose in deformable mode. Rigid mode adds the tibiofemoral joint reaction of the SO
(``tf_reaction``, :mod:`readysim_mj.so.reaction`), the TF force a rigid knee has: the IK
pose's overlap is not a load.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import FormatError, ModelError, ReadySimError
from readysim_mj.pipeline.config import PipelineConfig, TrialConfig, read_config

__all__ = [
    "KneeLoads",
    "PipelineResult",
    "TrialResult",
    "format_summary",
    "knee_loads",
    "model_mass",
    "rigid_reaction",
    "progress",
    "run_pipeline",
    "so_frame",
    "so_init",
    "so_task",
    "zero_markers",
]

# the contact entry of the rigid SO's tibiofemoral joint reaction (readysim_mj.so.reaction)
REACTION_NAME = "tf_reaction"
STATE_FILE = "state.json"
STATE_FORMAT = "readysim-mj-pipeline"
GRAVITY = 9.80665


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True, eq=False)
class KneeLoads:
    """Ligament and articular contact loads per frame (n frames).

    ligament_names, ligament_force (n, L) N; contact_names; contact_force (n, P, 3) N, the
    force on the pair's second (casting/tibial/patellar) side, world frame; contact_cop
    (n, P, 3) m (NaN without contact); contact_count (n, P) contacts (MuJoCo's, or the
    elastic foundation's triangles in contact); body_weight_n; contact_law: "elastic
    foundation" or "mujoco" ('' without pairs); tf_reaction_n (n, 3) N: total, medial,
    lateral compressive force of the rigid SO's tibiofemoral joint reaction (its vector is the
    entry ``REACTION_NAME`` of the contacts), None without one; tf_pairs: the tibiofemoral
    pairs among the contacts."""

    time: np.ndarray
    ligament_names: tuple[str, ...]
    ligament_force: np.ndarray
    contact_names: tuple[str, ...]
    contact_force: np.ndarray
    contact_cop: np.ndarray
    contact_count: np.ndarray
    body_weight_n: float
    contact_law: str = ""
    tf_reaction_n: np.ndarray | None = None
    tf_pairs: tuple[str, ...] = ()

    @property
    def contact_magnitude(self) -> np.ndarray:
        """(n, P) |F| in N."""
        return np.linalg.norm(self.contact_force, axis=2)

    def tf_force(self) -> tuple[np.ndarray, str] | None:
        """(n,) tibiofemoral force in N and where it comes from: the joint reaction's
        compressive total when there is one, else the tibiofemoral pairs' (|sum of their
        vectors|); None when neither is there."""
        if self.tf_reaction_n is not None:
            return np.asarray(self.tf_reaction_n, float)[:, 0], REACTION_NAME
        cols = [j for j, nm in enumerate(self.contact_names) if nm in set(self.tf_pairs)]
        if not cols:
            return None
        return np.linalg.norm(self.contact_force[:, cols].sum(axis=1), axis=1), "+".join(
            self.contact_names[j] for j in cols)


@dataclass(frozen=True, eq=False)
class TrialResult:
    """One dynamic trial through the stages: ik (IKResult), kinematics (filtered, the SO's
    frames), loads (ExternalLoadSet), inverse_dynamics (IDResult), so (SOResult), knee
    (KneeLoads), marker_xyz (n, m, 3) m of ``ik.markers`` at the SO's frames, recording path,
    files written, stage_s (seconds per stage, 0 where reused), notes."""

    name: str
    ik: Any
    kinematics: Any
    loads: Any
    inverse_dynamics: Any
    so: Any
    knee: KneeLoads
    marker_xyz: np.ndarray
    recording: Path | None
    files: dict[str, Path]
    stage_s: dict[str, float]
    notes: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class PipelineResult:
    """A whole run: config, out_dir, package (the model the trials ran on), mass_kg,
    scale_table (factor rows, empty without scaling), scale_warnings, trials, report and
    figures (None / () when not written), summary (one row per trial), reused (stages taken
    from an earlier run), stage_s, wall_s, notes."""

    config: PipelineConfig
    out_dir: Path
    package: Any
    mass_kg: float
    scale_table: tuple[dict[str, Any], ...]
    scale_warnings: tuple[str, ...]
    trials: tuple[TrialResult, ...]
    report: Path | None
    figures: tuple[Path, ...]
    summary: tuple[dict[str, Any], ...]
    reused: tuple[str, ...]
    stage_s: dict[str, float]
    wall_s: float
    notes: tuple[str, ...] = ()


# ----------------------------------------------------------------------------- progress


def progress(items: Iterable[Any], total: int, label: str, enabled: bool = True) -> Iterator[Any]:
    """Yield ``items`` while drawing ``label i/total`` on stderr (in place on a terminal,
    every 2 s otherwise)."""
    tty = enabled and sys.stderr.isatty()
    t0 = last = time.perf_counter()
    i = 0
    for i, x in enumerate(items, 1):
        yield x
        now = time.perf_counter()
        if enabled and (tty or now - last >= 2.0) and i < total:
            last = now
            width = 24
            fill = int(width * i / max(total, 1))
            msg = f"{label} [{'#' * fill}{'.' * (width - fill)}] {i}/{total}"
            print(("\r" if tty else "") + msg, end="" if tty else "\n", file=sys.stderr, flush=True)
    if enabled:
        msg = f"{label} [{'#' * 24}] {i}/{total} ({time.perf_counter() - t0:.1f} s)"
        print(("\r" if tty else "") + msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- state


def _hash_file(p: Path | None, h: Any) -> None:
    if p is None:
        h.update(b"-")
        return
    p = Path(p)
    h.update(str(p).encode())
    if p.is_file():
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    elif p.is_dir():
        for q in sorted(p.rglob("*")):
            if q.is_file() and q.name in ("model.xml", "readysim.json"):
                h.update(q.name.encode())
                h.update(q.read_bytes())


def _plain(o: Any) -> Any:
    if is_dataclass(o) and not isinstance(o, type):
        return {f.name: _plain(getattr(o, f.name)) for f in fields(o)}
    if isinstance(o, Mapping):
        return {str(k): _plain(v) for k, v in sorted(o.items(), key=lambda kv: str(kv[0]))}
    if isinstance(o, list | tuple):
        return [_plain(v) for v in o]
    if isinstance(o, Path):
        return str(o)
    return o


def _key(*parts: Any, files: Sequence[Path | None] = ()) -> str:
    h = hashlib.sha256()
    h.update(json.dumps(_plain(list(parts)), sort_keys=True, default=str).encode())
    for f in files:
        _hash_file(f, h)
    return h.hexdigest()[:20]


class _State:
    """``state.json``: per stage its key and seconds; written after every stage."""

    def __init__(self, out: Path, resume: bool) -> None:
        self.path = out / STATE_FILE
        self.stages: dict[str, dict[str, Any]] = {}
        self.reused: list[str] = []
        if resume and self.path.is_file():
            try:
                doc = json.loads(self.path.read_text(encoding="utf-8"))
            except (OSError, ValueError) as e:
                raise FormatError(f"cannot read the run state ({e}); run without --resume", self.path) from None
            if not isinstance(doc, dict) or doc.get("format") != STATE_FORMAT:
                raise FormatError(f"not a pipeline state file; expected format {STATE_FORMAT!r}", self.path)
            self.stages = dict(doc.get("stages", {}))

    def fresh(self, stage: str, key: str, outputs: Sequence[Path]) -> bool:
        """True when ``stage`` finished earlier with ``key`` and its outputs still exist."""
        s = self.stages.get(stage)
        ok = bool(s and s.get("key") == key and s.get("done") and all(Path(p).exists() for p in outputs))
        if ok:
            self.reused.append(stage)
        return ok

    def same_key(self, stage: str, key: str) -> bool:
        s = self.stages.get(stage)
        return bool(s and s.get("key") == key)

    def start(self, stage: str, key: str) -> None:
        self.stages[stage] = {"key": key, "done": False}
        self._write()

    def done(self, stage: str, key: str, seconds: float) -> None:
        self.stages[stage] = {"key": key, "done": True, "s": seconds}
        self._write()

    def _write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"format": STATE_FORMAT, "stages": self.stages}, indent=1), encoding="utf-8")
        os.replace(tmp, self.path)


# ----------------------------------------------------------------------------- npz of results


def _save_npz(obj: Any, path: Path) -> None:
    """A frozen result dataclass as NPZ: arrays as they are, the rest as JSON (never pickle)."""
    arrays: dict[str, np.ndarray] = {}
    other: dict[str, Any] = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, np.ndarray):
            arrays[f.name] = v
        else:
            other[f.name] = _plain(v)
    arrays["__json__"] = np.array(json.dumps(other))
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _load_npz(cls: type, path: Path, convert: Mapping[str, Any] | None = None) -> Any:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise FormatError(f"cannot read a saved stage result ({e}); run without --resume", path) from None
    other = json.loads(str(data.pop("__json__")))
    kw: dict[str, Any] = dict(data)
    for k, v in other.items():
        if convert and k in convert:
            kw[k] = convert[k](v)
        elif isinstance(v, list):
            kw[k] = tuple(v)
        else:
            kw[k] = v
    return cls(**kw)


# ----------------------------------------------------------------------------- model


def model_mass(pkg: Any) -> float:
    """The model's total mass, kg (``meta['provenance']['total_mass_kg']``, else the sum of
    the MuJoCo body masses)."""
    prov = pkg.meta.get("provenance", {}) or {}
    m = prov.get("total_mass_kg")
    if m:
        return float(m)
    return float(np.sum(pkg.model.body_mass))


def _body_weight(pkg: Any) -> float:
    c = pkg.meta.get("contact") or {}
    bw = c.get("body_weight_n") if isinstance(c, Mapping) else None
    if bw:
        return float(bw)
    return model_mass(pkg) * GRAVITY


def so_floor(cfg: PipelineConfig) -> tuple[float, str]:
    """The SO's activation floor and why ('' for the plain 0): so.min_activation when given;
    else, in deformable mode with an .osim source, the floor the model declares
    (:func:`readysim_mj.so.declared_activation_floor`: with the quadriceps off nothing holds a
    deformable knee's patella, which rolls off); else 0, as OpenSim's SO."""
    so, mc = cfg.so, cfg.model
    if so.min_activation is not None:
        return float(so.min_activation), "so.min_activation"
    if so.mode == "deformable" and mc.kind == "osim" and mc.path is not None:
        from readysim_mj.so import declared_activation_floor

        floor = declared_activation_floor(mc.path)
        return floor, f"the floor {mc.path.name} declares for its muscles" if floor else ""
    return 0.0, ""


def _load_model(cfg: PipelineConfig, out: Path, state: _State, resume: bool) -> tuple[Any, str, float]:
    from readysim_mj.mjcf.package import load_package

    mc = cfg.model
    t0 = time.perf_counter()
    if mc.kind == "default":
        from readysim_mj.mjcf.default_model import default_package_path

        path = default_package_path()
        return load_package(path), _key("default", files=[path]), 0.0
    if mc.kind == "package":
        assert mc.path is not None
        return load_package(mc.path), _key("package", files=[mc.path]), 0.0
    from readysim_mj.mjcf.build import ConvertOptions, convert_osim

    assert mc.path is not None
    key = _key("osim", mc, files=[mc.path, mc.marker_set])
    dest = out / "model"
    if resume and state.fresh("model", key, [dest / "model.xml"]):
        return load_package(dest), key, 0.0
    state.start("model", key)
    print(f"converting {mc.path.name} ...", file=sys.stderr, flush=True)
    pkg = convert_osim(mc.path, dest, ConvertOptions(geometry_dirs=mc.geometry, visual_meshes=mc.visual_meshes,
                                                     marker_set=mc.marker_set, cache_dir=mc.cache))
    s = time.perf_counter() - t0
    state.done("model", key, s)
    return pkg, key, s


def _scale(cfg: PipelineConfig, pkg: Any, mass: float, model_key: str, out: Path, state: _State,
           resume: bool) -> tuple[Any, str, tuple[dict[str, Any], ...], tuple[str, ...], float]:
    from readysim_mj.mjcf.package import load_package
    from readysim_mj.scale import factor_table, scale_model

    sc = cfg.scale
    if not sc.enabled:
        return pkg, model_key, (), (), 0.0
    key = _key("scale", sc, mass, model_key, files=[sc.static, sc.setup, sc.config])
    dest = out / "scaled"
    info = out / "scale.json"
    if resume and state.fresh("scale", key, [dest / "model.xml", info]):
        doc = json.loads(info.read_text(encoding="utf-8"))
        return load_package(dest), key, tuple(doc["factors"]), tuple(doc["warnings"]), 0.0
    state.start("scale", key)
    t0 = time.perf_counter()
    print(f"scaling to {sc.static.name if sc.static else '?'} ({mass:.1f} kg) ...", file=sys.stderr, flush=True)
    res = scale_model(pkg, sc.static, mass, setup=sc.setup, config=sc.config,
                      pairs={k: list(v) for k, v in sc.pairs.items()} or None, uniform=sc.uniform,
                      mass_distribution=sc.mass_distribution, time_range=sc.time_range, out_dir=dest,
                      place_markers=sc.place_markers, model_pose=sc.model_pose)
    rows = tuple(factor_table(res))
    with open(out / "scale_factors.csv", "w", encoding="utf-8") as fh:
        fh.write("segment,axis,factor,source,pairs\n")
        for r in rows:
            fh.write(f"{r['segment']},{r['axis']},{r['factor']!r},\"{r['source']}\",\"{r['pairs']}\"\n")
    info.write_text(json.dumps({"factors": list(rows), "warnings": list(res.warnings),
                                "marker_rmse_placed_m": res.marker_rmse_placed}, indent=1), encoding="utf-8")
    s = time.perf_counter() - t0
    state.done("scale", key, s)
    return res.package, key, rows, tuple(res.warnings), s


# ----------------------------------------------------------------------------- IK


def zero_markers(trial: Any, time_range: Sequence[float] | None = None) -> tuple[str, ...]:
    """Markers whose every sample in the time range is exactly zero or missing (placeholders
    of static-only markers in some TRC files): they carry no information."""
    t = np.asarray(trial.time, float)
    keep = np.ones(t.shape[0], bool)
    if time_range is not None:
        keep = (t >= time_range[0] - 1e-9) & (t <= time_range[1] + 1e-9)
    xyz = np.asarray(trial.xyz, float)[keep]
    dead = np.all(np.nan_to_num(xyz, nan=0.0) == 0.0, axis=(0, 2))
    return tuple(m for m, d in zip(trial.markers, dead, strict=True) if d)


def ik_init_meta(package_path, meta_path, trial_markers, weights, coordinate_tasks, accuracy, max_iterations):
    """Worker state of a knee-mode IK: the package's MuJoCo model with the variant metadata
    (``meta_path``, JSON) and its frame solver."""
    from readysim_mj.ik.solve import _FrameSolver, prepare_problem
    from readysim_mj.mjcf.package import ModelPackage, load_package

    pkg = load_package(package_path)
    meta = json.loads(Path(meta_path).read_text(encoding="utf-8"))
    variant = ModelPackage(path=pkg.path, model=pkg.model, spec=pkg.spec, meta=meta)
    ct = {k: (v[0], v[1]) for k, v in (coordinate_tasks or {}).items()}
    problem = prepare_problem(variant, list(trial_markers), weights, ct, accuracy, max_iterations)
    return _FrameSolver(variant.model, variant.meta, problem)


def _ik_settings(cfg: PipelineConfig, pkg: Any, trial: Any, tc: TrialConfig, notes: list[str]) -> dict[str, Any]:
    kw: dict[str, Any] = {"weights": None, "coordinate_tasks": {}, "accuracy": cfg.ik.accuracy}
    if cfg.ik.setup is not None:
        from readysim_mj.ik import settings_from_setup
        from readysim_mj.io.setup_xml import read_ik_setup

        s = settings_from_setup(read_ik_setup(cfg.ik.setup))
        kw["weights"], kw["coordinate_tasks"] = s["weights"], s["coordinate_tasks"]
        kw["accuracy"] = s["accuracy"]
    dead = zero_markers(trial, tc.time_range)
    if cfg.ik.weights or dead:
        base = kw["weights"]
        if base is None:
            base = {m["name"]: float(m.get("weight", 1.0)) for m in pkg.meta.get("markers", [])}
        w = dict(base)
        w.update(cfg.ik.weights)
        for m in dead:
            if w.get(m, 0.0) > 0:
                notes.append(f"marker {m}: all samples zero or missing in the trial: weight 0")
            w[m] = 0.0
        kw["weights"] = w
    return kw


def _ik_package(cfg: PipelineConfig, pkg: Any, tdir: Path) -> tuple[Any, Path | None]:
    """(the package IK fits, the JSON of its metadata when it is a knee-mode variant)."""
    if cfg.ik.knee == "model":
        return pkg, None
    try:
        from readysim_mj.ik.knee_modes import knee_mode_package
    except ImportError:
        raise ReadySimError(f"ik.knee = {cfg.ik.knee!r} needs readysim_mj.ik.knee_modes, absent from this "
                            "build; expected ik.knee = 'model'", cfg.path, element="ik.knee") from None
    settled = None
    if cfg.ik.knee_table is not None:
        from readysim_mj.ik.knee_modes import SettledTable

        settled = SettledTable.load(cfg.ik.knee_table)
    variant = knee_mode_package(pkg, cfg.ik.knee, settled=settled)
    meta_path = tdir / f"ik_meta_{cfg.ik.knee}.json"
    from readysim_mj.mjcf.package import _json_default

    meta_path.write_text(json.dumps(variant.meta, default=_json_default), encoding="utf-8")
    return variant, meta_path


def _run_ik_stage(cfg: PipelineConfig, pkg: Any, trial: Any, tc: TrialConfig, tdir: Path, key: str,
                  resume: bool, notes: list[str]) -> Any:
    from readysim_mj.ik.solve import IKResult, prepare_problem
    from readysim_mj.parallel import FrameTask, run_frames

    kw = _ik_settings(cfg, pkg, trial, tc, notes)
    variant, meta_path = _ik_package(cfg, pkg, tdir)
    problem = prepare_problem(variant, list(trial.markers), kw["weights"], kw["coordinate_tasks"],
                              kw["accuracy"], cfg.ik.max_iterations)
    t = np.asarray(trial.time, float)
    keep = np.ones(t.shape[0], bool)
    if tc.time_range is not None:
        keep = (t >= tc.time_range[0] - 1e-9) & (t <= tc.time_range[1] + 1e-9)
        if not keep.any():
            raise ReadySimError(f"time range {list(tc.time_range)} s holds no frame of the trial "
                                f"({t[0]:g} to {t[-1]:g} s)", tc.markers)
    xyz = np.asarray(trial.xyz, float)[keep][:, problem.trial_columns, :]
    ct = {str(k): [float(v[0]), None if v[1] is None else float(v[1])] for k, v in kw["coordinate_tasks"].items()}
    w = None if kw["weights"] is None else {str(k): float(v) for k, v in kw["weights"].items()}
    if pkg.path is None:
        raise ModelError("the pipeline's IK needs a package on disk (package.path is None)")
    args = (str(pkg.path), [str(m) for m in trial.markers], w, ct, float(kw["accuracy"]), int(cfg.ik.max_iterations))
    if meta_path is None:
        task = FrameTask("readysim_mj.parallel:ik_frame", "readysim_mj.parallel:ik_init", args, "ik")
    else:
        task = FrameTask("readysim_mj.parallel:ik_frame", "readysim_mj.pipeline.run:ik_init_meta",
                         (args[0], str(meta_path), *args[1:]), f"ik-{cfg.ik.knee}")
    print(f"{tc.name}: marker IK of {xyz.shape[0]} frames ({len(problem.markers)} markers, knee mode "
          f"{cfg.ik.knee})", file=sys.stderr, flush=True)
    run = run_frames(task, [{"xyz": x} for x in xyz], executor=cfg.ik.executor, workers=cfg.ik.workers,
                     out_dir=tdir / "ik_frames", resume=resume)
    if run.failed:
        i, why = next(iter(run.failed.items()))
        raise ReadySimError(f"{tc.name}: IK failed on {len(run.failed)} frame(s), first frame {i}: {why}")
    err = run.stack("err")
    with np.errstate(invalid="ignore"):
        cnt = np.sum(np.isfinite(err), axis=1)
        rms = np.where(cnt > 0, np.sqrt(np.nansum(err**2, axis=1) / np.maximum(cnt, 1)), np.nan)
        mx = np.where(cnt > 0, np.nanmax(np.where(np.isfinite(err), err, -np.inf), axis=1), np.nan)
    res = IKResult(time=t[keep], coordinates=problem.coordinates, q=run.stack("q"), rotational=problem.rotational,
                   markers=problem.markers, marker_errors=err, rms=rms, max=mx, cost=run.stack("cost"),
                   converged=run.stack("conv").astype(bool), iterations=run.stack("iters").astype(int))
    if meta_path is not None:
        from readysim_mj.ik.knee_modes import expand_result

        full = [c["name"] for c in pkg.meta.get("coordinates", [])]
        rot = np.array([c.get("motion_type", "rotational") == "rotational" for c in pkg.meta.get("coordinates", [])])
        res = expand_result(res, variant, full, rot)
    return res


# ----------------------------------------------------------------------------- SO


def complete_reserves(pkg: Any, reserves: Sequence[Any], optimal_force: float = 1.0) -> tuple[tuple[Any, ...], tuple[str, ...]]:
    """``reserves`` plus a coordinate reserve (``optimal_force`` N m or N) on every unlocked
    coordinate that no coordinate reserve drives (a reserve file written for OpenSim leaves out
    coordinates OpenSim couples to others, e.g. the left patella's); returns (reserves, added
    coordinate names)."""
    from readysim_mj.so import coordinate_reserves

    have = {r.coordinate for r in reserves if r.kind == "coordinate"}
    names = {r.name for r in reserves}
    missing = [c["name"] for c in pkg.meta.get("coordinates", [])
               if not c.get("locked", False) and c["name"] not in have]
    extra = tuple(r for r in coordinate_reserves(missing, optimal_force) if r.name not in names)
    return tuple(reserves) + extra, tuple(r.coordinate for r in extra)


def so_task(package_path: str | Path, reserves: Sequence[Any], settings: Any) -> Any:
    """Rigid static optimization as a frame task: frames ``{qpos, qvel, J, tau}`` (from
    ``readysim_mj.so.map_state`` and inverse dynamics), results the FrameSolution arrays."""
    from readysim_mj.parallel import FrameTask

    return FrameTask("readysim_mj.pipeline.run:so_frame", "readysim_mj.pipeline.run:so_init",
                     (str(package_path), tuple(reserves), settings), "so")


def so_init(package_path: str, reserves: Sequence[Any], settings: Any) -> tuple[Any, Any]:
    """Worker state of the SO task: (SOModel, scratch MjData)."""
    import mujoco

    from readysim_mj.mjcf.package import load_package
    from readysim_mj.so import so_model

    som = so_model(load_package(package_path), tuple(reserves), settings)
    return som, mujoco.MjData(som.idm.model)


def so_frame(state: tuple[Any, Any], frame: Mapping[str, np.ndarray], warm: Mapping[str, np.ndarray] | None):
    """One SO frame, warm-started from the previous frame's solution when it converged."""
    from readysim_mj.so import solve_frame

    som, data = state
    x0 = None
    if warm is not None and bool(warm["converged"]):
        x0 = np.concatenate([warm["activation"], warm["reserve_control"]])
    sol = solve_frame(som, frame["qpos"], frame["qvel"], frame["J"], frame["tau"], x0, data)
    return {"activation": sol.activation, "muscle_force": sol.muscle_force,
            "reserve_control": sol.reserve_control, "reserve_force": sol.reserve_force,
            "torque_residual": sol.torque_residual, "cost": np.float64(sol.cost),
            "converged": np.bool_(sol.converged), "solve_s": np.float64(sol.solve_s)}


def _ik_table(ik: Any) -> Any:
    from readysim_mj.io.table import Table

    return Table(columns=["time", *ik.coordinates], data=np.column_stack([ik.time, ik.q]),
                 header={"name": "IK coordinates (SI)"}, in_degrees=False)


def _reserves(cfg: PipelineConfig, pkg: Any, coordinates: Sequence[str], notes: list[str]) -> tuple[Any, ...]:
    """The SO's reserves: the config's ForceSet completed on uncovered coordinates, or one
    coordinate reserve per coordinate."""
    from readysim_mj.so import coordinate_reserves, read_reserve_actuators

    so = cfg.so
    if not so.reserves:
        return tuple(coordinate_reserves(coordinates, so.reserve_optimal_force))
    reserves, added = complete_reserves(pkg, read_reserve_actuators(so.reserves), so.reserve_optimal_force)
    if added:
        notes.append(f"{so.reserves.name} leaves {', '.join(added)} without an actuator: a "
                     f"{so.reserve_optimal_force:g} N m (or N) coordinate reserve added on each")
    return reserves


def _run_so_stage(cfg: PipelineConfig, pkg: Any, ik: Any, tc: TrialConfig, tdir: Path,
                  resume: bool, notes: list[str]) -> tuple[Any, Any, Any, Any]:
    from readysim_mj.parallel import run_frames
    from readysim_mj.so import (
        SOResult,
        SOSettings,
        id_model,
        map_state,
    )

    so = cfg.so
    check_mode(cfg)
    kin, loads, idr = _so_inputs(cfg, pkg, ik, tc)
    idm = id_model(pkg)
    reserves = _reserves(cfg, pkg, idm.coordinates, notes)
    floor, why = so_floor(cfg)
    if why:
        notes.append(f"{tc.name}: activations >= {floor:g} ({why})")
    if so.mode == "deformable":  # secondary knee coordinates solved with the activations
        from readysim_mj.so import static_optimization

        settings = SOSettings(cost=so.cost, exponent=so.exponent, mode="deformable",
                              executor=so.executor, workers=so.workers, min_activation=floor)
        print(f"{tc.name}: static optimization (deformable) of {kin.n} frames", file=sys.stderr, flush=True)
        res = static_optimization(pkg, kin, idr, reserves=reserves, settings=settings,
                                  out_dir=tdir / "so_frames", resume=resume)
        n_bad = int(np.sum(~np.asarray(res.converged, bool)))
        if n_bad:
            notes.append(f"{tc.name}: deformable SO did not converge on {n_bad} of {kin.n} frames "
                         "(their loads are the solver's best iterate; see so_frames.csv)")
        return kin, loads, idr, res
    settings = SOSettings(cost=so.cost, exponent=so.exponent, min_activation=floor)
    qpos, qvel, _, J = map_state(idm, kin.q, kin.qdot, kin.qddot)
    frames = [{"qpos": qpos[i], "qvel": qvel[i], "J": J[i], "tau": idr.generalized_forces[i]} for i in range(kin.n)]
    print(f"{tc.name}: static optimization ({so.mode}) of {kin.n} frames", file=sys.stderr, flush=True)
    run = run_frames(so_task(pkg.path, reserves, settings), frames, executor=so.executor, workers=so.workers,
                     out_dir=tdir / "so_frames", resume=resume)
    if run.failed:
        i, why = next(iter(run.failed.items()))
        raise ReadySimError(f"{tc.name}: SO failed on {len(run.failed)} frame(s), first frame {i}: {why}")
    from readysim_mj.so.problem import so_model

    som = so_model(pkg, reserves, settings, idm=idm)
    res = SOResult(time=kin.time.copy(), muscle_names=som.muscle_names,
                   reserve_names=tuple(r.name for r in reserves), coordinates=idm.coordinates,
                   activation=run.stack("activation"), muscle_force=run.stack("muscle_force"),
                   reserve_control=run.stack("reserve_control"), reserve_force=run.stack("reserve_force"),
                   torque_residual=run.stack("torque_residual"), cost=run.stack("cost"),
                   converged=run.stack("converged").astype(bool), frame_time_s=run.stack("solve_s"),
                   settings=settings, residual_names=idr.residual_names)
    return kin, loads, idr, res


# ----------------------------------------------------------------------------- knee loads


def _contact_groups(model: Any, meta: Mapping[str, Any]) -> list[tuple[str, set[int], set[int]]]:
    """(pair name, geoms of side A, geoms of side B) per contact pair of the package."""
    import mujoco

    c = meta.get("contact") or {}
    if not isinstance(c, Mapping):
        return []
    meshes = {m["name"]: m.get("geoms", []) for m in c.get("meshes", []) if isinstance(m, Mapping)}

    def ids(names: Iterable[str]) -> set[int]:
        out = set()
        for n in names:
            g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)
            if g >= 0:
                out.add(int(g))
        return out

    groups = []
    for p in c.get("pairs", []):
        if not isinstance(p, Mapping) or "name" not in p:
            continue
        if "geoms" in p and len(p["geoms"]) == 2:
            a, b = ids([p["geoms"][0]]), ids([p["geoms"][1]])
        elif "target" in p and "casting" in p:
            a, b = ids(meshes.get(p["target"], [])), ids(meshes.get(p["casting"], []))
        else:
            continue
        if a and b:
            groups.append((str(p["name"]), a, b))
    return groups


def knee_loads(pkg: Any, time: np.ndarray, qpos: np.ndarray, show_progress: bool = True,
               reaction: Any = None) -> KneeLoads:
    """Ligament tensions and articular contact forces at each pose of ``qpos`` (n, nq).

    Ligaments: :func:`readysim_mj.knee.ligaments.ligament_forces` after ``mj_kinematics``,
    ``mj_comPos``, ``mj_tendon``. Contact: the knee solver's own contact law (the one that
    settled the pose, :func:`readysim_mj.knee.equilibrium.solve_secondary`'s "auto"): the
    elastic foundation of the contact meshes where every pair names two
    (:mod:`readysim_mj.knee.ef_forces`; MuJoCo's convex-hull collision of a concave implant
    or cartilage mesh would report the overlap of the hulls), else MuJoCo's soft contact from
    ``mj_inverse`` at zero velocity and acceleration, each contact's force
    (``mj_contactForce``, rotated to the world) summed per pair. Force on side B (casting);
    centre of pressure weighted by the normal force. ``reaction`` (a
    :class:`readysim_mj.so.reaction.KneeReaction` on the same frames) adds the rigid SO's
    tibiofemoral joint reaction as the entry ``REACTION_NAME``."""
    import mujoco

    from readysim_mj.knee.ef_forces import ef_generalized, pair_loads, try_ef_contacts
    from readysim_mj.knee.ligaments import ligament_forces, ligament_tendon_ids
    from readysim_mj.so.deformable import contact_pair_roles

    model = pkg.model
    data = mujoco.MjData(model)
    n = int(qpos.shape[0])
    ligs = [li["name"] for li in pkg.meta.get("ligaments", []) if li.get("applies_force", True)]
    try:
        lig_ids = ligament_tendon_ids(model, ligs) if ligs else None
    except ModelError:
        lig_ids, ligs = None, []
    efc = try_ef_contacts(model, pkg.meta.get("contact") or {})[0]
    groups = [(p.name, set(), set()) for p in efc.pairs] if efc is not None else \
        _contact_groups(model, pkg.meta)
    L, P = len(ligs), len(groups)
    extra = reaction is not None
    lf = np.zeros((n, L))
    cf = np.zeros((n, P + extra, 3))
    cop = np.full((n, P + extra, 3), np.nan)
    cnt = np.zeros((n, P + extra), int)
    side: dict[tuple[int, int], tuple[int, float]] = {}
    for k, (_, a, b) in enumerate(groups):
        for ga in a:
            for gb in b:
                side[(ga, gb)] = (k, 1.0)
                side[(gb, ga)] = (k, -1.0)
    f6 = np.zeros(6)
    for i in progress(range(n), n, "knee loads", show_progress and (L + P) > 0):
        data.qpos[:] = qpos[i]
        data.qvel[:] = 0.0
        data.qacc[:] = 0.0
        if P and efc is None:
            mujoco.mj_inverse(model, data)
        else:
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mj_tendon(model, data)
        if L:
            lf[i] = ligament_forces(model, data, lig_ids)
        if not P:
            continue
        if efc is not None:
            ef_generalized(efc, model, data)  # each pair's result at this pose
            res = pair_loads(efc, data)
            for k, (name, _, _) in enumerate(groups):
                v = res[name]
                cf[i, k] = v["total"]
                cnt[i, k] = v["n"]
                if v["n"]:
                    bid = efc.pairs[k].casting_body
                    cop[i, k] = data.xpos[bid] + data.xmat[bid].reshape(3, 3) @ v["cop"]
            continue
        wsum = np.zeros(P)
        csum = np.zeros((P, 3))
        for j in range(data.ncon):
            con = data.contact[j]
            hit = side.get((int(con.geom1), int(con.geom2)))
            if hit is None or con.efc_address < 0:
                continue
            k, sign = hit
            mujoco.mj_contactForce(model, data, j, f6)
            frame = con.frame.reshape(3, 3)
            fw = frame.T @ f6[:3]  # force of geom1 on geom2, world frame
            # geom1 in side A: +fw is the force on side B
            cf[i, k] += sign * fw
            wsum[k] += abs(f6[0])
            csum[k] += abs(f6[0]) * con.pos
            cnt[i, k] += 1
        ok = wsum > 0
        cop[i, :P][ok] = csum[ok] / wsum[ok, None]
    contact_names = tuple(g[0] for g in groups)
    if extra:
        if reaction.force.shape != (n, 3):
            raise ModelError(f"knee reaction of {reaction.force.shape[0]} frames for {n} poses")
        cf[:, P] = reaction.force
        if reaction.point is not None:
            cop[:, P] = reaction.point
        contact_names += (REACTION_NAME,)
    return KneeLoads(time=np.asarray(time, float).copy(), ligament_names=tuple(ligs), ligament_force=lf,
                     contact_names=contact_names, contact_force=cf, contact_cop=cop,
                     contact_count=cnt, body_weight_n=_body_weight(pkg),
                     contact_law="elastic foundation" if efc is not None else "mujoco" if P else "",
                     tf_reaction_n=None if not extra else np.column_stack(
                         [reaction.total, reaction.medial, reaction.lateral]),
                     tf_pairs=tuple(nm for nm in contact_pair_roles(pkg.meta)[0].split(",") if nm in contact_names))


def rigid_reaction(pkg: Any, so: Any, kin: Any, loads: Any, notes: list[str] | None = None) -> Any:
    """The rigid SO's tibiofemoral joint reaction (:func:`readysim_mj.so.reaction.knee_reaction`)
    on the frames of ``kin``, or None, with the reason in ``notes``, where the model's knee is
    not one the reaction model reads (a 6-DOF right knee under knee_flex_r with a tibial
    contact mesh)."""
    from readysim_mj.so.inverse_dynamics import id_model
    from readysim_mj.so.reaction import knee_reaction, knee_reaction_model

    try:
        idm = id_model(pkg)
        krm = knee_reaction_model(pkg, so.muscle_names, idm.coordinates)
        return knee_reaction(krm, idm, kin, loads, so.muscle_force, _body_weight(pkg))
    except ReadySimError as e:
        if notes is not None:
            notes.append(f"no tibiofemoral joint reaction: {e}")
        return None


def _write_knee_csv(k: KneeLoads, path: Path) -> None:
    cols = ["time"] + [f"{n}_N" for n in k.ligament_names]
    for n in k.contact_names:
        cols += [f"{n}_Fx_N", f"{n}_Fy_N", f"{n}_Fz_N", f"{n}_magnitude_BW"]
    rows = [k.time[:, None], k.ligament_force]
    for j in range(len(k.contact_names)):
        rows += [k.contact_force[:, j], k.contact_magnitude[:, j : j + 1] / k.body_weight_n]
    if k.tf_reaction_n is not None:
        cols += [f"{REACTION_NAME}_{part}_BW" for part in ("total", "medial", "lateral")]
        rows.append(np.asarray(k.tf_reaction_n, float) / k.body_weight_n)
    data = np.hstack(rows)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(",".join(cols) + "\n")
        for r in data:
            fh.write(",".join(repr(float(v)) for v in r) + "\n")


# ----------------------------------------------------------------------------- recording


def _record_frames(pkg: Any, ik: Any, kin: Any, so: Any, knee: KneeLoads, loads: Any, xyz: np.ndarray) -> Any:
    from readysim_mj.viz import ContactFrames, GRFFrames, RecordFrames

    grf = []
    for k in range(loads.k):
        if loads.force_frame[k] == "ground" and loads.point_frame[k] == "ground" and loads.has_point[k]:
            grf.append(GRFFrames(loads.names[k], loads.force[:, k], loads.point[:, k]))
    contacts = tuple(ContactFrames(n, knee.contact_force[:, j], knee.contact_cop[:, j])
                     for j, n in enumerate(knee.contact_names))
    cmap_coords = set(pkg.coordinate_map().coordinates)
    cols = [j for j, c in enumerate(kin.coordinates) if c in cmap_coords]
    return RecordFrames(
        time=kin.time, q=kin.q[:, cols], coordinates=tuple(kin.coordinates[j] for j in cols),
        markers=tuple(ik.markers), marker_xyz=xyz,
        muscles=tuple(so.muscle_names), activations=so.activation, muscle_forces=so.muscle_force,
        ligaments=knee.ligament_names, ligament_forces=knee.ligament_force if knee.ligament_names else None,
        contacts=contacts, grf=tuple(grf),
        reserves=tuple(so.reserve_names), reserve_values=so.reserve_force,
    )


# ----------------------------------------------------------------------------- trial


def _trial_markers_at(trial: Any, ik: Any, times: np.ndarray) -> np.ndarray:
    """(n, m, 3) measured positions of the IK's markers at ``times`` (nearest trial frame)."""
    t = np.asarray(trial.time, float)
    idx = np.clip(np.searchsorted(t, times - 1e-9), 0, t.shape[0] - 1)
    cols = [list(trial.markers).index(m) for m in ik.markers]
    return np.asarray(trial.xyz, float)[idx][:, cols, :]


def _run_trial(cfg: PipelineConfig, pkg: Any, pkg_key: str, tc: TrialConfig, out: Path, state: _State,
               resume: bool) -> TrialResult:
    from readysim_mj.ik import write_marker_errors, write_mot
    from readysim_mj.ik.solve import IKResult
    from readysim_mj.io.trc import read_trc
    from readysim_mj.so import SOResult, SOSettings, write_so_result

    tdir = out / "trials" / tc.name
    tdir.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    stage_s: dict[str, float] = {}
    files: dict[str, Path] = {}
    trial = read_trc(tc.markers)

    # IK
    ik_key = _key("ik", cfg.ik, tc.time_range, pkg_key, files=[tc.markers, cfg.ik.setup, cfg.ik.knee_table])
    ik_npz = tdir / f"{tc.name}_ik.npz"
    t0 = time.perf_counter()
    if resume and state.fresh(f"ik/{tc.name}", ik_key, [ik_npz]):
        ik = _load_npz(IKResult, ik_npz)
        _ik_settings(cfg, pkg, trial, tc, notes)  # the notes
    else:
        same = state.same_key(f"ik/{tc.name}", ik_key)
        state.start(f"ik/{tc.name}", ik_key)
        ik = _run_ik_stage(cfg, pkg, trial, tc, tdir, ik_key, resume and same, notes)
        write_mot(ik, tdir / f"{tc.name}_ik.mot")
        write_marker_errors(ik, tdir / f"{tc.name}_marker_errors.csv")
        _save_npz(ik, ik_npz)
        state.done(f"ik/{tc.name}", ik_key, time.perf_counter() - t0)
    stage_s["ik"] = time.perf_counter() - t0
    files["ik_mot"] = tdir / f"{tc.name}_ik.mot"
    files["marker_errors"] = tdir / f"{tc.name}_marker_errors.csv"

    # SO (kinematics, loads and ID are cheap: recomputed; the frames are checkpointed)
    so_key = _key("so", cfg.so, ik_key, files=[tc.loads, cfg.so.reserves])
    so_npz = tdir / "so.npz"
    t0 = time.perf_counter()
    if resume and state.fresh(f"so/{tc.name}", so_key, [so_npz]):
        so = _load_npz(SOResult, so_npz, {"settings": lambda d: SOSettings.from_saved(d, so_npz)})
        kin, loads, idr = _so_inputs(cfg, pkg, ik, tc)
        _reserves(cfg, pkg, idr.coordinates, notes)
    else:
        same = state.same_key(f"so/{tc.name}", so_key)
        state.start(f"so/{tc.name}", so_key)
        kin, loads, idr, so = _run_so_stage(cfg, pkg, ik, tc, tdir, resume and same, notes)
        paths = write_so_result(so, tdir)
        files.update({f"so_{k}": v for k, v in paths.items()})
        _save_npz(so, so_npz)
        state.done(f"so/{tc.name}", so_key, time.perf_counter() - t0)
    stage_s["so"] = time.perf_counter() - t0
    xyz = _trial_markers_at(trial, ik, kin.time)

    # knee loads
    kn_key = _key("knee", so_key)
    kn_npz = tdir / "knee_loads.npz"
    t0 = time.perf_counter()
    if resume and state.fresh(f"knee/{tc.name}", kn_key, [kn_npz]):
        knee = _load_npz(KneeLoads, kn_npz)
    else:
        state.start(f"knee/{tc.name}", kn_key)
        q_full = so.solved_q(pkg.coordinate_map().coordinates, _full_q(pkg, kin))  # the solved pose
        reaction = rigid_reaction(pkg, so, kin, loads, notes) if cfg.so.mode == "rigid" else None
        knee = knee_loads(pkg, kin.time, pkg.coordinate_map().qpos(q_full), reaction=reaction)
        _write_knee_csv(knee, tdir / "knee_loads.csv")
        _save_npz(knee, kn_npz)
        state.done(f"knee/{tc.name}", kn_key, time.perf_counter() - t0)
    stage_s["knee"] = time.perf_counter() - t0
    files["knee_loads"] = tdir / "knee_loads.csv"
    if knee.contact_names and cfg.so.mode == "rigid":
        pairs = [nm for nm in knee.contact_names if nm != REACTION_NAME]
        if pairs:
            notes.append(f"the contact pairs' forces ({knee.contact_law}) and the ligament forces (rigid mode) are "
                         "those of the IK pose of the knee, not an equilibrium under the muscle forces")
        if knee.tf_reaction_n is not None:
            notes.append(f"{REACTION_NAME}: the tibiofemoral joint reaction of the rigid SO (what the femur "
                         "passes to the tibia once the muscles and ligaments are taken out; "
                         "readysim_mj.so.reaction); the summary's peak TF force is its compressive total")

    # recording
    rec_path = None
    if cfg.output.record:
        from readysim_mj.viz import record

        rec_path = tdir / f"{tc.name}.rrd"
        rec_key = _key("record", kn_key)
        t0 = time.perf_counter()
        if not (resume and state.fresh(f"record/{tc.name}", rec_key, [rec_path])):
            state.start(f"record/{tc.name}", rec_key)
            print(f"{tc.name}: recording {rec_path.name} ...", file=sys.stderr, flush=True)
            record(pkg, _record_frames(pkg, ik, kin, so, knee, loads, xyz), rec_path,
                   measured=_measured_contact(tc, knee, kin.time))
            state.done(f"record/{tc.name}", rec_key, time.perf_counter() - t0)
        stage_s["record"] = time.perf_counter() - t0
        files["recording"] = rec_path
    return TrialResult(name=tc.name, ik=ik, kinematics=kin, loads=loads, inverse_dynamics=idr, so=so,
                       knee=knee, marker_xyz=xyz, recording=rec_path, files=files, stage_s=stage_s,
                       notes=tuple(notes))


def _measured_contact(tc: TrialConfig, knee: Any, time_s: np.ndarray) -> dict[str, tuple[Any, Any]] | None:
    """The trial's measured TF contact force (BW) on its gait cycle's time axis, keyed by our
    first tibiofemoral contact pair, for the recording (None without one)."""
    if tc.measured_contact is None or tc.loads is None or not knee.contact_names:
        return None
    from readysim_mj.io.setup_xml import existing_datafile, read_external_loads
    from readysim_mj.so.etibia import read_etibia, right_foot_cycle

    meas = read_etibia(tc.measured_contact)
    if tc.measured_trial not in meas:
        raise ReadySimError(f"measured_trial {tc.measured_trial!r} is not in the file; it has "
                            f"{sorted(meas)}", tc.measured_contact)
    m = meas[tc.measured_trial]
    t0, t1 = right_foot_cycle(existing_datafile(read_external_loads(tc.loads)), tc.loads,
                              within=(float(time_s[0]), float(time_s[-1])))
    names = list(knee.contact_names)
    pair = REACTION_NAME if REACTION_NAME in names else \
        next((n for n in names if "tf" in n.lower() or "knee" in n.lower()), names[0])
    return {pair: (t0 + m.pct / 100.0 * (t1 - t0), m.total / knee.body_weight_n)}


def check_mode(cfg: PipelineConfig) -> None:
    """Refuse an SO mode this build cannot run before any work starts."""
    if cfg.so.mode not in ("rigid", "deformable"):
        raise ReadySimError(f"so.mode = {cfg.so.mode!r}; expected 'rigid' or 'deformable'",
                            cfg.path, element="so.mode")


def _so_inputs(cfg: PipelineConfig, pkg: Any, ik: Any, tc: TrialConfig) -> tuple[Any, Any, Any]:
    """Filtered kinematics, external loads at their frames and inverse dynamics."""
    import mujoco

    from readysim_mj.so import inverse_dynamics, no_loads, prepare_kinematics, read_loads

    so = cfg.so
    if ik.n_frames < 6:
        raise ReadySimError(f"{tc.name}: {ik.n_frames} IK frames; static optimization needs at least 6 "
                            "(filtering and differentiation)", tc.markers)
    cutoff = so.cutoff_hz if so.cutoff_hz > 0 else None
    if cutoff is not None:
        nyq = 0.5 / float(np.mean(np.diff(ik.time)))
        if cutoff >= nyq:
            raise FormatError(f"so.cutoff_hz = {cutoff:g} is at or above the Nyquist frequency of the trial "
                              f"({nyq:g} Hz); expected a lower cut-off or 0 (no filter)", cfg.path,
                              element="so.cutoff_hz")
    kin = prepare_kinematics(_ik_table(ik), pkg.meta, cutoff_hz=cutoff, order=so.filter_order, step=so.step)
    bodies = [mujoco.mj_id2name(pkg.model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(pkg.model.nbody)]
    loads = read_loads(tc.loads, kin.time, bodies, threshold_n=so.load_threshold_n) if tc.loads else no_loads(kin.time)
    return kin, loads, inverse_dynamics(pkg, kin, loads)


def _full_q(pkg: Any, kin: Any) -> np.ndarray:
    cmap = pkg.coordinate_map()
    q = np.tile(cmap.defaults, (kin.n, 1))
    for j, c in enumerate(kin.coordinates):
        if c in cmap.coordinates:
            q[:, cmap.index(c)] = kin.q[:, j]
    return q


# ----------------------------------------------------------------------------- summary


def trial_summary(tr: TrialResult) -> dict[str, Any]:
    """One row of the summary table (mm, N, BW, N m)."""
    ik, so, kn = tr.ik, tr.so, tr.knee
    row: dict[str, Any] = {
        "trial": tr.name,
        "frames": int(so.time.shape[0]),
        "time_s": f"{so.time[0]:.3f}-{so.time[-1]:.3f}",
        "ik_rms_mm": float(1e3 * np.nanmean(ik.rms)),
        "ik_max_mm": float(1e3 * np.nanmax(ik.max)),
        "ik_converged": f"{int(np.sum(ik.converged))}/{ik.n_frames}",
        "so_converged": f"{int(np.sum(so.converged))}/{so.time.shape[0]}",
        "peak_muscle": "-",
        "peak_muscle_N": float("nan"),
        "peak_reserve_Nm": float(np.max(np.abs(so.reserve_force))) if so.reserve_force.size else 0.0,
        "peak_contact_BW": float("nan"),
        "peak_tf_BW": float("nan"),
        "tf_source": "-",
        "peak_ligament_N": float(np.max(kn.ligament_force)) if kn.ligament_force.size else float("nan"),
    }
    if so.muscle_force.size:
        j = int(np.argmax(np.max(so.muscle_force, axis=0)))
        row["peak_muscle"] = so.muscle_names[j]
        row["peak_muscle_N"] = float(np.max(so.muscle_force[:, j]))
    pairs = [j for j, nm in enumerate(kn.contact_names) if nm != REACTION_NAME]
    if pairs:
        row["peak_contact_BW"] = float(np.max(kn.contact_magnitude[:, pairs]) / kn.body_weight_n)
    tf = kn.tf_force()
    if tf is not None and tf[0].size:
        row["peak_tf_BW"] = float(np.max(tf[0]) / kn.body_weight_n)
        row["tf_source"] = tf[1]
    return row


def format_summary(rows: Sequence[Mapping[str, Any]]) -> str:
    """The summary rows as a plain-text table."""
    head = [("trial", "trial", "{}"), ("frames", "frames", "{}"), ("time (s)", "time_s", "{}"),
            ("IK RMS (mm)", "ik_rms_mm", "{:.2f}"), ("IK max (mm)", "ik_max_mm", "{:.1f}"),
            ("IK conv", "ik_converged", "{}"), ("SO conv", "so_converged", "{}"),
            ("peak muscle", "peak_muscle", "{}"), ("(N)", "peak_muscle_N", "{:.0f}"),
            ("peak reserve (N m|N)", "peak_reserve_Nm", "{:.1f}"), ("peak contact (BW)", "peak_contact_BW", "{:.2f}"),
            ("peak TF (BW)", "peak_tf_BW", "{:.2f}"), ("peak ligament (N)", "peak_ligament_N", "{:.0f}")]
    cells = [[h for h, _, _ in head]]
    for r in rows:
        cells.append([f.format(r[k]) if not (isinstance(r[k], float) and not np.isfinite(r[k])) else "-"
                      for _, k, f in head])
    widths = [max(len(c[i]) for c in cells) for i in range(len(head))]
    lines = ["  ".join(c[i].ljust(widths[i]) for i in range(len(head))) for c in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- driver


def run_pipeline(config_path: str | Path | PipelineConfig, resume: bool = False) -> PipelineResult:
    """Run the pipeline of a TOML config (path) or a PipelineConfig; see the module docstring.

    Prints progress on stderr and the summary table on stdout; returns the PipelineResult."""
    t_all = time.perf_counter()
    cfg = config_path if isinstance(config_path, PipelineConfig) else read_config(config_path)
    out = Path(cfg.output.dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ReadySimError(f"cannot create the run folder: {e.strerror or e}", out) from None
    check_mode(cfg)
    state = _State(out, resume)
    notes: list[str] = []
    stage_s: dict[str, float] = {}

    pkg, key, stage_s["model"] = _load_model(cfg, out, state, resume)
    mass = cfg.subject.mass_kg
    if mass is None:
        mass = model_mass(pkg)
        notes.append(f"subject mass not given: the model's total mass, {mass:.2f} kg")
    pkg, key, scale_rows, scale_warn, stage_s["scale"] = _scale(cfg, pkg, mass, key, out, state, resume)
    if not cfg.scale.enabled:
        notes.append("no scaling step: the model is used as it is (already subject-specific)")
    if cfg.ik.knee == "model":
        notes.append("knee mode 'model': every unlocked coordinate of the model, secondary knee ones "
                     "included, is fitted by the marker IK")
    trials = []
    for tc in cfg.trials:
        trials.append(_run_trial(cfg, pkg, key, tc, out, state, resume))
    rows = tuple(trial_summary(t) for t in trials)
    (out / "summary.json").write_text(json.dumps({"trials": list(rows), "mass_kg": mass}, indent=1,
                                                  default=float), encoding="utf-8")
    result = PipelineResult(config=cfg, out_dir=out, package=pkg, mass_kg=float(mass), scale_table=scale_rows,
                            scale_warnings=scale_warn, trials=tuple(trials), report=None, figures=(),
                            summary=rows, reused=tuple(state.reused), stage_s=stage_s,
                            wall_s=time.perf_counter() - t_all, notes=tuple(notes))
    if cfg.output.report:
        from readysim_mj.pipeline.report import write_report

        t0 = time.perf_counter()
        report, figs = write_report(result, out)
        stage_s["report"] = time.perf_counter() - t0
        result = PipelineResult(**{**{f.name: getattr(result, f.name) for f in fields(result)},
                                   "report": report, "figures": figs, "stage_s": stage_s,
                                   "wall_s": time.perf_counter() - t_all})
    print(format_summary(rows))
    if result.report is not None:
        print(f"report: {result.report}")
    print(f"run folder: {out} ({result.wall_s:.1f} s{', reused: ' + ', '.join(result.reused) if result.reused else ''})")
    return result


__all__ += ["complete_reserves", "check_mode", "ik_init_meta", "trial_summary"]
