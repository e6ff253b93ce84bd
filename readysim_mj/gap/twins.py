"""Withheld-effect twins: "measured" data from a richer model with effects switched on.

The truth is the baseline model with the withheld effects applied (:mod:`readysim_mj.gap.effects`)
driven along a known motion (two gait-like cycles, the second slightly larger and faster, so
the second is a held-out trial) under known force-plate loads; the measurement is what that
truth produces plus Gaussian noise of the given seed: markers (``marker_mm``, default 2 mm),
knee kinematics (``kin_deg`` 0.5 deg, ``kin_mm`` 0.5 mm), torques and activations
(``force_pct`` 5 % of each channel's RMS, at least 2 N m and 0.01). A COP offset is a registration error of the plates:
the "measured" plates carry the true COP minus the offset. The diagnosis sees only the
measurement and the baseline model: the truth parameters stay in ``Twin.truth`` for scoring.
Knee deformability: the truth's secondary knee coordinates are settled per frame by
ligaments and contact (:mod:`readysim_mj.gap.deform`, ``solve_secondary``;
``Twin.meta['knee_settle']`` says with which contact law), while the baseline prescribes them
by splines of flexion; the truth settles every frame (the diagnosis's effect every
``SETTLE_STEP``-th frame, splined in time), at the true poses.
Effects that act through the knee's ligament-contact balance (``Effect.ef_truth``: cartilage
stiffness, ligament stiffness, knee deformability): the truth's knee (its knee table and its
per-frame settling) balances the elastic foundation (``contact_law='ef'``: on the built-in
model's primitive pairs their triangulated faces, :func:`readysim_mj.knee.ef_forces.primitive_layer`),
not MuJoCo's soft contact that the diagnosis's baseline uses, so the truth is not the
diagnosis's own code path; ``Twin.meta['contact_truth']`` says so (``make_twin(..., truth_contact="model")``: the
model's own contact law instead).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from readysim_mj.errors import ModelError
from readysim_mj.gap.channels import ChannelSet, Measurement
from readysim_mj.gap.effects import get_effect, params_from_spec
from readysim_mj.gap.pipeline import RunInputs, make_inputs, run_pipeline

__all__ = ["NoiseSpec", "Twin", "parse_effect_spec", "synthetic_trial", "make_twin", "score_twin"]


@dataclass(frozen=True)
class NoiseSpec:
    marker_mm: float = 2.0
    kin_deg: float = 0.5
    kin_mm: float = 0.5
    force_pct: float = 5.0


@dataclass(frozen=True, eq=False)
class Twin:
    """measurement: the noisy channels (labels 'cycle', 'split'); inputs: baseline RunInputs on
    the measured markers and plates; truth: {effect: params}; train/test: frame masks;
    meta: how the truth was made (``knee_settle``: the settled knee's solver, contact law and
    convergence, when knee deformability is withheld)."""

    measurement: Measurement
    inputs: RunInputs
    truth: dict[str, np.ndarray]
    train: np.ndarray
    test: np.ndarray
    seed: int
    noise: NoiseSpec
    meta: dict[str, Any] = field(default_factory=dict)


def parse_effect_spec(specs: Sequence[str]) -> dict[str, np.ndarray]:
    """``NAME=MAGNITUDE`` or ``NAME.param=VALUE`` (repeatable) -> {effect: params}."""
    mags: dict[str, float] = {}
    vals: dict[str, dict[str, float]] = {}
    for s in specs:
        if "=" not in s:
            raise ModelError(f"effect spec {s!r}: expected NAME=MAGNITUDE or NAME.param=VALUE")
        k, v = s.split("=", 1)
        try:
            x = float(v)
        except ValueError:
            raise ModelError(f"effect spec {s!r}: {v!r} is not a number") from None
        if "." in k:
            e, p = k.split(".", 1)
            get_effect(e)
            vals.setdefault(e, {})[p] = x
        else:
            get_effect(k)
            mags[k] = x
    out = {}
    for e in dict.fromkeys([*mags, *vals]):
        out[e] = params_from_spec(get_effect(e), mags.get(e) if e in mags or e not in vals else None,
                                  vals.get(e))
    return out


def synthetic_trial(pkg, frames_per_cycle: int = 40, cycles: int = 2, rate_hz: float = 40.0):
    """(time, q (n, nc), loads, cycle index (n,), phase % (n,)): gait-like hip/knee/ankle
    motion with a walking pelvis and one force plate under the calcaneus in stance (0-60 %),
    its force aimed from the COP at the hip centre (body weight 60 kg, double hump)."""
    import mujoco

    from readysim_mj.so.inputs import ExternalLoadSet

    cmap = pkg.coordinate_map()
    n = frames_per_cycle * cycles
    t = np.arange(n) / rate_hz
    cyc = np.repeat(np.arange(cycles), frames_per_cycle)
    ph = (np.arange(n) % frames_per_cycle) / frames_per_cycle
    amp = 1.0 + 0.12 * cyc
    phi = 2 * np.pi * ph
    q = np.tile(cmap.defaults, (n, 1))
    swing = np.clip((ph - 0.6) / 0.4, 0, 1)
    knee = 0.08 + amp * (0.25 * np.sin(np.pi * np.clip(ph / 0.4, 0, 1)) ** 2
                         + 0.95 * np.sin(np.pi * swing) ** 2)
    vals = {"hip_flex_r": 0.1 + amp * 0.4 * np.cos(phi), "knee_flex_r": knee,
            "ankle_flex_r": amp * 0.2 * np.sin(phi + 0.5), "hip_add_r": 0.05 * np.sin(phi),
            "hip_rot_r": 0.05 * np.cos(phi), "pelvis_tx": 1.2 * t, "pelvis_tilt": 0.05 * np.sin(2 * phi),
            "pelvis_ty": cmap.defaults[cmap.index("pelvis_ty")] + 0.01 * np.cos(2 * phi)}
    for k, v in vals.items():
        if k in cmap.coordinates:
            q[:, cmap.index(k)] = v
    model = pkg.model
    data = mujoco.MjData(model)
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "calcn_r")
    if bid < 0:
        raise ModelError("synthetic_trial needs a body 'calcn_r'")
    force = np.zeros((n, 1, 3))
    point = np.zeros((n, 1, 3))
    weight = 9.80665 * 60.0
    hip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "femur_r")
    for i in range(n):
        data.qpos[:] = cmap.qpos(q[i])
        mujoco.mj_kinematics(model, data)
        s = ph[i] / 0.6
        if s < 1:
            point[i, 0] = data.xpos[bid] + np.array([0.18 * s - 0.02, -0.04, 0.01])
            d = data.xpos[hip] - point[i, 0]  # the plate force points at the hip, as in walking
            force[i, 0] = weight * (0.9 * np.sin(np.pi * s) + 0.25 * np.sin(3 * np.pi * s)) * d / np.linalg.norm(d)
        else:
            point[i, 0] = data.xpos[bid]
    loads = ExternalLoadSet(time=t, names=("plate1",), bodies=("calcn_r",), force_frame=("ground",),
                            point_frame=("ground",), force=force, point=point,
                            torque=np.zeros((n, 1, 3)), has_point=(True,))
    return t, q, loads, cyc, ph * 100.0


def _apply_all(inp: RunInputs, effects: Mapping[str, np.ndarray]) -> RunInputs:
    for name, p in effects.items():
        e = get_effect(name)
        if not e.available(inp):
            raise ModelError(f"effect {name!r} cannot run on this model (needs {', '.join(e.requires) or 'parts it lacks'})")
        inp = e.apply(inp, np.asarray(p, float))
    return inp


TRUTH_CONTACTS = ("ef", "model")


def make_twin(pkg, effects: Mapping[str, np.ndarray], noise: NoiseSpec | None = None, seed: int = 0,
              frames_per_cycle: int = 40, truth_contact: str = "ef") -> Twin:
    """Truth = baseline + ``effects`` along :func:`synthetic_trial`; measurement = truth + noise.

    truth_contact: "ef" (default) the truth's knee balances the elastic foundation when a
    withheld effect acts through the knee's ligament-contact balance (``Effect.ef_truth``);
    "model": the model's own contact law, the diagnosis's code path (isolates the effect from
    the two contact laws' difference)."""
    if truth_contact not in TRUTH_CONTACTS:
        raise ModelError(f"truth_contact must be one of {TRUTH_CONTACTS}, found {truth_contact!r}")
    noise = noise or NoiseSpec()
    rng = np.random.default_rng(seed)
    t, q, loads, cyc, ph = synthetic_trial(pkg, frames_per_cycle)
    base_true = make_inputs(pkg, t, None, loads)
    truth_inp = _apply_all(base_true, effects)
    off = truth_inp.cop_offset
    meas_pt = loads.point - off[None, None, :]
    from dataclasses import replace

    meas_loads = replace(loads, point=meas_pt)
    truth_inp = truth_inp.replace(loads=meas_loads)
    if "knee_deformable_share" in truth_inp.extra:  # the truth settles every frame
        truth_inp = truth_inp.replace(extra={**truth_inp.extra, "knee_settle_step": 1})
    ef_truth = truth_contact == "ef" and any(get_effect(e).ef_truth for e in effects)
    if ef_truth:  # a contact effect: the truth's knee balances the elastic foundation
        truth_inp = truth_inp.replace(extra={**truth_inp.extra, "contact_law": "ef"})
    out = run_pipeline(truth_inp, q_known=q)
    ch = {}
    for g, cs in out.channels.items():
        v = cs.values
        if g == "marker":
            sd = np.full(v.shape[1], noise.marker_mm * 1e-3)
        elif g == "kinematics":
            sd = np.array([noise.kin_mm * 1e-3 if u == "m" else np.deg2rad(noise.kin_deg) for u in cs.units])
        else:
            rms = np.sqrt(np.mean(v * v, axis=0))
            sd = np.maximum(noise.force_pct / 100.0 * rms, 0.01 if g == "activation" else 2.0)
        ch[g] = ChannelSet(g, cs.columns, cs.units, v + rng.normal(size=v.shape) * sd[None, :], sd)
    labels = {"cycle": cyc, "phase_pct": ph, "split": np.where(cyc == 0, "train", "test")}
    meas = Measurement(time=t, channels=ch, labels=labels)
    xyz = ch["marker"].values.reshape(len(t), -1, 3)
    base = make_inputs(pkg, t, xyz, meas_loads, base_true.marker_names)
    meta: dict[str, Any] = {}
    if ef_truth:
        meta["contact_truth"] = {
            "law": "elastic foundation (readysim_mj.knee.ef_forces; primitive pairs: their "
                   "triangulated faces on two linear layers, ef_forces.primitive_layer)",
            "ef_modulus_scale": float((truth_inp.meta.get("contact") or {}).get("ef_modulus_scale", 1.0)),
            "baseline": "MuJoCo's soft contact of the model's pairs"}
    if out.knee_settle is not None:
        meta["knee_settle"] = {**out.knee_settle.summary(), "truth": "secondary knee DOFs settled "
                               "per frame by ligaments and contact", "baseline": "secondary knee "
                               "DOFs prescribed by cubic splines of knee flexion (the knee table)"}
    return Twin(measurement=meas, inputs=base, truth={k: np.asarray(v, float) for k, v in effects.items()},
                train=cyc == 0, test=cyc == 1, seed=seed, noise=noise, meta=meta)


def score_twin(twin: Any, diag: Any) -> dict[str, Any]:
    """Per-twin scores: top1, localization, shrink, false positive, parameter recovery."""
    truth = set(twin.truth)
    sel = diag.selected
    top = sel.effects[0] if sel is not None else None
    worst = max(diag.baseline_gap_all.items(), key=lambda kv: kv[1] if np.isfinite(kv[1]) else -1)[0]
    row: dict[str, Any] = {"withheld": "+".join(sorted(truth)) or "none", "top": top or "none",
                           "top_channel": worst, "shrink": sel.shrink if sel else 0.0,
                           "gap": diag.baseline_gap_test, "seconds": diag.seconds}
    if not truth:
        row.update(false_positive=sel is not None)
        return row
    row["top1"] = top in truth
    row["localized"] = any(get_effect(e).moves(worst) for e in truth)
    if len(truth) == 1 and top in truth:
        e = get_effect(top)
        p = sel.split([get_effect(n) for n in sel.effects])[top]
        pt = twin.truth[top]
        row["param_rel_err"] = float(np.linalg.norm(p - pt) / max(np.linalg.norm(pt - e.off), 1e-12))
        f1 = next(f for f in diag.fits if f.effects == (top,))
        row["shrink"] = f1.shrink
    elif len(truth) == 1:
        row["param_rel_err"] = 1.0
    return row
