"""`validate muscle-fit` and `bench muscle-force`: MuJoCo muscles tuned to the Hill reference.

validate muscle-fit (option ``model``: ``lenhart2015``, default, or ``default`` for the built-in
model): converts the model, fits every muscle (``readysim_mj.muscles.fit.fit_model``) and reports
the RMS of (T_mujoco - F_hill)/F0 per muscle on a grid of poses midway between the fitting
grid's nodes, activations 0.05/0.5/1 at zero speed (with-speed errors reported beside), Hill
with the model's tendon (compliant for lenhart2015); the formula is checked against mj_forward.
The fitted actuators have their own passive curve (biasprm apart from gainprm, see
``readysim_mj.muscles.fit``); muscles left above the median target are listed with what limits
them (the error of a fit to the same muscle with a rigid tendon tells the compliance's share).

bench muscle-force: Hill reference (compliant, vectorised) and MuJoCo (mj_kinematics, mj_comPos,
mj_tendon, mj_transmission, mj_fwdActuation per pose: what a muscle force needs, no collision) forces of all muscles at 10,000 random poses (quick: 300), activation
0.5, zero speed, against OpenSim 4.6 setting the same poses and activations and computing the
muscles' equilibrium forces (``Model.equilibrateMuscles``) in the same run.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.checks.registry import CheckContext, CheckResult, register
from readysim_mj.errors import DataMissingError

LENHART = "lenhart2015/lenhart2015.osim"
MEDIAN_MAX = 0.02
MAX_MAX = 0.08
BENCH_POSES = 10_000
BENCH_POSES_QUICK = 300
BENCH_ACTIVATION = 0.5


def _lenhart_package(ctx: CheckContext, work: Path):
    from readysim_mj.mjcf.build import ConvertOptions, convert_osim

    osim = ctx.require_data() / LENHART
    if not osim.is_file():
        raise DataMissingError(f"the muscle checks need {osim}")
    cache = ctx.cache_dir
    return convert_osim(osim, work / "pkg", ConvertOptions(visual_meshes=False, cache_dir=cache)), osim


def _package(ctx: CheckContext, work: Path):
    which = str(ctx.options.get("model", "lenhart2015"))
    if which == "default":
        from readysim_mj.mjcf.default_model import load_default

        return load_default(), None, which
    pkg, osim = _lenhart_package(ctx, work)
    return pkg, osim, "lenhart2015"


@register("validate", "muscle-fit", "MuJoCo muscles fitted to the Hill model: force RMS / F0")
def validate_muscle_fit(ctx: CheckContext) -> CheckResult:
    """MuJoCo muscles fitted to the Hill model: force RMS / F0 over each muscle's pose range."""
    from readysim_mj.muscles.fit import fit_model

    with tempfile.TemporaryDirectory(prefix="readysim_mfit_") as tmp:
        pkg, _, which = _package(ctx, Path(tmp))
        res = fit_model(pkg, quick=ctx.quick)
    fits = res.fits
    rows = [{"muscle": f.name, "crossed": ",".join(f.coordinates), "n_poses": f.n_poses,
             "rms": f.rms, "max_abs": f.max_abs, "rms_a005": f.rms_by_activation[0],
             "rms_a05": f.rms_by_activation[1], "rms_a1": f.rms_by_activation[2],
             "rms_with_speed": f.rms_dynamic, "rms_vs_rigid_hill": f.rms_vs_rigid,
             "rms_rigid_fit": f.rms_rigid_fit, "rms_before": f.rms_before,
             "L0_over_lopt": f.params.L0 / float(pkg.meta["muscles"][i]["optimal_fiber_length"]),
             "passive_onset_m": f.params.passive_onset, "passive_width_m": f.params.passive_width,
             "matched": f.matched, "reason": f.reason} for i, f in enumerate(fits)]
    arr = lambda k: np.array([getattr(f, k) for f in fits])  # noqa: E731
    metrics: dict[str, Any] = {
        "model": which,
        "n_muscles": len(fits),
        "force_rms_norm_median": res.median,
        "force_rms_norm_max": res.max,
        "force_rms_norm_worst_muscle": fits[int(np.argmax(arr("rms")))].name,
        "force_max_abs_norm_max": float(arr("max_abs").max()),
        "force_rms_norm_with_speed_median": float(np.median(arr("rms_dynamic"))),
        "force_rms_norm_with_speed_max": float(arr("rms_dynamic").max()),
        "force_rms_norm_vs_rigid_hill_median": float(np.median(arr("rms_vs_rigid"))),
        "force_rms_norm_rigid_fit_median": float(np.median(arr("rms_rigid_fit"))),
        "force_rms_norm_before_median": float(np.nanmedian(arr("rms_before"))),
        "n_not_matched": int(sum(not f.matched for f in fits)),
        "n_above_median_target": int(sum(f.rms > MEDIAN_MAX for f in fits)),
        "n_compliance_limited": len(_compliance_limited(fits)),
        "formula_vs_mj_forward_max_err_norm": res.verify_max_err,
        "fit_wall_s": res.wall_s,
    }
    notes = [
        "errors on the midpoint grid (not the fitting nodes), zero speed, activations 0.05/0.5/1; "
        "'with_speed' adds tendon speeds +-0.25 v_max l_opt",
        "MuJoCo tension = -actuator_force + actuator damping x speed (damping stands in for "
        "Millard's fibre damping)",
        "MyoConverter's committed fits (activation 1 only): median 0.035-0.058",
    ]
    notes += [f"{f.name}: {f.reason}" for f in fits if not f.matched]
    notes += [f"{f.name}: RMS {f.rms:.4f} F0 (a = 0.05/0.5/1: "
              f"{'/'.join(f'{x:.4f}' for x in f.rms_by_activation)}); fitted to the same muscle with "
              f"a rigid tendon {f.rms_rigid_fit:.4f}: the tendon's compliance (fibre length at a "
              "given tendon length moves with activation; MuJoCo's force is linear in activation "
              "at a given length)" for f in _compliance_limited(fits)]
    return CheckResult(metrics, {"force_rms_norm_median": ("<=", MEDIAN_MAX),
                                 "force_rms_norm_max": ("<=", MAX_MAX),
                                 "formula_vs_mj_forward_max_err_norm": ("<=", 1e-9)},
                       notes, {"muscles": rows})


def _compliance_limited(fits) -> list:
    """Fits above the median target whose rigid-tendon fit is under 0.7 of their error."""
    return [f for f in fits if f.rms > MEDIAN_MAX and f.rms_rigid_fit < 0.7 * f.rms]


def _bench_poses(pkg, n: int, seed: int) -> np.ndarray:
    from readysim_mj.muscles.fit import _sampleable

    cmap = pkg.coordinate_map()
    rng = np.random.default_rng(seed)
    q = np.tile(cmap.defaults, (n, 1))
    for i in _sampleable(pkg.meta):
        name = cmap.coordinates[i]
        if name.endswith("_r") or not any(c.endswith("_r") for c in cmap.coordinates):
            q[:, i] = rng.uniform(*cmap.ranges[i], size=n)
    return q


@register("bench", "muscle-force", "Hill and fitted MuJoCo muscle forces vs OpenSim 4.6, time per pose")
def bench_muscle_force(ctx: CheckContext) -> CheckResult:
    """Hill and fitted MuJoCo muscle forces at random poses vs OpenSim 4.6, time per pose."""
    import mujoco

    from readysim_mj.muscles.fit import apply_fit, fit_model, hill_params_from_meta
    from readysim_mj.muscles.hill import hill_force
    from readysim_mj.peer.opensim_peer import load_opensim_model

    n = BENCH_POSES_QUICK if ctx.quick else int(ctx.options.get("poses", BENCH_POSES))
    with tempfile.TemporaryDirectory(prefix="readysim_mbench_") as tmp:
        pkg, osim_path = _lenhart_package(ctx, Path(tmp))
        t = time.perf_counter()
        res = fit_model(pkg, quick=True, verify=False)
        fit_s = time.perf_counter() - t
        spec, meta = apply_fit(pkg, res)
        model = spec.compile()
    entries = meta["muscles"]
    names = [e["name"] for e in entries]
    q = _bench_poses(pkg, n, 11)
    cmap = pkg.coordinate_map()
    qp = cmap.qpos(q)
    aid = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, e["actuator"])
                    for e in entries])
    d = mujoco.MjData(model)
    d.act[model.actuator_actadr[aid]] = BENCH_ACTIVATION
    L = np.empty((n, len(names)))
    T = np.empty((n, len(names)))
    t = time.perf_counter()
    for k in range(n):
        d.qpos[:] = qp[k]
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        mujoco.mj_tendon(model, d)
        mujoco.mj_transmission(model, d)
        mujoco.mj_fwdActuation(model, d)
        L[k] = d.actuator_length[aid]
        T[k] = -d.actuator_force[aid]
    mj_s = (time.perf_counter() - t) / n
    hp = hill_params_from_meta(entries)
    t = time.perf_counter()
    st = hill_force(hp, L, 0.0, BENCH_ACTIVATION, tendon="model")
    hill_s = (time.perf_counter() - t) / n
    F_hill = st.tendon_force

    om = load_opensim_model(osim_path)
    state = om.initSystem()
    cs = om.getCoordinateSet()
    ocoords = {cs.get(i).getName(): cs.get(i) for i in range(cs.getSize())}
    msc = om.getMuscles()
    omus = [msc.get(nm) for nm in names]
    sampled = [i for i in range(len(cmap.coordinates)) if np.ptp(q[:, i]) > 0]
    F_os = np.empty((n, len(names)))
    L_os = np.empty((n, len(names)))
    import opensim

    level = opensim.Logger.getLevelString()
    opensim.Logger.setLevelString("Error")  # Millard's 'at minimum fibre length' warnings
    t = time.perf_counter()
    for k in range(n):
        for i in sampled:
            ocoords[cmap.coordinates[i]].setValue(state, float(q[k, i]), False)
        for m in omus:
            m.setActivation(state, BENCH_ACTIVATION)
        om.equilibrateMuscles(state)
        om.realizeDynamics(state)
        for j, m in enumerate(omus):
            F_os[k, j] = m.getTendonForce(state)
            L_os[k, j] = m.getLength(state)
    os_s = (time.perf_counter() - t) / n
    opensim.Logger.setLevelString(level)
    f0 = hp.max_isometric_force
    rms = lambda x: float(np.sqrt(np.mean(x * x)))  # noqa: E731
    e_mj = (T - F_hill) / f0
    e_os = (F_hill - F_os) / f0
    # Hill on OpenSim's own lengths: the Hill reference itself vs OpenSim (paths aside)
    F_hill_os = hill_force(hp, L_os, 0.0, BENCH_ACTIVATION, tendon="model").tendon_force
    metrics = {
        "n_poses": n, "n_muscles": len(names), "activation": BENCH_ACTIVATION,
        "mujoco_s_per_pose": mj_s, "hill_s_per_pose": hill_s, "opensim_s_per_pose": os_s,
        "speedup_mujoco_vs_opensim": os_s / mj_s, "speedup_hill_vs_opensim": os_s / hill_s,
        "mujoco_vs_hill_rms_norm": rms(e_mj),
        "mujoco_vs_hill_max_norm": float(np.max(np.abs(e_mj))),
        "hill_vs_opensim_rms_norm": rms(e_os),
        "hill_on_opensim_lengths_vs_opensim_max_norm": float(np.max(np.abs((F_hill_os - F_os) / f0))),
        "mujoco_vs_opensim_rms_norm": rms((T - F_os) / f0),
        "length_rms_mm": rms(L - L_os) * 1e3,
        "fit_s_quick_grid": fit_s,
    }
    rows = [{"muscle": nm, "mj_vs_hill_rms": rms(e_mj[:, j]), "hill_vs_opensim_rms": rms(e_os[:, j]),
             "length_rms_mm": rms(L[:, j] - L_os[:, j]) * 1e3} for j, nm in enumerate(names)]
    notes = ["poses: right-leg primary rotational coordinates uniform in their ranges, the rest at "
             "defaults; MuJoCo parameters from a quick-grid fit",
             "mujoco_s_per_pose: kinematics, tendons, transmission, actuation (no collision); "
             "opensim_s_per_pose: set coordinates + activations, equilibrateMuscles, "
             "realizeDynamics, read tendon forces; Hill: one vectorised compliant solve"]
    return CheckResult(metrics, {"hill_on_opensim_lengths_vs_opensim_max_norm": ("<=", 1e-5)},
                       notes, {"muscles": rows})
