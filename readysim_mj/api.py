"""The short Python API: one call per stage, each taking and returning the stages' plain
result objects (``pkg = convert(osim)``, ``scaled = scale(pkg, static, mass=...)``,
``kin = ik(scaled, trial)``, ``loads = so(scaled, kin, ext_loads)``,
``record(scaled, kin, loads, "run.rrd")``).

Files or objects are accepted wherever it is natural: a model is a ModelPackage, a package
folder, an ``.osim`` file or ``"default"`` (the built-in model); a trial is a MarkerTrial or a
TRC path; external loads an ExternalLoads XML path or an ExternalLoadSet.
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import ModelError, ReadySimError

__all__ = ["StaticOptimization", "convert", "ik", "load", "record", "scale", "so"]


@dataclass(frozen=True, eq=False)
class StaticOptimization:
    """What :func:`so` returns: the SO result (``result``: activations, muscle and reserve
    forces), the filtered ``kinematics`` it ran on, the external ``loads`` at those frames, the
    ``inverse_dynamics`` torques and the ``knee`` loads (ligament and contact forces,
    :class:`readysim_mj.pipeline.KneeLoads`); ``mode`` 'rigid' or 'deformable'."""

    result: Any
    kinematics: Any
    loads: Any
    inverse_dynamics: Any
    knee: Any
    mode: str = "rigid"

    @property
    def time(self) -> np.ndarray:
        return self.result.time

    @property
    def muscle_names(self) -> tuple[str, ...]:
        return self.result.muscle_names

    @property
    def muscle_force(self) -> np.ndarray:
        """(n, M) N."""
        return self.result.muscle_force

    @property
    def activation(self) -> np.ndarray:
        return self.result.activation


def load(model: Any = "default"):
    """A ModelPackage: ``"default"`` (the built-in model), a package folder, an ``.osim``
    (converted into a temporary folder) or a ModelPackage (returned as it is)."""
    from readysim_mj.mjcf.package import ModelPackage, load_package

    if isinstance(model, ModelPackage):
        return model
    if isinstance(model, str) and model == "default":
        from readysim_mj.mjcf.default_model import load_default

        return load_default()
    p = Path(model)
    if p.is_dir():
        return load_package(p)
    if p.suffix.lower() == ".osim":
        return convert(p)
    raise ReadySimError("expected 'default', a package folder, an .osim file or a ModelPackage", p)


def convert(osim: str | Path, out_dir: str | Path | None = None, **options: Any):
    """``.osim`` -> ModelPackage written to ``out_dir`` (a temporary folder when None);
    ``options`` are :class:`readysim_mj.mjcf.ConvertOptions` fields (marker_set, geometry_dirs,
    visual_meshes, cache_dir, ...)."""
    from readysim_mj.mjcf.build import ConvertOptions, convert_osim

    try:
        opts = ConvertOptions(**options)
    except TypeError as e:
        raise ReadySimError(f"convert: {e}; expected ConvertOptions fields") from None
    out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="readysim_pkg_")) / "package"
    return convert_osim(Path(osim), out, opts)


def _trial(trial: Any):
    from readysim_mj.io.trc import read_trc

    return read_trc(trial) if isinstance(trial, str | Path) else trial


def scale(package: Any, static: Any, mass: float | None = None, *,
          pairs: Mapping[str, Sequence[Sequence[str]]] | None = None, setup: str | Path | None = None,
          config: str | Path | None = None, out_dir: str | Path | None = None, **options: Any):
    """The ScaleResult of scaling ``package`` to the ``static`` trial (``mass`` kg; None: the
    model's own). Marker pairs from ``pairs`` ({segment: [(a, b), ...]}), an OpenSim Scale
    ``setup`` or a scale TOML ``config``; ``options`` go to
    :func:`readysim_mj.scale.scale_model` (uniform, model_pose, place_markers, ...). The
    scaled package is ``result.package`` (written to ``out_dir``, or a temporary folder, so
    the process pools of the later stages can load it)."""
    from readysim_mj.pipeline.run import model_mass
    from readysim_mj.scale import scale_model

    pkg = load(package)
    m = model_mass(pkg) if mass is None else mass
    out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="readysim_scaled_")) / "scaled"
    return scale_model(pkg, _trial(static), m, setup=setup, config=config,
                       pairs=None if pairs is None else {k: [tuple(p) for p in v] for k, v in pairs.items()},
                       out_dir=out, **options)


def _package(model: Any):
    """A ModelPackage from a package, a ScaleResult (its scaled package) or a load() source."""
    pkg = getattr(model, "package", None)
    if pkg is not None and hasattr(pkg, "model") and hasattr(pkg, "meta"):
        return pkg
    return load(model)


def ik(model: Any, trial: Any, *, knee: str = "model", weights: Mapping[str, float] | None = None,
       time_range: Sequence[float] | None = None, workers: int = 1, **options: Any):
    """The IKResult of marker IK of ``trial`` on ``model`` (package, ScaleResult or source).

    ``knee``: 'model' (the model's own coordinates) or a mode of
    :mod:`readysim_mj.ik.knee_modes` ('free', 'rotations', 'spline', 'settled'); markers whose
    every sample is zero or missing get weight 0."""
    from readysim_mj.ik import run_ik
    from readysim_mj.pipeline.run import zero_markers

    pkg = _package(model)
    tr = _trial(trial)
    dead = zero_markers(tr, time_range)
    if dead:
        base = dict(weights) if weights is not None else {
            mk["name"]: float(mk.get("weight", 1.0)) for mk in pkg.meta.get("markers", [])}
        weights = {**base, **{m: 0.0 for m in dead}}
    if knee == "model":
        return run_ik(pkg, tr, weights, time_range, workers, **options)
    try:
        from readysim_mj.ik.knee_modes import run_knee_ik
    except ImportError:
        raise ReadySimError(f"knee mode {knee!r} needs readysim_mj.ik.knee_modes, absent from this build; "
                            "expected knee='model'") from None
    return run_knee_ik(pkg, tr, knee, weights=weights, time_range=time_range, workers=workers, **options)


def so(model: Any, kinematics: Any, external_loads: Any = None, *, mode: str = "rigid",
       reserves: Any = None, cost: str = "activation", exponent: float = 2.0, cutoff_hz: float | None = 6.0,
       step: int = 1, load_threshold_n: float | None = 20.0, knee_loads: bool = True) -> StaticOptimization:
    """Static optimization of ``kinematics`` (an IKResult, a MOT path or a so.Kinematics) under
    ``external_loads`` (ExternalLoads XML path, ExternalLoadSet or None) on ``model``.

    ``mode``: 'rigid' (coordinates prescribed) or 'deformable' (the knee's secondary coordinates
    solved in equilibrium with the activations; ligament and contact loads at the solved pose;
    check ``result.converged`` per frame); rigid mode adds the tibiofemoral joint reaction of
    the SO (``knee.tf_reaction_n``, where the model has a 6-DOF right knee), since the pose's
    contact overlap is no load. ``reserves``: a ForceSet XML path (completed with a 1 N m reserve on every unlocked
    coordinate it leaves out), a sequence of Reserve, or None (one 1 N m coordinate reserve per
    coordinate). Returns a :class:`StaticOptimization`."""
    import mujoco

    from readysim_mj.ik.solve import IKResult
    from readysim_mj.pipeline.run import _full_q, _ik_table, complete_reserves
    from readysim_mj.pipeline.run import knee_loads as _knee_loads
    from readysim_mj.so import (
        ExternalLoadSet,
        Kinematics,
        SOSettings,
        inverse_dynamics,
        no_loads,
        prepare_kinematics,
        read_loads,
        read_reserve_actuators,
        static_optimization,
    )

    if mode not in ("rigid", "deformable"):
        raise ReadySimError(f"so: mode {mode!r}; expected 'rigid' or 'deformable'")
    pkg = _package(model)
    if isinstance(kinematics, Kinematics):
        kin = kinematics
    elif isinstance(kinematics, IKResult):
        kin = prepare_kinematics(_ik_table(kinematics), pkg.meta, cutoff_hz=cutoff_hz, step=step)
    elif isinstance(kinematics, str | Path):
        kin = prepare_kinematics(kinematics, pkg.meta, cutoff_hz=cutoff_hz, step=step)
    else:
        raise ReadySimError(f"so: kinematics is a {type(kinematics).__name__}; expected an IKResult, "
                            "a MOT path or readysim_mj.so.Kinematics")
    bodies = [mujoco.mj_id2name(pkg.model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(pkg.model.nbody)]
    if external_loads is None:
        loads = no_loads(kin.time)
    elif isinstance(external_loads, ExternalLoadSet):
        loads = external_loads
        if loads.force.shape[0] != kin.n:
            raise ModelError(f"so: {loads.force.shape[0]} load frames for {kin.n} kinematic frames; "
                             "expected the loads sampled at the kinematic times")
    else:
        loads = read_loads(external_loads, kin.time, bodies, threshold_n=load_threshold_n)
    if isinstance(reserves, str | Path):
        reserves, _ = complete_reserves(pkg, read_reserve_actuators(reserves))
    idr = inverse_dynamics(pkg, kin, loads)
    res = static_optimization(pkg, kin, idr, reserves=reserves,
                              settings=SOSettings(cost=cost, exponent=exponent, mode=mode))
    q = res.solved_q(pkg.coordinate_map().coordinates, _full_q(pkg, kin))  # knee loads at the solved pose
    if knee_loads:
        from readysim_mj.pipeline.run import rigid_reaction

        rx = rigid_reaction(pkg, res, kin, loads) if mode == "rigid" else None
        kn = _knee_loads(pkg, kin.time, pkg.coordinate_map().qpos(q), show_progress=False, reaction=rx)
    else:
        kn = None
    return StaticOptimization(result=res, kinematics=kin, loads=loads, inverse_dynamics=idr, knee=kn, mode=mode)


def record(model: Any, kinematics: Any, loads: StaticOptimization | None = None, path: str | Path = "run.rrd",
           *, trial: Any = None) -> Path:
    """Write a rerun recording of ``kinematics`` (an IKResult) with the ``loads`` of :func:`so`
    (muscles, ligaments, contact, GRF, reserves) on ``model``; ``trial`` (MarkerTrial or TRC)
    adds the measured markers. Returns the path."""
    from readysim_mj.pipeline.run import KneeLoads, _record_frames, _trial_markers_at
    from readysim_mj.viz import RecordFrames
    from readysim_mj.viz import record as _record

    pkg = _package(model)
    if loads is None:
        frames = RecordFrames(time=kinematics.time, q=kinematics.q, coordinates=tuple(kinematics.coordinates),
                              markers=tuple(kinematics.markers) if trial is not None else (),
                              marker_xyz=_trial_markers_at(_trial(trial), kinematics, kinematics.time)
                              if trial is not None else None)
        return _record(pkg, frames, path)
    if not isinstance(loads, StaticOptimization):
        raise ReadySimError(f"record: loads is a {type(loads).__name__}; expected what so() returns")
    kin = loads.kinematics
    knee = loads.knee or KneeLoads(time=kin.time, ligament_names=(), ligament_force=np.zeros((kin.n, 0)),
                                   contact_names=(), contact_force=np.zeros((kin.n, 0, 3)),
                                   contact_cop=np.zeros((kin.n, 0, 3)), contact_count=np.zeros((kin.n, 0), int),
                                   body_weight_n=1.0)
    if trial is not None:
        xyz = _trial_markers_at(_trial(trial), kinematics, kin.time)
    else:
        xyz = np.full((kin.n, len(kinematics.markers), 3), np.nan)
    return _record(pkg, _record_frames(pkg, kinematics, kin, loads.result, knee, loads.loads, xyz), path)
