"""The demo's generated activity and its end-to-end run (the run itself is marked slow)."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from readysim_mj import demo
from readysim_mj.mjcf.default_model import load_default


@pytest.fixture(scope="module")
def pkg():
    return load_default()


@pytest.fixture(scope="module")
def motion(pkg):
    return demo.activity_coordinates(pkg, rate=25.0)


def test_activity_phases_and_ranges(pkg, motion):
    t, q, info = motion
    cmap = pkg.coordinate_map()
    labels = [p[0] for p in info["phases"]]
    assert labels[:4] == ["seated", "chair rise", "standing", "walking"]
    knee = np.rad2deg(q[:, cmap.index("knee_flex_r")])
    hip = np.rad2deg(q[:, cmap.index("hip_flex_r")])
    assert knee[0] == pytest.approx(90.0, abs=0.5) and hip[0] == pytest.approx(85.0, abs=0.5)  # seated
    walk = ~np.isnan(info["phase"])
    assert 50.0 < knee[walk].max() < 65.0  # swing flexion
    # pelvis travels forward while walking, rises during the chair rise
    tx = q[:, cmap.index("pelvis_tx")]
    ty = q[:, cmap.index("pelvis_ty")]
    assert tx[-1] - tx[0] > 1.5
    r0, r1 = info["rise_span"]
    assert ty[np.searchsorted(t, r1)] - ty[0] > 0.2
    for c in cmap.coordinates:  # within the model's coordinate ranges
        meta = next(x for x in pkg.meta["coordinates"] if x["name"] == c)
        lo, hi = meta["range"]
        assert np.all(q[:, cmap.index(c)] >= lo - 1e-9) and np.all(q[:, cmap.index(c)] <= hi + 1e-9), c


def test_foot_stays_on_the_floor_before_walking(pkg, motion):
    t, q, info = motion
    cmap = pkg.coordinate_map()
    m = pkg.model
    d = mujoco.MjData(m)
    heel, toe = m.site("marker_RHEE").id, m.site("marker_RTOE").id
    calcn = m.body("calcn_r").id
    before = t < info["phases"][3][1]
    low, cx = [], []
    for row in q[before]:
        d.qpos[:] = cmap.qpos(row)
        mujoco.mj_kinematics(m, d)
        low.append(min(d.site_xpos[heel][1], d.site_xpos[toe][1]))
        cx.append(d.xpos[calcn][0])
    # the 5 Hz smoothing of the pelvis path leaves the planted foot within a few mm
    assert np.max(np.abs(low)) < 0.005
    assert np.ptp(cx) < 0.005


def test_distribution_rule(pkg, motion):
    t, q, info = motion
    s, r = demo._shares(t, info)
    assert np.all((s >= 0) & (s <= 1)) and np.all((r >= 0) & (r <= 1))
    assert r[0] == pytest.approx(demo.SEATED_FEET_SHARE)
    assert s[0] == pytest.approx(0.5)  # both feet while seated
    phi = np.nan_to_num(info["phase"]) % 1.0
    swing = (phi > demo.STANCE + 0.02) & (info["walk_weight"] > 0.999)
    single = (phi > 0.15) & (phi < 0.45) & (info["walk_weight"] > 0.999)
    assert swing.any() and single.any()
    assert np.all(s[swing] == 0.0) and np.allclose(s[single], 1.0)


def test_foot_loads_zero_the_pelvis_residuals(pkg, motion):
    """With the right-foot load and the rest-of-body wrench applied, inverse dynamics of the
    generated motion leaves no pelvis residual; the right foot carries about its share of
    the body weight in single support."""
    from readysim_mj.io.table import Table
    from readysim_mj.so import ExternalLoadSet, id_model, inverse_dynamics, prepare_kinematics

    t, q, info = motion
    f, cop, rf, rm, s, r = demo.foot_loads(pkg, t, q, info)
    bw = demo._body_weight(pkg)
    single = (np.nan_to_num(info["phase"]) % 1.0 > 0.2) & (np.nan_to_num(info["phase"]) % 1.0 < 0.4)
    assert 0.6 < np.median(f[single, 1]) / bw < 1.4
    assert np.all(cop[:, 1] == 0.0)
    cmap = pkg.coordinate_map()
    kin = prepare_kinematics(Table(columns=["time", *cmap.coordinates], data=np.column_stack([t, q])), pkg.meta)
    z = np.zeros((t.shape[0], 2, 3))
    loads = ExternalLoadSet(time=kin.time, names=("foot", "rest"), bodies=("calcn_r", "pelvis"),
                            force_frame=("ground", "ground"), point_frame=("ground", "pelvis"),
                            force=np.stack([f, rf], 1), point=np.stack([cop, z[:, 0]], 1),
                            torque=np.stack([z[:, 0], rm], 1), has_point=(True, True))
    idm = id_model(pkg)
    res = inverse_dynamics(idm, kin, loads)
    assert np.max(np.abs(res.generalized_forces[:, list(idm.root)])) < 1e-6
    # without the rest-of-body wrench the pelvis carries the missing body's weight
    foot_only = ExternalLoadSet(time=kin.time, names=("foot",), bodies=("calcn_r",), force_frame=("ground",),
                                point_frame=("ground",), force=f[:, None], point=cop[:, None],
                                torque=z[:, :1], has_point=(True,))
    assert np.max(np.abs(inverse_dynamics(idm, kin, foot_only).residuals)) > 100.0


def test_markers_artefact_and_noise(pkg):
    clean = demo.generate_activity(pkg, rate=20.0, noise_m=0.0, sta=False)
    sta = demo.generate_activity(pkg, rate=20.0, noise_m=0.0, sta=True)
    names, xyz, _ = demo._marker_positions(pkg, clean.q)
    assert np.allclose(clean.xyz, xyz)  # forward kinematics
    d = np.linalg.norm(sta.xyz - clean.xyz, axis=2)
    j_thigh = list(names).index("RTHI")
    j_pelvis = list(names).index("RASI")
    knee = clean.q[:, clean.coordinates.index("knee_flex_r")]
    assert np.allclose(d[:, j_thigh], demo.STA_THIGH_M * np.abs(np.sin(knee)), atol=1e-12)
    assert np.all(d[:, j_pelvis] == 0.0)


def test_write_activity_round_trip(pkg, tmp_path):
    from readysim_mj.io.trc import read_trc
    from readysim_mj.so import read_loads

    act = demo.generate_activity(pkg, rate=20.0)
    files = demo.write_activity(act, tmp_path)
    tr = read_trc(files["markers"])
    assert tr.markers == list(act.markers)
    assert np.allclose(tr.xyz, act.xyz, atol=1e-9)
    bodies = [pkg.model.body(i).name for i in range(pkg.model.nbody)]
    loads = read_loads(files["loads"], act.time, bodies, threshold_n=None)
    assert loads.names == ("right_foot", "rest_of_body")
    assert np.allclose(loads.force[:, 0], act.foot_force, atol=1e-9)
    assert np.allclose(loads.torque[:, 1], act.rest_torque, atol=1e-9)


def test_demo_config_parses(tmp_path):
    from readysim_mj.pipeline import parse_config

    (tmp_path / "data").mkdir()
    for f in ("static.trc", "activity.trc", "activity_loads.xml", "knee_table.npz"):
        (tmp_path / "data" / f).write_text("x")
    import tomllib

    cfg = parse_config(tomllib.loads(demo.demo_config_text()), tmp_path / "demo.toml")
    assert cfg.ik.knee == "settled" and cfg.ik.knee_table == tmp_path / "data" / "knee_table.npz"
    assert cfg.so.mode == "rigid" and cfg.so.load_threshold_n is None
    assert cfg.scale.enabled and set(cfg.scale.pairs) == set(demo.SCALE_PAIRS)
    assert cfg.output.dir == tmp_path / "run"


@pytest.mark.slow
def test_demo_end_to_end(tmp_path, capsys):
    rc = demo.run_demo(tmp_path / "demo")
    out = capsys.readouterr().out
    assert rc == 0
    s = json.loads((tmp_path / "demo" / "demo_summary.json").read_text())
    assert s["marker_rmse_mm"] < 10.0
    assert s["so_converged_fraction"] == 1.0
    assert max(s["angle_rmse_deg"].values()) < 2.0
    assert all(abs(v - demo.SUBJECT_SCALE) < 0.02 for v in s["scale_factors"].values())
    assert len(s["figures"]) == 5 and len(list((tmp_path / "demo" / "run" / "figures").glob("*.png"))) == 5
    assert s["recording"].endswith(".rrd") and s["recording"] in out and s["report"] in out
