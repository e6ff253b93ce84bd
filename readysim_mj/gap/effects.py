"""Effect library: candidate unmodelled effects, each a named, bounded edit of a run's inputs.

An :class:`Effect` has a name, a family, a physical description, parameters with bounds and an
"off" value (the baseline model), the channels it can move (``group:column`` glob patterns),
the first pipeline stage it changes (so earlier stages are reused), and ``apply(inputs,
params) -> inputs`` (a modified copy; the MjModel is copied before it is edited).
``magnitude(m)`` maps a twin's scalar ``NAME=MAGNITUDE`` to a parameter vector (its documented
direction); ``NAME.param=value`` sets parameters one by one. Effects that need a stage the
project does not have yet name it in ``requires`` and report ``available(inputs)`` False.
Other modules add effects with :func:`register_effect`. Knee deformability settles the
secondary knee coordinates per frame (:mod:`readysim_mj.gap.deform`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from readysim_mj.errors import ModelError
from readysim_mj.gap.pipeline import RunInputs

__all__ = ["Param", "Effect", "register_effect", "get_effect", "effect_names", "EFFECTS",
           "params_from_spec"]


@dataclass(frozen=True)
class Param:
    """One parameter: name, bounds [lo, hi], off (the baseline value), unit."""

    name: str
    lo: float
    hi: float
    off: float = 0.0
    unit: str = "-"


@dataclass(frozen=True, eq=False)
class Effect:
    name: str
    family: str
    description: str
    params: tuple[Param, ...]
    channels: tuple[str, ...]
    stage: str
    apply: Callable[[RunInputs, np.ndarray], RunInputs]
    magnitude: Callable[[float], np.ndarray]
    requires: tuple[str, ...] = ()
    available: Callable[[RunInputs], bool] = lambda inp: True
    # the effect acts through the knee's ligament-contact balance: a twin's truth balances the
    # elastic foundation there, not the baseline's soft contact
    ef_truth: bool = False

    @property
    def off(self) -> np.ndarray:
        return np.array([p.off for p in self.params])

    @property
    def lo(self) -> np.ndarray:
        return np.array([p.lo for p in self.params])

    @property
    def hi(self) -> np.ndarray:
        return np.array([p.hi for p in self.params])

    def moves(self, channel_id: str) -> bool:
        from fnmatch import fnmatch

        return any(fnmatch(channel_id, pat) for pat in self.channels)


EFFECTS: dict[str, Effect] = {}


def register_effect(effect: Effect) -> Effect:
    EFFECTS[effect.name] = effect
    return effect


def get_effect(name: str) -> Effect:
    if name not in EFFECTS:
        raise ModelError(f"unknown effect {name!r}; known: {', '.join(sorted(EFFECTS))}")
    return EFFECTS[name]


def effect_names() -> list[str]:
    return sorted(EFFECTS)


def params_from_spec(effect: Effect, magnitude: float | None = None,
                     values: dict[str, float] | None = None) -> np.ndarray:
    """Parameter vector from a magnitude (the effect's direction) and/or named values, clipped
    to the bounds (a value outside them raises ModelError)."""
    p = effect.off.copy() if magnitude is None else np.asarray(effect.magnitude(float(magnitude)), float)
    names = [q.name for q in effect.params]
    for k, v in (values or {}).items():
        if k not in names:
            raise ModelError(f"effect {effect.name!r} has no parameter {k!r}; expected one of "
                             f"{', '.join(names)}")
        p[names.index(k)] = float(v)
    bad = (p < effect.lo - 1e-12) | (p > effect.hi + 1e-12)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ModelError(f"effect {effect.name!r} parameter {names[i]}={p[i]:g} outside its bounds "
                         f"[{effect.lo[i]:g}, {effect.hi[i]:g}]")
    return p


def _check(p: np.ndarray, n: int, name: str) -> np.ndarray:
    p = np.asarray(p, float).ravel()
    if p.size != n or not np.all(np.isfinite(p)):
        raise ModelError(f"effect {name!r}: expected {n} finite parameters, got {p.size}")
    return p


def _model_copy(inp: RunInputs):
    return inp.model.__copy__()


def _marker_body(inp: RunInputs) -> list[str]:
    mk = {m["name"]: m for m in inp.meta.get("markers", [])}
    return [str(mk[n].get("body", "")) for n in inp.marker_names]


# ------------------------------------------------------------------------------ markers

THIGH_BODIES = ("femur_r", "femur_distal_r")
SHANK_BODIES = ("tibia_r", "tibia_proximal_r")


def _sta(inp: RunInputs, p: np.ndarray) -> RunInputs:
    p = _check(p, 4, "soft_tissue_artefact")
    sta = inp.marker_sta.copy()
    for k, b in enumerate(_marker_body(inp)):
        if b in THIGH_BODIES:
            sta[k] += (p[0], 0.0, p[1])
        elif b in SHANK_BODIES:
            sta[k] += (p[2], 0.0, p[3])
    return inp.replace(marker_sta=sta)


register_effect(Effect(
    "soft_tissue_artefact", "soft_tissue_artefact",
    "Skin markers of the thigh and shank slide over the bone in proportion to knee flexion "
    "(anterior-posterior and medio-lateral, in the segment frame): offset = a * knee_flex.",
    (Param("thigh_ap", -0.03, 0.03, 0.0, "m/rad"), Param("thigh_ml", -0.03, 0.03, 0.0, "m/rad"),
     Param("shank_ap", -0.03, 0.03, 0.0, "m/rad"), Param("shank_ml", -0.03, 0.03, 0.0, "m/rad")),
    ("marker:RTRO.*", "marker:RTHI.*", "marker:RQAD.*", "marker:RKNE.*", "marker:RMKNE.*",
     "marker:RSHU.*", "marker:RTIB.*", "marker:RSHL.*", "marker:RANK.*", "marker:RMED.*",
     "kinematics:*"),
    "ik", _sta, lambda m: np.array([m, 0.5 * m, 0.6 * m, -0.3 * m])))

MISPLACED = ("RKNE", "RTHI", "RSHU", "RANK")


def _misplace(inp: RunInputs, p: np.ndarray) -> RunInputs:
    p = _check(p, 3 * len(MISPLACED), "marker_misplacement").reshape(-1, 3)
    off = inp.marker_offset.copy()
    for name, d in zip(MISPLACED, p, strict=True):
        if name in inp.marker_names:
            off[inp.marker_names.index(name)] += d
    return inp.replace(marker_offset=off)


register_effect(Effect(
    "marker_misplacement", "marker_misplacement",
    "A marker stuck away from the landmark the model assumes: a constant offset in its "
    "segment's frame (lateral knee, thigh, shank and lateral ankle markers).",
    tuple(Param(f"{n}_{a}", -0.03, 0.03, 0.0, "m") for n in MISPLACED for a in "xyz"),
    tuple(f"marker:{n}.*" for n in MISPLACED) + ("kinematics:*",),
    "ik", _misplace,
    lambda m: np.array([m, 0.0, 0.5 * m] + [0.0] * (3 * len(MISPLACED) - 3))))

# ------------------------------------------------------------------------------ segments, plates

SEGMENTS = {"thigh": ("femur_r", "femur_distal_r"), "shank": ("tibia_r", "tibia_proximal_r"),
            "foot": ("talus_r", "calcn_r")}


def _mass(inp: RunInputs, p: np.ndarray) -> RunInputs:
    p = _check(p, len(SEGMENTS), "segment_mass_inertia")
    m = _model_copy(inp)
    for s, (_, bodies) in zip(p, SEGMENTS.items(), strict=True):
        for b in bodies:
            bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b)
            if bid >= 0:
                m.body_mass[bid] *= 1.0 + s
                m.body_inertia[bid] *= 1.0 + s
    return inp.replace(model=m)


register_effect(Effect(
    "segment_mass_inertia", "segment_mass_inertia",
    "Segment mass and inertia off by a factor (1 + s) per segment (thigh, shank, foot), "
    "e.g. from regression-based anthropometry.",
    tuple(Param(s, -0.5, 0.5, 0.0, "-") for s in SEGMENTS),
    ("torque:*", "activation:*"), "id", _mass, lambda m: np.array([m, 0.6 * m, 0.3 * m])))


def _cop(inp: RunInputs, p: np.ndarray) -> RunInputs:
    p = _check(p, 2, "cop_offset")
    return inp.replace(cop_offset=inp.cop_offset + np.array([p[0], 0.0, p[1]]))


register_effect(Effect(
    "cop_offset", "cop_offset",
    "Force-plate centre of pressure offset (calibration or plate-to-lab registration error), "
    "constant in the ground frame (x forward, z lateral).",
    (Param("dx", -0.06, 0.06, 0.0, "m"), Param("dz", -0.06, 0.06, 0.0, "m")),
    ("torque:*", "activation:*"), "id", _cop, lambda m: np.array([m, 0.5 * m])))

# ------------------------------------------------------------------------------ muscles

MUSCLE_GROUPS = {
    "quadriceps": ("vasmed", "vasint", "vaslat", "recfem"),
    "hamstrings": ("semimem", "semiten", "bfsh", "bflh"),
    "gastrocnemius": ("gasmed", "gaslat"),
    "ankle": ("soleus", "tibant"),
    "hip": ("glmax", "iliacus", "psoas"),
}


def _group_of(name: str) -> str | None:
    for g, pre in MUSCLE_GROUPS.items():
        if any(name.startswith(p) for p in pre):
            return g
    return None


def _strength(inp: RunInputs, p: np.ndarray) -> RunInputs:
    p = _check(p, len(MUSCLE_GROUPS), "muscle_strength")
    f0 = inp.hill.max_isometric_force.copy()
    keys = list(MUSCLE_GROUPS)
    for i, n in enumerate(inp.hill.names):
        g = _group_of(n)
        if g is not None:
            f0[i] *= 1.0 + p[keys.index(g)]
    return inp.replace(hill=dataclasses.replace(inp.hill, max_isometric_force=f0))


register_effect(Effect(
    "muscle_strength", "muscle_strength",
    "Maximum isometric force per muscle group off by a factor (1 + s) (quadriceps, hamstrings, "
    "gastrocnemius, ankle, hip), e.g. a subject stronger or weaker than the generic model.",
    tuple(Param(g, -0.6, 1.0, 0.0, "-") for g in MUSCLE_GROUPS),
    ("activation:*",), "so", _strength, lambda m: np.array([m, -0.5 * m, 0.5 * m, 0.0, -0.3 * m])))


def _floor(inp: RunInputs, p: np.ndarray) -> RunInputs:
    p = _check(p, 1, "coactivation_floor")
    return inp.replace(activation_floor=np.maximum(inp.activation_floor, p[0]))


register_effect(Effect(
    "coactivation_floor", "coactivation_floor",
    "Antagonist co-activation: every muscle stays at or above an activation floor (joint "
    "stiffening), which a minimum-effort SO never chooses.",
    (Param("floor", 0.0, 0.3, 0.0, "-"),), ("activation:*",), "so", _floor, lambda m: np.array([m])))


def _tendon(inp: RunInputs, p: np.ndarray) -> RunInputs:
    p = _check(p, 1, "tendon_compliance")
    return inp.replace(tendon_strain=float(p[0]) if p[0] >= 2e-3 else 0.0)


register_effect(Effect(
    "tendon_compliance", "tendon_compliance",
    "Compliant tendons (Hill fibre-tendon equilibrium, tendon strain e0 at F0) instead of "
    "rigid ones: fibre operating lengths, hence force capacity and activations, change.",
    (Param("strain_at_f0", 0.0, 0.1, 0.0, "-"),), ("activation:*",), "so", _tendon,
    lambda m: np.array([m])))

DISTAL_VASTI = ("vasmed_m_r", "vasmed_i_r", "vaslat_i_r")


def _vasti_available(inp: RunInputs) -> bool:
    return all(n in inp.hill.names for n in DISTAL_VASTI)


def _vasti(inp: RunInputs, p: np.ndarray) -> RunInputs:
    from readysim_mj.mjcf.default_model import UNITS

    p = _check(p, 1, "multi_fibre_vasti")
    if not _vasti_available(inp):
        raise ModelError("multi_fibre_vasti needs the distal vasti units " + ", ".join(DISTAL_VASTI))
    m = _model_copy(inp)
    shift = {u.name: np.array(u.origin_shift) for u in UNITS}
    for n in DISTAL_VASTI:
        t = inp.muscle_tendons[inp.hill.names.index(n)]
        adr = int(m.tendon_adr[t])
        if int(m.wrap_type[adr]) != int(mujoco.mjtWrap.mjWRAP_SITE):
            raise ModelError(f"tendon of {n!r} does not start at a site")
        sid = int(m.wrap_objid[adr])
        m.site_pos[sid] = m.site_pos[sid] + p[0] * shift[n]
    return inp.replace(model=m)


register_effect(Effect(
    "multi_fibre_vasti", "multi_fibre_vasti",
    "Vasti as several fibre units with their own lines of action: the oblique/inferior units' "
    "origins moved by s times their distal offset from the model's (s = 0: the model's units).",
    (Param("origin_shift_scale", -1.0, 1.5, 0.0, "-"),),
    ("activation:vasmed*", "activation:vaslat*", "activation:vasint*", "activation:recfem*"),
    "so", _vasti, lambda m: np.array([m]), available=_vasti_available))

# ------------------------------------------------------------------------------ knee

LIGAMENT_GROUPS = {"cruciate": ("ACL", "PCL"), "collateral": ("MCL", "LCL")}


def _ligaments(inp: RunInputs, p: np.ndarray) -> RunInputs:
    p = _check(p, len(LIGAMENT_GROUPS), "ligament_stiffness")
    m = _model_copy(inp)
    for s, (_, pre) in zip(p, LIGAMENT_GROUPS.items(), strict=True):
        for lig in inp.meta.get("ligaments", []):
            if any(lig["name"].startswith(x) for x in pre):
                for tn in lig.get("tendons", [lig["name"]]):
                    t = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, tn)
                    if t >= 0:
                        m.tendon_stiffnesspoly[t, 0] *= 1.0 + s
    return inp.replace(model=m)


def _has_knee(inp: RunInputs) -> bool:
    return bool(inp.meta.get("ligaments")) and inp.model.npair > 0


register_effect(Effect(
    "ligament_stiffness", "ligament_stiffness",
    "Ligament linear stiffness per bundle group (cruciates, collaterals) off by (1 + s): the "
    "secondary knee kinematics the ligaments and contact settle change.",
    tuple(Param(g, -0.6, 1.5, 0.0, "-") for g in LIGAMENT_GROUPS),
    ("kinematics:*", "marker:*"), "knee", _ligaments, lambda m: np.array([m, 0.5 * m]),
    available=_has_knee, ef_truth=True))


def _cartilage(inp: RunInputs, p: np.ndarray) -> RunInputs:
    p = _check(p, 1, "cartilage_stiffness")
    m = _model_copy(inp)
    # MuJoCo's linear soft contact: the secant stiffness of a curved surface on the layer at
    # a given load, sqrt(1 + s) (F = pi R (K/H) d^2: d ~ (F / K)^(1/2))
    m.pair_solref[:, 0] *= np.sqrt(1.0 + p[0])
    contact = dict(inp.meta.get("contact") or {})
    contact["ef_modulus_scale"] = float(contact.get("ef_modulus_scale", 1.0)) * (1.0 + p[0])
    return inp.replace(model=m, meta={**inp.meta, "contact": contact})


register_effect(Effect(
    "cartilage_stiffness", "cartilage_stiffness",
    "Cartilage layer modulus off by (1 + s): deeper or shallower overlap under load, hence "
    "different secondary knee kinematics. The elastic foundation's moduli are scaled by "
    "(1 + s) (meta['contact']['ef_modulus_scale']); MuJoCo's linear soft contact by the "
    "equivalent secant stiffness sqrt(1 + s) (a curved surface on a thin layer carries "
    "F ~ K d^2, so at a given load d ~ K^(-1/2)).",
    (Param("scale", -0.7, 2.0, 0.0, "-"),), ("kinematics:*", "marker:*"), "knee", _cartilage,
    lambda m: np.array([m]), available=_has_knee, ef_truth=True))


def _deform(inp: RunInputs, p: np.ndarray) -> RunInputs:
    p = _check(p, 1, "knee_deformability")
    from readysim_mj.gap.deform import can_settle

    if not can_settle(inp):
        raise ModelError("knee_deformability needs secondary knee coordinates, ligaments and "
                         "contact pairs in the model")
    return inp.replace(extra={**inp.extra, "knee_deformable_share": float(p[0])})


def _can_deform(inp: RunInputs) -> bool:
    from readysim_mj.gap.deform import can_settle

    return can_settle(inp)


register_effect(Effect(
    "knee_deformability", "knee_deformability",
    "Secondary knee DOFs settled per frame by ligaments and contact under that frame's muscle "
    "and external loads (readysim_mj.knee.equilibrium.solve_secondary), instead of prescribed "
    "by splines of flexion: prescribed + share * (settled - prescribed), share in [0, 1].",
    (Param("share", 0.0, 1.0, 0.0, "-"),), ("kinematics:*", "marker:*", "contact:*"), "knee",
    _deform, lambda m: np.array([m]), available=_can_deform, ef_truth=True))


def families() -> list[str]:
    return sorted({e.family for e in EFFECTS.values()})


def candidates(inp: RunInputs, names: Sequence[str] | None = None) -> list[Effect]:
    """Effects that can run on ``inp`` (all registered, or those named)."""
    pool = [get_effect(n) for n in names] if names else list(EFFECTS.values())
    return [e for e in pool if e.available(inp)]
