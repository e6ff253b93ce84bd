"""Knee kinematics in the knee_r / pf_r CustomJoint convention of lenhart2015.

Both joints (parent femur_distal_r; child tibia_proximal_r or patella_r) are
``R = Rz(-flex) Rx(a) Ry(b)`` (body-fixed z, x, y; the first rotation's function is
-flex) with the translation of the child origin expressed in the parent frame:
knee_r: (flex, add, rot) = (knee_flex_r, knee_add_r, knee_rot_r), (tx, ty, tz);
pf_r:   (flex, rot, tilt) = (pf_flex_r, pf_rot_r, pf_tilt_r), (tx, ty, tz).

Decomposition of R = Rz(z) Rx(x) Ry(y): R[2,1] = sin x, R[2,0] = -cos x sin y,
R[2,2] = cos x cos y, R[0,1] = -sin z cos x, R[1,1] = cos z cos x.

Neither joint has offset frames in lenhart2015.osim (parent /bodyset/femur_distal_r, child
/bodyset/tibia_proximal_r or /bodyset/patella_r directly), so the relative transform of
the two bodies IS the joint transform. The converted MJCF realises each joint as three
slides (parent-frame x, y, z) followed by hinges about -z, x, y of the moving frame: the
same R and translation, so ``knee_coordinates`` of a converted model's body transforms
returns its own coordinates (``model_knee_coordinates``; tested). Measured (dynamic-MRI)
and predicted kinematics both go through ``knee_coordinates``.
"""

from __future__ import annotations

import numpy as np

from readysim_mj.errors import ModelError

KNEE_NAMES = ("knee_flex_r", "knee_add_r", "knee_rot_r", "knee_tx_r", "knee_ty_r", "knee_tz_r")
PF_NAMES = ("pf_flex_r", "pf_rot_r", "pf_tilt_r", "pf_tx_r", "pf_ty_r", "pf_tz_r")


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def compose_zxy(coords: np.ndarray) -> np.ndarray:
    """4x4 transform of (flex, x-rotation, y-rotation, tx, ty, tz) [rad, m]."""
    c = np.asarray(coords, float).reshape(6)
    T = np.eye(4)
    T[:3, :3] = _rz(-c[0]) @ _rx(c[1]) @ _ry(c[2])
    T[:3, 3] = c[3:]
    return T


def decompose_zxy(T: np.ndarray) -> np.ndarray:
    """(flex, x-rotation, y-rotation, tx, ty, tz) of 4x4 transforms T ((4, 4) or (n, 4, 4))."""
    T = np.asarray(T, float)
    if T.shape[-2:] != (4, 4):
        raise ModelError(f"expected 4x4 transforms, found shape {T.shape}")
    R = T[..., :3, :3]
    x = np.arcsin(np.clip(R[..., 2, 1], -1.0, 1.0))
    y = np.arctan2(-R[..., 2, 0], R[..., 2, 2])
    z = np.arctan2(-R[..., 0, 1], R[..., 1, 1])
    return np.concatenate([np.stack([-z, x, y], axis=-1), T[..., :3, 3]], axis=-1)


def relative(T_parent: np.ndarray, T_child: np.ndarray) -> np.ndarray:
    """inv(T_parent) @ T_child (batched)."""
    Tp = np.asarray(T_parent, float)
    Tc = np.asarray(T_child, float)
    R = np.swapaxes(Tp[..., :3, :3], -1, -2)
    out = np.zeros(np.broadcast_shapes(Tp.shape, Tc.shape))
    out[..., :3, :3] = R @ Tc[..., :3, :3]
    out[..., :3, 3] = (R @ (Tc[..., :3, 3] - Tp[..., :3, 3])[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


KNEE_BODIES = ("femur_distal_r", "tibia_proximal_r", "patella_r")


def check_rigid(T: np.ndarray, what: str = "transform", tol: float = 1e-4) -> None:
    """Raise ModelError unless every T ((4, 4) or (n, 4, 4)) is a finite rigid transform:
    R^T R = I and det R = +1 within ``tol`` (1e-4: the MRI data are orthonormal to 4e-6),
    last row (0, 0, 0, 1)."""
    T = np.asarray(T, float)
    if T.shape[-2:] != (4, 4):
        raise ModelError(f"{what}: expected 4x4 transforms, found shape {T.shape}")
    T2 = T.reshape(-1, 4, 4)
    if not np.all(np.isfinite(T2)):
        bad = int(np.argmax(~np.all(np.isfinite(T2), axis=(1, 2))))
        raise ModelError(f"{what}: non-finite values in transform {bad}")
    R = T2[:, :3, :3]
    orth = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    row = np.abs(T2[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    for name, err in (("R^T R - I", orth), ("det R - 1", np.abs(det - 1.0)), ("last row", row)):
        if np.any(err > tol):
            i = int(np.argmax(err))
            raise ModelError(f"{what}: transform {i} is not rigid: |{name}| = {err[i]:.3g} "
                             f"(expected <= {tol:g})")


def knee_coordinates(T_femur: np.ndarray, T_tibia: np.ndarray, T_patella: np.ndarray) -> dict[str, np.ndarray]:
    """knee_r and pf_r coordinates from world transforms of femur_distal_r, tibia_proximal_r
    and patella_r (each (4, 4) or (n, 4, 4)): {name: value or (n,)} [rad, m]."""
    for T, b in zip((T_femur, T_tibia, T_patella), KNEE_BODIES, strict=True):
        check_rigid(T, b)
    tf = decompose_zxy(relative(T_femur, T_tibia))
    pf = decompose_zxy(relative(T_femur, T_patella))
    out = {n: tf[..., i] for i, n in enumerate(KNEE_NAMES)}
    out.update({n: pf[..., i] for i, n in enumerate(PF_NAMES)})
    return out


def side_loads(local: np.ndarray, fn: np.ndarray, body: str) -> tuple[float, float, np.ndarray]:
    """(medial, lateral, centre of pressure) of normal forces ``fn`` (n,) at points ``local``
    (n, 3) in the frame of ``body`` (tibia, patella): lateral is +z for a right limb and -z
    for a left one (body names ending in ``_l``); the centre of pressure is the fn-weighted
    mean point (NaN when the forces sum to 0)."""
    side = -1.0 if body.endswith("_l") else 1.0
    lateral = side * local[:, 2] > 0
    w = float(fn.sum())
    cop = (fn[:, None] * local).sum(axis=0) / w if w > 0 else np.full(3, np.nan)
    return float(fn[~lateral].sum()), float(fn[lateral].sum()), cop


def body_transform(model, data, body: str) -> np.ndarray:
    """4x4 world transform of a MuJoCo body from data.xpos / data.xmat."""
    import mujoco

    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    if bid < 0:
        raise ModelError(f"unknown body {body!r}")
    T = np.eye(4)
    T[:3, :3] = data.xmat[bid].reshape(3, 3)
    T[:3, 3] = data.xpos[bid]
    return T


def model_knee_coordinates(model, data) -> dict[str, float]:
    """``knee_coordinates`` of the converted model's femur_distal_r, tibia_proximal_r and
    patella_r at the kinematics of ``data`` (after mj_kinematics / mj_forward)."""
    T = [body_transform(model, data, b) for b in KNEE_BODIES]
    return {k: float(v) for k, v in knee_coordinates(*T).items()}
