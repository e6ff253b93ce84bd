"""The built-in default model: a right lower limb with a deformable knee, made from numbers.

    python -m readysim_mj.mjcf.default_model --write [--out DIR]

writes the ModelPackage ``readysim_mj/assets/default/`` (or DIR) deterministically. It
needs no data folder: every number is in :mod:`readysim_mj.mjcf.default_dims` (derived
from lenhart2015 and gait2392 by ``tools/derive_default_dims.py``) or in the
dissertation's records (Table 3.1).

Model. Bodies pelvis, femur_r, femur_distal_r, patella_r, tibia_proximal_r, tibia_r,
talus_r, calcn_r (toes lumped) in lenhart2015's OpenSim frames and names; joints built by
the .osim converter's joint code (:mod:`readysim_mj.mjcf.build`) from an OpenSim-like
description, so coordinates are lenhart2015's: pelvis 6 DOF, hip 3, tibiofemoral 6
(``knee_*``), patellofemoral 6 (``pf_*``), ankle 1 (subtalar and mtp welded). Secondary
coordinates: the 5 TF ones other than flexion and the 6 PF ones.

Articular surfaces are MuJoCo primitives fitted to lenhart2015's cartilage: a sphere per
femoral condyle and per trochlear facet, a sphere for the patella, a thin box per tibial
plateau. Only the explicit pairs collide: condyle-plateau (medial, lateral), patella-facet
(medial, lateral) and patella-condyle (medial, lateral), frictionless (condim 1). Each
primitive pair makes at most one contact, so the soft contact is set per pair in closed
form: at rest MuJoCo's contact force is ``f = k r / (d R)`` (depth r, reference stiffness k
from ``solref = (-k, -b)``, scaled by MuJoCo to k / d^2 and multiplied by the impedance d,
regulariser ``R = (1 - d) / d * A0``, ``A0`` the translational inverse weights of the two
bodies at qpos0, d from ``solimp``); with constant impedance ``d = 0.95`` we choose
``k = K R d`` so that each pair has the normal stiffness ``K = 0.5 BW / 1 mm`` (a body
weight over both compartments at ~1 mm of overlap; BW of lenhart2015's 62 kg subject). The knee issue calibrates this against an elastic foundation.

Ligaments: lenhart2015's 76 Blankevoort bundles (k, L0, e_t, damping as given) as
straight site paths (first, via and last points; wrap objects dropped), each through
:func:`readysim_mj.knee.ligaments.add_blankevoort_ligament`. Muscles: the dissertation's
20 Hill units (chapter 4) on lenhart2015's path points, Table 3.1 (model S1) parameters for
the 13 knee units and gait2392's for the other 7, as MuJoCo spatial tendons and muscle
actuators (force = F0, lengthrange = the extreme lengths of a pose sweep over the joints
each crosses, with the knee's secondary coordinates settled at each knee flexion).
Markers: appendix C's lower-limb set as sites ``marker_<name>``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import ModelError
from readysim_mj.mjcf.default_dims import DIMS

GRAVITY = 9.80665
PACKAGE_NAME = "readysim_default_right_leg"
SECONDARY = (
    "knee_add_r", "knee_rot_r", "knee_tx_r", "knee_ty_r", "knee_tz_r",
    "pf_flex_r", "pf_rot_r", "pf_tilt_r", "pf_tx_r", "pf_ty_r", "pf_tz_r",
)
CONTACT_SOLIMP = (0.95, 0.95, 0.001, 0.5, 2.0)  # constant impedance d = 0.95
CONTACT_DEPTH_AT_BW = 0.001  # m of overlap per compartment at half a body weight
PLATEAU_THICKNESS = 0.005  # m, box depth below the fitted plateau plane
EF_PATH_STEP = 0.1  # rad: longest knee-flexion step of settle_path with the elastic foundation
REFERENCE_KNEE_FLEX = 0.5  # rad (~30 deg): where the loaded knee settles from the default pose
SWEEP_KNEE = tuple(round(0.1 * i, 1) for i in range(22))  # rad, knee flexion grid 0..2.1 of the sweep


@dataclass(frozen=True)
class MuscleUnit:
    """One Hill unit: name, lenhart2015 path it follows, parameter source and anatomy."""

    name: str
    path: str  # lenhart2015 muscle whose points it uses
    table: str | None  # Table 3.1 record key (ch3.table3_1.S1.<table>.*) or None
    gait2392: str | None  # gait2392 muscle name when not in Table 3.1
    crosses: tuple[str, ...]  # coordinates it should move (anatomy)
    origin_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, in the origin's body


# The 20 units of the dissertation's chapter 4 (4.3.2): 15 muscles, VM in 3 and VL in 2 units
# and gluteus maximus in 3. VM/VL units share lenhart2015's path; the middle/inferior units'
# origins are moved distally (and medially for VMi) along the femur: our choice, the text
# gives no attachments (the fibres were grouped after Klein Horsman et al. 2007).
UNITS: tuple[MuscleUnit, ...] = (
    MuscleUnit("soleus_r", "soleus_r", None, "soleus_r", ("ankle_flex_r",)),
    MuscleUnit("gasmed_r", "gasmed_r", "gastrocnemius_medial", None, ("knee_flex_r", "ankle_flex_r")),
    MuscleUnit("gaslat_r", "gaslat_r", "gastrocnemius_lateral", None, ("knee_flex_r", "ankle_flex_r")),
    MuscleUnit("tibant_r", "tibant_r", None, "tib_ant_r", ("ankle_flex_r",)),
    MuscleUnit("vasmed_s_r", "vasmed_r", "vastus_medialis_s", None, ("knee_flex_r",)),
    MuscleUnit("vasmed_m_r", "vasmed_r", "vastus_medialis_m", None, ("knee_flex_r",), (0.004, -0.04, -0.004)),
    MuscleUnit("vasmed_i_r", "vasmed_r", "vastus_medialis_i", None, ("knee_flex_r",), (0.008, -0.08, -0.012)),
    MuscleUnit("vasint_r", "vasint_r", "vastus_intermedius", None, ("knee_flex_r",)),
    MuscleUnit("vaslat_s_r", "vaslat_r", "vastus_lateralis_s", None, ("knee_flex_r",)),
    MuscleUnit("vaslat_i_r", "vaslat_r", "vastus_lateralis_i", None, ("knee_flex_r",), (0.006, -0.06, 0.004)),
    MuscleUnit("recfem_r", "recfem_r", "rectus_femoris", None, ("hip_flex_r", "knee_flex_r")),
    MuscleUnit("semimem_r", "semimem_r", "semimembranosus", None, ("hip_flex_r", "knee_flex_r")),
    MuscleUnit("semiten_r", "semiten_r", "semitendinosus", None, ("hip_flex_r", "knee_flex_r")),
    MuscleUnit("bfsh_r", "bfsh_r", "biceps_femoris_short", None, ("knee_flex_r",)),
    MuscleUnit("bflh_r", "bflh_r", "biceps_femoris_long", None, ("hip_flex_r", "knee_flex_r")),
    MuscleUnit("glmax1_r", "glmax1_r", None, "glut_max1_r", ("hip_flex_r",)),
    MuscleUnit("glmax2_r", "glmax2_r", None, "glut_max2_r", ("hip_flex_r",)),
    MuscleUnit("glmax3_r", "glmax3_r", None, "glut_max3_r", ("hip_flex_r",)),
    MuscleUnit("iliacus_r", "iliacus_r", None, "iliacus_r", ("hip_flex_r",)),
    MuscleUnit("psoas_r", "psoas_r", None, "psoas_r", ("hip_flex_r",)),
)

QUADRICEPS = ("vasmed_s_r", "vasmed_m_r", "vasmed_i_r", "vasint_r", "vaslat_s_r", "vaslat_i_r", "recfem_r")

# Appendix C marker set (lower limb, right leg plus the pelvis): name -> (source, weight).
# Sources: lenhart2015 markers; "epicondyle" from the femur bone mesh; "estimate": our
# placement from nearby landmarks (the dissertation gives no coordinates).
# IK weights: ASIS, PSIS, MKNE, LKNE, MANK, LANK = 5, others 1 (ch6 6.4.2).
MARKERS: dict[str, tuple[str, float]] = {
    "RASI": ("R.ASIS", 5.0), "LASI": ("L.ASIS", 5.0), "RPSI": ("R.PSIS", 5.0), "LPSI": ("L.PSIS", 5.0),
    "RCRT": ("estimate", 1.0), "LCRT": ("estimate", 1.0), "RTRO": ("estimate", 1.0),
    "RTHI": ("R.TH2", 1.0), "RQAD": ("R.TH1", 1.0),
    "RKNE": ("R.Knee", 5.0), "RMKNE": ("epicondyle", 5.0),
    "RSHU": ("R.SH1", 1.0), "RTIB": ("R.SH2", 1.0), "RSHL": ("R.SH3", 1.0),
    "RANK": ("R.Ankle", 5.0), "RMED": ("estimate", 5.0),
    "RHEE": ("R.Heel", 1.0), "RMET": ("R.MT5", 1.0), "RTOE": ("estimate", 1.0), "RTIP": ("estimate", 1.0),
}


def default_package_path() -> Path:
    """Folder of the committed default ModelPackage (``readysim_mj/assets/default``)."""
    return Path(__file__).resolve().parent.parent / "assets" / "default"


def body_weight() -> float:
    """Body weight [N] of lenhart2015's subject (total mass x g)."""
    return float(DIMS["total_mass_lenhart2015"]) * GRAVITY


# ----------------------------------------------------------------------------- OpenSim-like description


def _osim_description():
    """The skeleton as an :class:`OsimModel` (bodies, joints, coordinates, markers)."""
    from readysim_mj.io.osim import (
        Body,
        Coordinate,
        FrameRef,
        Ground,
        Joint,
        Marker,
        OsimModel,
        TransformAxis,
    )
    from readysim_mj.io.osim_functions import Constant, LinearFunction

    z3 = np.zeros(3)
    ex, ey, ez = np.eye(3)

    def frame(body: str, t=z3) -> FrameRef:
        return FrameRef(path=f"/bodyset/{body}", body=body, translation=np.asarray(t, float), orientation=z3.copy())

    def coord(name: str, joint: str, kind: str) -> Coordinate:
        c = DIMS["coordinates"][name]
        return Coordinate(
            name=name, joint=joint, motion_type=kind, default_value=float(c["default"]),
            default_speed_value=0.0, range=np.asarray(c["range"], float), clamped=not name.startswith("pelvis"),
            locked=False, prescribed=False, prescribed_function=None, line=None,
        )

    def lin(s: float = 1.0):
        return LinearFunction(slope=s, intercept=0.0)

    def axes6(names: tuple[str, ...], flex_sign: float = 1.0) -> tuple[TransformAxis, ...]:
        rot = (ez, ex, ey)
        out = [TransformAxis(f"rotation{i + 1}", (n,), rot[i], lin(flex_sign if i == 0 else 1.0))
               for i, n in enumerate(names[:3])]
        out += [TransformAxis(f"translation{i + 1}", (n,), np.eye(3)[i], lin()) for i, n in enumerate(names[3:])]
        return tuple(out)

    def fixed_axes(rot1=ex, rot1_coord: str | None = None) -> tuple[TransformAxis, ...]:
        r1 = TransformAxis("rotation1", (rot1_coord,) if rot1_coord else (), rot1, lin() if rot1_coord else Constant(0.0))
        rest = [TransformAxis("rotation2", (), ey, Constant(0.0)), TransformAxis("rotation3", (), ez, Constant(0.0))]
        rest += [TransformAxis(f"translation{i + 1}", (), np.eye(3)[i], Constant(0.0)) for i in range(3)]
        return (r1, *rest)

    fr = DIMS["frames"]

    def joint(name, parent, child, ptrans, coords, axes, jtype="CustomJoint") -> Joint:
        return Joint(
            name=name, type=jtype, parent_socket=f"/bodyset/{parent}", child_socket=f"/bodyset/{child}",
            parent_frame=frame(parent, ptrans) if parent != "ground" else FrameRef("/ground", "ground", z3, z3),
            child_frame=frame(child), coordinates=coords, spatial_transform=axes, frames=(), line=None,
        )

    pel = ("pelvis_tilt", "pelvis_list", "pelvis_rot", "pelvis_tx", "pelvis_ty", "pelvis_tz")
    tf = ("knee_flex_r", "knee_add_r", "knee_rot_r", "knee_tx_r", "knee_ty_r", "knee_tz_r")
    pf = ("pf_flex_r", "pf_rot_r", "pf_tilt_r", "pf_tx_r", "pf_ty_r", "pf_tz_r")
    hip = ("hip_flex_r", "hip_add_r", "hip_rot_r")

    def kinds(names):
        return tuple(coord(n, "", "rotational" if i < 3 else "translational") for i, n in enumerate(names))

    def with_joint(cs, j):
        return tuple(Coordinate(**{**c.__dict__, "joint": j}) for c in cs)

    hip_axes = tuple(TransformAxis(f"rotation{i + 1}", (n,), a, lin()) for i, (n, a) in enumerate(zip(hip, (ez, ex, ey), strict=True)))
    hip_axes += tuple(TransformAxis(f"translation{i + 1}", (), np.eye(3)[i], Constant(0.0)) for i in range(3))
    joints = (
        joint("gnd_pelvis", "ground", "pelvis", z3, with_joint(kinds(pel), "gnd_pelvis"), axes6(pel)),
        joint("hip_r", "pelvis", "femur_r", fr["hip_r"]["translation"], with_joint(kinds(hip), "hip_r"), hip_axes),
        joint("femur_femur_distal_r", "femur_r", "femur_distal_r", fr["femur_femur_distal_r"]["translation"], (),
              fixed_axes(), "WeldJoint"),
        joint("pf_r", "femur_distal_r", "patella_r", z3, with_joint(kinds(pf), "pf_r"), axes6(pf, -1.0)),
        joint("knee_r", "femur_distal_r", "tibia_proximal_r", z3, with_joint(kinds(tf), "knee_r"), axes6(tf, -1.0)),
        joint("tibia_tibia_proximal_r", "tibia_proximal_r", "tibia_r", fr["tibia_tibia_proximal_r"]["translation"], (),
              fixed_axes(), "WeldJoint"),
        joint("ankle_r", "tibia_r", "talus_r", fr["ankle_r"]["translation"],
              (Coordinate(**{**coord("ankle_flex_r", "ankle_r", "rotational").__dict__}),),
              fixed_axes(np.asarray(fr["ankle_r"]["axis"], float), "ankle_flex_r")),
        joint("subtalar_r", "talus_r", "calcn_r", fr["subtalar_r"]["translation"], (), fixed_axes(), "WeldJoint"),
    )
    bodies = tuple(
        Body(name=n, mass=float(b["mass"]), mass_center=np.asarray(b["com"], float),
             inertia=np.asarray(b["inertia"], float), geometry=(), wrap_objects=(), frames=(), line=None)
        for n, b in DIMS["bodies"].items()
    )
    markers = tuple(
        Marker(name=n, body=body, frame=None, location=np.asarray(loc, float), fixed=False, line=None)
        for n, (body, loc) in marker_locations().items()
    )
    return OsimModel(
        name=PACKAGE_NAME, path=Path("readysim_mj/mjcf/default_dims.py"), gravity=np.array([0.0, -GRAVITY, 0.0]),
        credits=None, publications=None, ground=Ground("ground", (), (), ()), bodies=bodies, joints=joints,
        constraints=(), muscles=(), ligaments=(), contact_meshes=(), contact_forces=(), springs=(),
        limit_forces=(), actuators=(), other_forces=(), markers=markers, offset_frames=(), frames={},
        force_groups={}, defaults={}, unsupported=(),
    )


def marker_locations() -> dict[str, tuple[str, list[float]]]:
    """Appendix C markers: name -> (body, location in the body frame, m)."""
    src = DIMS["markers"]
    out: dict[str, tuple[str, list[float]]] = {}
    for name, (source, _) in MARKERS.items():
        if source in src:
            out[name] = (src[source]["body"], list(src[source]["location"]))
    asis, psis = np.asarray(src["R.ASIS"]["location"]), np.asarray(src["R.PSIS"]["location"])
    lasis, lpsis = np.asarray(src["L.ASIS"]["location"]), np.asarray(src["L.PSIS"]["location"])
    # iliac crest: 40% of the way from ASIS to PSIS, 6 cm above their line (estimate)
    out["RCRT"] = ("pelvis", list(np.round(asis + 0.4 * (psis - asis) + [0.0, 0.06, 0.0], 7)))
    out["LCRT"] = ("pelvis", list(np.round(lasis + 0.4 * (lpsis - lasis) + [0.0, 0.06, 0.0], 7)))
    # greater trochanter: lateral to the hip centre at the height of the femoral neck (estimate)
    out["RTRO"] = ("femur_r", [-0.01, -0.02, 0.08])
    # medial epicondyle from the femur bone mesh, in femur_r (femur_distal_r is welded at an offset)
    off = np.asarray(DIMS["frames"]["femur_femur_distal_r"]["translation"])
    out["RMKNE"] = ("femur_r", list(np.round(off + np.asarray(DIMS["femur_landmarks"]["medial_epicondyle"]), 7)))
    # medial malleolus: the lateral one mirrored about the ankle centre, 1 cm higher (estimate)
    ank = np.asarray(src["R.Ankle"]["location"])
    ac = np.asarray(DIMS["frames"]["ankle_r"]["translation"])
    out["RMED"] = ("tibia_r", list(np.round([ank[0], ank[1] + 0.01, 2 * ac[2] - ank[2]], 7)))
    # first metatarsal head and toe tip in calcn_r (estimates from the foot length)
    out["RTOE"] = ("calcn_r", [0.18, 0.0, -0.02])
    out["RTIP"] = ("calcn_r", [0.24, 0.005, 0.0])
    return {k: out[k] for k in MARKERS}


# ----------------------------------------------------------------------------- parameters


def muscle_parameters(unit: MuscleUnit) -> dict[str, Any]:
    """Hill parameters (SI) of a unit with their source."""
    if unit.table is not None:
        from readysim_mj.reference import get

        base = f"ch3.table3_1.S1.{unit.table}"
        return {
            "max_isometric_force": float(get(base + ".F0").value),
            "optimal_fiber_length": float(get(base + ".Lopt").value) * 1e-3,
            "tendon_slack_length": float(get(base + ".Lts").value) * 1e-3,
            "pennation_angle_at_optimal": float(np.deg2rad(get(base + ".pennation").value)),
            "max_contraction_velocity": 10.0,
            "source": f"dissertation Table 3.1, model S1 (records {base}.*); vmax 10 Lopt/s (not given)",
        }
    g = DIMS["gait2392"][unit.gait2392]
    return {
        "max_isometric_force": float(g["max_isometric_force"]),
        "optimal_fiber_length": float(g["optimal_fiber_length"]),
        "tendon_slack_length": float(g["tendon_slack_length"]),
        "pennation_angle_at_optimal": float(g["pennation_angle_at_optimal"]),
        "max_contraction_velocity": float(g["max_contraction_velocity"]),
        "source": f"OpenSim gait2392_millard2012muscle.osim, {unit.gait2392} (line {g['line']})",
    }


def _quat_from_axes(u, v, n) -> np.ndarray:
    from readysim_mj.mjcf.transforms import mat2quat

    return mat2quat(np.c_[u, v, n])


# ----------------------------------------------------------------------------- spec


def _geom_type(name: str):
    import mujoco

    return getattr(mujoco.mjtGeom, f"mjGEOM_{name.upper()}")


def _add_visuals(spec) -> None:
    bone = [0.9, 0.87, 0.78, 1.0]
    fr = DIMS["frames"]
    knee = np.asarray(fr["femur_femur_distal_r"]["translation"])
    ankle = np.asarray(fr["ankle_r"]["translation"])
    vis = [
        ("pelvis", "box", [0.07, 0.05, 0.12], [-0.08, -0.02, 0.0], None),
        ("femur_r", "capsule", [0.018, 0, 0], None, ([0.0, -0.03, 0.0], list(knee + [0.0, 0.04, 0.0]))),
        ("tibia_r", "capsule", [0.017, 0, 0], None, ([0.0, -0.06, 0.0], list(ankle + [0.0, 0.03, 0.0]))),
        ("patella_r", "ellipsoid", [0.01, 0.02, 0.02], [0.0, 0.0, 0.0], None),
        ("calcn_r", "box", [0.11, 0.02, 0.04], [0.1, 0.0, 0.0], None),
    ]
    for body, kind, size, pos, fromto in vis:
        g = spec.body(body).add_geom(name=f"vis_{body}", type=_geom_type(kind), size=size, contype=0,
                                     conaffinity=0, group=1, density=0, rgba=bone)
        if fromto is not None:
            g.fromto = [*fromto[0], *fromto[1]]
        else:
            g.pos = pos


def _add_surfaces(spec) -> dict[str, str]:
    """Contact primitives (contype = conaffinity = 0); returns surface -> geom name."""
    s = DIMS["surfaces"]
    col = [0.3, 0.55, 0.9, 0.6]
    names = {}
    for key in ("condyle_medial", "condyle_lateral", "trochlea_medial", "trochlea_lateral", "patella"):
        d = s[key]
        g = spec.body(d["body"]).add_geom(name=f"contact_{key}", type=_geom_type("sphere"), size=[d["radius"], 0, 0],
                                          pos=d["centre"], contype=0, conaffinity=0, group=2, density=0, rgba=col)
        names[key] = g.name
    for key in ("plateau_medial", "plateau_lateral"):
        d = s[key]
        n = np.asarray(d["normal"], float)
        centre = np.asarray(d["centre"], float) - 0.5 * PLATEAU_THICKNESS * n
        g = spec.body(d["body"]).add_geom(
            name=f"contact_{key}", type=_geom_type("box"), size=[d["half_u"], d["half_v"], 0.5 * PLATEAU_THICKNESS],
            pos=centre, quat=_quat_from_axes(d["u"], d["v"], n), contype=0, conaffinity=0, group=2, density=0, rgba=col,
        )
        names[key] = g.name
    return names


CONTACT_PAIRS: tuple[tuple[str, str, str, str], ...] = (
    # pair name, surface a, surface b, compartment
    ("tf_medial", "condyle_medial", "plateau_medial", "tf_medial"),
    ("tf_lateral", "condyle_lateral", "plateau_lateral", "tf_lateral"),
    ("pf_medial", "trochlea_medial", "patella", "pf"),
    ("pf_lateral", "trochlea_lateral", "patella", "pf"),
    ("pf_condyle_medial", "condyle_medial", "patella", "pf"),
    ("pf_condyle_lateral", "condyle_lateral", "patella", "pf"),
)


def _add_pairs(spec, geoms: dict[str, str]) -> list[dict[str, Any]]:
    from readysim_mj.mjcf.contact import add_contact_pair

    out = []
    for name, a, b, comp in CONTACT_PAIRS:
        pairs = add_contact_pair(spec, [geoms[a]], [geoms[b]], name=name, solimp=CONTACT_SOLIMP)
        out.append({"name": name, "pairs": pairs, "geoms": [geoms[a], geoms[b]], "compartment": comp})
    return out


def _add_ligaments(spec) -> list[dict[str, Any]]:
    from readysim_mj.knee.ligaments import add_blankevoort_ligament

    out = []
    rgba = [0.95, 0.95, 0.6, 1.0]
    for lg in DIMS["ligaments"]:
        sites = []
        for i, p in enumerate(lg["points"]):
            site = spec.body(p["body"]).add_site(name=f"lig_{lg['name']}_{i}", pos=p["location"], size=[0.001, 0, 0],
                                                 group=4)
            sites.append(site.name)
        tendons = add_blankevoort_ligament(
            spec, lg["name"], sites, lg["slack_length"], lg["linear_stiffness"], lg["transition_strain"],
            damping=lg["damping_coefficient"], width=0.0008, rgba=rgba,
        )
        out.append({
            "name": lg["name"], "tendons": tendons, "slack_length": lg["slack_length"],
            "linear_stiffness": lg["linear_stiffness"], "transition_strain": lg["transition_strain"],
            "damping_coefficient": lg["damping_coefficient"], "bodies": [p["body"] for p in lg["points"]],
            "source": f"lenhart2015.osim Blankevoort1991Ligament {lg['name']} (line {lg['line']})",
            "dropped_wraps": lg["dropped_wraps"],
        })
    return out


def _add_muscle_paths(spec) -> None:
    """Muscle sites and spatial tendons (the gastrocnemii wrap a cylinder at the condyles)."""
    fr = DIMS["frames"]
    knee = np.asarray(fr["femur_femur_distal_r"]["translation"])
    # Gastrocnemius wrap: a cylinder along z through the posterior condyles (lenhart2015's
    # Gastroc_at_Condyles_r ellipsoid, centre and AP radius; MuJoCo wraps spheres and cylinders only).
    femur = spec.body("femur_r")
    femur.add_geom(name="wrap_gastroc", type=_geom_type("cylinder"), size=[0.02, 0.05, 0], pos=knee + [0.005, -0.003, 0.0],
                   contype=0, conaffinity=0, group=3, density=0, rgba=[0.6, 0.6, 0.9, 0.3])
    femur.add_site(name="wrap_gastroc_side", pos=knee + [-0.05, 0.0, 0.0], size=[0.002, 0, 0], group=4)
    for unit in UNITS:
        pts = DIMS["muscle_paths"][unit.path]["points"]
        t = spec.add_tendon(name=unit.name)
        t.width = 0.002
        t.rgba = [0.8, 0.2, 0.2, 1.0]
        for i, p in enumerate(pts):
            loc = np.asarray(p["location"], float)
            if i == 0:
                loc = loc + np.asarray(unit.origin_shift)
            site = spec.body(p["body"]).add_site(name=f"mus_{unit.name}_{i}", pos=loc, size=[0.002, 0, 0], group=4)
            if i == len(pts) - 1 and unit.path in ("gasmed_r", "gaslat_r"):
                t.wrap_geom("wrap_gastroc", "wrap_gastroc_side")
            t.wrap_site(site.name)


def _contact_stiffness(model, pair_meta: list[dict[str, Any]]) -> None:
    """solref = (-k, -b) per pair so that its normal stiffness is K = 0.5 BW / CONTACT_DEPTH_AT_BW.

    MuJoCo at rest: a_ref = -k' d r and f = -a_ref / R, with R = (1 - d)/d (invweight0_a +
    invweight0_b) (translational inverse weights at qpos0, as MuJoCo's impedance uses for a
    frictionless contact) and, for a negative solref, k' = k / d_max^2 (efc_KBIP); with
    d = d_max: f = k r / (d R), so k = K R d, and b = 2 sqrt(k) (measured, see the tests).
    """
    import mujoco

    d = CONTACT_SOLIMP[0]
    target = 0.5 * body_weight() / CONTACT_DEPTH_AT_BW
    for p in pair_meta:
        ga, gb = (mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in p["geoms"])
        a0 = float(model.body_invweight0[model.geom_bodyid[ga], 0] + model.body_invweight0[model.geom_bodyid[gb], 0])
        r_reg = (1.0 - d) / d * a0
        k = float(f"{target * r_reg * d:.4g}")
        b = float(f"{2.0 * np.sqrt(k):.4g}")
        p["solref"] = [-k, -b]
        p["solimp"] = list(CONTACT_SOLIMP)
        p["normal_stiffness_n_per_m"] = target


def _new_spec():
    import mujoco

    spec = mujoco.MjSpec()
    spec.modelname = PACKAGE_NAME
    spec.compiler.degree = False
    spec.compiler.autolimits = False
    spec.compiler.balanceinertia = False
    spec.option.gravity = np.array([0.0, -GRAVITY, 0.0])
    spec.option.timestep = 0.001
    spec.compiler.LRopt.mode = mujoco.mjtLRMode.mjLRMODE_NONE  # lengthranges come from our sweep
    return spec


def build_default(sweep: bool = True):
    """Build the default model: (MjSpec, meta). ``sweep=False`` skips actuators' lengthrange sweep."""
    import mujoco

    from readysim_mj.mjcf.build import (
        Conversion,
        ConvertOptions,
        _add_bodies,
        _add_markers,
        _couplings,
    )

    osim = _osim_description()
    spec = _new_spec()
    conv = Conversion(osim=osim, spec=spec, options=ConvertOptions(visual_meshes=False, muscles=False,
                                                                   ligaments=False, contact=False))
    _add_bodies(conv)
    conv.meta["coordinates"] = [
        {"name": c.name, "joint": c.joint, "motion_type": c.motion_type, "range": [float(c.range[0]), float(c.range[1])],
         "default": float(c.default_value), "clamped": bool(c.clamped), "locked": bool(c.locked),
         "role": "secondary" if c.name in SECONDARY else "primary"}
        for c in osim.coordinates
    ]
    _couplings(conv)
    _add_markers(conv)
    for m in conv.meta["markers"]:
        m["weight"] = MARKERS[m["name"]][1]
        m["source"] = MARKERS[m["name"]][0]
    meta = conv.meta
    _add_visuals(spec)
    geoms = _add_surfaces(spec)
    pairs = _add_pairs(spec, geoms)
    meta["ligaments"] = _add_ligaments(spec)
    _add_muscle_paths(spec)
    model = spec.compile()
    _contact_stiffness(model, pairs)
    for p in pairs:
        for pname in p["pairs"]:
            spec.pair(pname).solref = p["solref"]
    meta["contact"] = {"pairs": pairs, "method": "analytic primitives (spheres, boxes) fitted to lenhart2015 cartilage",
                       "surfaces": DIMS["surfaces"], "body_weight_n": body_weight()}
    model = spec.compile()
    # secondary defaults: the settled knee at full extension (ligament pretension only)
    from readysim_mj.mjcf.coords import CoordinateMap

    cmap = CoordinateMap.from_meta(meta, model)
    res = settle(model, cmap, cmap.defaults)
    for c in meta["coordinates"]:
        if c["role"] == "secondary":
            c["default"] = round(float(res.q[cmap.index(c["name"])]), 6) + 0.0
    cmap = CoordinateMap.from_meta(meta, model)
    muscles = []
    ranges = _sweep_lengths(model, cmap) if sweep else {}
    for unit in UNITS:
        par = muscle_parameters(unit)
        act = spec.add_actuator(name=unit.name, target=unit.name)
        act.trntype = mujoco.mjtTrn.mjTRN_TENDON
        act.set_to_muscle(timeconst=[0.01, 0.04], tausmooth=0.0, range=[0.75, 1.05],
                          force=par["max_isometric_force"], scale=200.0, lmin=0.5, lmax=1.6,
                          vmax=par["max_contraction_velocity"], fpmax=1.3, fvmax=1.2)
        if unit.name in ranges:
            act.lengthrange = ranges[unit.name]
        pts = DIMS["muscle_paths"][unit.path]["points"]
        muscles.append({
            "name": unit.name, "tendon": unit.name, "actuator": unit.name, "type": "Millard2012EquilibriumMuscle",
            "max_isometric_force": par["max_isometric_force"], "optimal_fiber_length": par["optimal_fiber_length"],
            "tendon_slack_length": par["tendon_slack_length"],
            "pennation_angle_at_optimal": par["pennation_angle_at_optimal"],
            "max_contraction_velocity": par["max_contraction_velocity"], "curves": {},
            "path": [p["body"] for p in pts], "bodies": sorted({p["body"] for p in pts}),
            "crosses": list(unit.crosses), "source": par["source"],
            "path_source": f"lenhart2015.osim {unit.path} fixed path points"
            + (f", origin moved by {list(unit.origin_shift)} m" if any(unit.origin_shift) else "")
            + (", wraps a cylinder at the condyles" if unit.path in ("gasmed_r", "gaslat_r") else ""),
        })
    meta["muscles"] = muscles
    meta["name"] = PACKAGE_NAME
    meta["provenance"] = {
        "source": "readysim_mj.mjcf.default_dims (from lenhart2015 and gait2392 by tools/derive_default_dims.py)",
        "converter": "readysim_mj.mjcf.default_model",
        "total_mass_kg": float(sum(b.mass for b in osim.bodies)),
        "dims_source": DIMS["source"],
    }
    meta["report"] = conv.report + [
        {"item": "ligaments", "kind": "approximation",
         "detail": "straight site paths; lenhart2015 wrap objects dropped, slack lengths kept", "error": None, "unit": None},
        {"item": "subtalar_r, mtp_r", "kind": "approximation", "detail": "welded; toes lumped into calcn_r by mass",
         "error": None, "unit": None},
    ]
    model = spec.compile()
    spec.add_key(name="default", qpos=cmap.qpos(None))
    return spec, meta


# ----------------------------------------------------------------------------- settle


@dataclass(frozen=True)
class SettleResult:
    """Quasi-static equilibrium of the secondary coordinates.

    q: all coordinates (rad, m); residual: max |generalized force| over the secondary
    coordinates (N or N m); iterations; converged.
    """

    q: np.ndarray
    residual: float
    iterations: int
    converged: bool


@dataclass(frozen=True)
class KneeLoad:
    """Loads of a settle: tendon tensions [N] by tendon name and a compressive force [N]
    along the tibia's long axis (tibia_r +y, applied on the axis 0.2 m below its origin)."""

    tendon_forces: tuple[tuple[str, float], ...] = ()
    tibia_axial: float = 0.0


def standard_load(quadriceps: float = 0.5, axial: float = 0.5) -> KneeLoad:
    """Quadriceps tension ``quadriceps`` BW shared by F0, and ``axial`` BW along the tibia."""
    bw = body_weight()
    f0 = {u.name: muscle_parameters(u)["max_isometric_force"] for u in UNITS if u.name in QUADRICEPS}
    tot = sum(f0.values())
    return KneeLoad(tuple((n, quadriceps * bw * f / tot) for n, f in f0.items()), axial * bw)


def _loads(load: KneeLoad):
    """``load`` as the shared solver's Loads (gravity off)."""
    from readysim_mj.knee.equilibrium import BodyLoad, Loads

    ext = ()
    if load.tibia_axial:
        ext = (BodyLoad("tibia_r", force=(0.0, load.tibia_axial, 0.0), point=(0.0, -0.2, 0.0), frame="body"),)
    return Loads(external=ext, muscle_forces=dict(load.tendon_forces), gravity=False)


def _view(model, cmap, contact_meta=None):
    from readysim_mj.knee.equilibrium import ModelView, model_view

    v = model_view(model, cmap, SECONDARY)
    if contact_meta is None:
        return v
    return ModelView(model=v.model, cmap=v.cmap, meta={**v.meta, "contact": contact_meta})


def _external(model, data, load: KneeLoad) -> np.ndarray:
    """Generalized force of ``load`` at the current position (needs mj_fwdPosition)."""
    from readysim_mj.knee.equilibrium import load_forces

    return load_forces(model, data, _loads(load))


def _residual(model, data, cmap, q, sec, load: KneeLoad) -> np.ndarray:
    """Generalized forces (gravity off) at coordinates ``q`` over the coordinate indices ``sec``."""
    from readysim_mj.knee.equilibrium import evaluate_residual, load_forces

    q = np.asarray(q, float)
    r = evaluate_residual(_view(model, cmap), q, _loads(load))
    names = [cmap.coordinates[i] for i in np.atleast_1d(sec)]
    if all(n in SECONDARY for n in names):
        return np.array([r[SECONDARY.index(n)] for n in names])
    # other coordinates: the same balance through the caller's data
    import mujoco

    data.qpos[:] = cmap.qpos(q)
    data.qvel[:] = 0.0
    data.qacc[:] = 0.0
    grav = model.opt.gravity.copy()
    model.opt.gravity[:] = 0.0
    try:
        mujoco.mj_inverse(model, data)
    finally:
        model.opt.gravity[:] = grav
    tau = cmap.jacobian(q).T @ (data.qfrc_inverse - load_forces(model, data, _loads(load)))
    return tau[sec]


def settle(
    model, cmap, q0, load: KneeLoad | None = None, tol: float = 1e-2, max_iter: int = 80,
    contact: str = "auto", contact_meta=None,
) -> SettleResult:
    """Solve for the secondary coordinates where ligament, contact and external forces balance.

    Gravity off, zero velocity and acceleration, primary coordinates held at ``q0``: the
    project's equilibrium solver (:func:`readysim_mj.knee.equilibrium.solve_secondary`) on
    the SECONDARY coordinates, started from ``q0``'s. ``tol`` in N (translations) and N m
    (rotations); residual: max |r| over the secondary coordinates. contact: the solver's
    contact law ("auto": MuJoCo's soft contact of the primitive pairs; "ef": their elastic
    foundation, which needs ``contact_meta``, the package's meta['contact']).
    """
    from readysim_mj.errors import SolverError
    from readysim_mj.knee.equilibrium import solve_secondary

    q0 = np.array(q0, float)
    try:
        e = solve_secondary(_view(model, cmap, contact_meta), q0, _loads(load or KneeLoad()), init=None,
                            tol_force=tol, tol_torque=tol, max_iter=max_iter, contact=contact)
    except SolverError:  # the loads pull the joint apart: no equilibrium in the ranges
        return SettleResult(q=q0, residual=float("inf"), iterations=0, converged=False)
    res = float(np.max(np.abs(e.residual)))
    return SettleResult(q=e.coordinates.copy(), residual=res, iterations=e.iterations, converged=e.converged)


def settle_path(model, cmap, flexions, load: KneeLoad | None = None, q_start=None,
                contact: str = "auto", contact_meta=None) -> list[np.ndarray]:
    """Settled coordinates at each knee flexion of ``flexions`` (rad), by continuation.

    Starts at REFERENCE_KNEE_FLEX from ``q_start`` (default: the model's defaults) and walks
    up and down through the sorted flexions, each settle warm-started from its neighbour.
    Returns the coordinate vectors in the order of ``flexions``. contact, contact_meta: as
    in :func:`settle`; with contact="ef" the walk takes steps of at most EF_PATH_STEP (the
    elastic foundation sees overlaps up to its proximity range only, 10 mm: a long step's
    warm start can lie deeper and find no contact).
    """
    ki = cmap.index("knee_flex_r")
    q0 = np.array(cmap.defaults if q_start is None else q_start, float)
    q0[ki] = REFERENCE_KNEE_FLEX
    kw = {"contact": contact, "contact_meta": contact_meta}
    ref = settle(model, cmap, q0, load, **kw).q
    order = sorted(set(float(f) for f in flexions))
    out: dict[float, np.ndarray] = {}
    for direction in (1, -1):
        q = ref.copy()
        seq = [f for f in order if f >= REFERENCE_KNEE_FLEX] if direction > 0 else \
            [f for f in reversed(order) if f < REFERENCE_KNEE_FLEX]
        for f in seq:
            if contact == "ef":  # intermediate flexions, not kept
                n_sub = int(np.ceil(abs(f - q[ki]) / EF_PATH_STEP - 1e-9))
                for g in np.linspace(q[ki], f, n_sub + 1)[1:]:
                    q = _ef_step(model, cmap, q, float(g), load, kw)
            else:
                q = q.copy()
                q[ki] = f
                q = settle(model, cmap, q, load, **kw).q
            out[f] = q
    return [out[float(f)] for f in flexions]


def _ef_step(model, cmap, q, flex: float, load, kw, depth: int = 0) -> np.ndarray:
    """Settle at knee flexion ``flex`` warm-started from ``q``; a solve that does not converge
    is redone through the half-way flexion (up to 3 halvings), else its last state is kept."""
    ki = cmap.index("knee_flex_r")
    qn = q.copy()
    qn[ki] = flex
    r = settle(model, cmap, qn, load, **kw)
    if r.converged or depth >= 3:
        return r.q
    mid = _ef_step(model, cmap, q, 0.5 * (q[ki] + flex), load, kw, depth + 1)
    return _ef_step(model, cmap, mid, flex, load, kw, depth + 1)


def _sweep_lengths(model, cmap) -> dict[str, list[float]]:
    """Extreme tendon lengths over a grid of the primary joints each unit crosses (rounded to 0.1 mm)."""
    import mujoco

    data = mujoco.MjData(model)
    grids = {
        "hip_flex_r": np.linspace(-0.5, 2.0, 6), "hip_add_r": np.array([-0.5, 0.0, 0.5]),
        "hip_rot_r": np.array([-0.5, 0.0, 0.5]), "ankle_flex_r": np.linspace(-0.7, 0.5, 5),
    }
    settled = settle_path(model, cmap, SWEEP_KNEE, standard_load())
    tid = {u.name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, u.name) for u in UNITS}
    lo = {u.name: np.inf for u in UNITS}
    hi = {u.name: -np.inf for u in UNITS}
    for qk in settled:
        for hf in grids["hip_flex_r"]:
            for ha in grids["hip_add_r"]:
                for hr in grids["hip_rot_r"]:
                    for af in grids["ankle_flex_r"]:
                        q = qk.copy()
                        for n, v in (("hip_flex_r", hf), ("hip_add_r", ha), ("hip_rot_r", hr), ("ankle_flex_r", af)):
                            q[cmap.index(n)] = v
                        data.qpos[:] = cmap.qpos(q)
                        mujoco.mj_kinematics(model, data)
                        mujoco.mj_comPos(model, data)
                        mujoco.mj_tendon(model, data)
                        for name, i in tid.items():
                            length = float(data.ten_length[i])
                            lo[name] = min(lo[name], length)
                            hi[name] = max(hi[name], length)
    out = {}
    for name in tid:
        a, b = np.floor(lo[name] * 1e4) / 1e4, np.ceil(hi[name] * 1e4) / 1e4
        if b - a < 1e-3:
            raise ModelError(f"default model: muscle {name!r} changes length by < 1 mm over the sweep")
        out[name] = [float(a), float(b)]
    return out


# ----------------------------------------------------------------------------- writing


def write_default(out_dir: str | Path | None = None) -> Path:
    """Generate the default package at ``out_dir`` (default: the committed assets folder)."""
    from readysim_mj.mjcf.package import write_package

    spec, meta = build_default()
    out = Path(out_dir) if out_dir is not None else default_package_path()
    meta = json.loads(json.dumps(meta, default=_json_default))
    return write_package(spec, meta, out, meshes={})


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def load_default():
    """The committed default ModelPackage, loaded."""
    from readysim_mj.mjcf.package import load_package

    return load_package(default_package_path())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m readysim_mj.mjcf.default_model", description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="write the package")
    ap.add_argument("--out", default=None, help="folder (default: readysim_mj/assets/default)")
    args = ap.parse_args(argv)
    if not args.write:
        ap.print_help()
        return 2
    path = write_default(args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
