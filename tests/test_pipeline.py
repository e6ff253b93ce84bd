"""The one-command pipeline: config validation, a full run on the built-in default model with
generated data, resume, the report, and a quick run on the shared data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from readysim_mj.errors import FormatError, MissingFileError
from readysim_mj.pipeline import read_config, run_pipeline
from readysim_mj.pipeline.config import parse_config
from readysim_mj.pipeline.report import figure_names

RATE = 50.0
N_DYNAMIC = 30
DEFAULT_PAIRS = {
    "pelvis": [("RASI", "LASI"), ("RPSI", "LPSI")],
    "femur_r": [("RTRO", "RKNE")],
    "tibia_r": [("RKNE", "RANK")],
    "calcn_r": [("RHEE", "RTOE")],
}

EXT_LOADS = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000">
  <ExternalLoads name="plates">
    <objects>
      <ExternalForce name="right">
        <applied_to_body>calcn_r</applied_to_body>
        <force_expressed_in_body>ground</force_expressed_in_body>
        <point_expressed_in_body>ground</point_expressed_in_body>
        <force_identifier>ground_force_v</force_identifier>
        <point_identifier>ground_force_p</point_identifier>
        <torque_identifier>ground_torque_</torque_identifier>
      </ExternalForce>
    </objects>
    <groups />
    <datafile>{datafile}</datafile>
  </ExternalLoads>
</OpenSimDocument>
"""


def _poses(pkg, traj: dict[str, np.ndarray], n: int) -> np.ndarray:
    cmap = pkg.coordinate_map()
    q = np.tile(cmap.defaults, (n, 1))
    for name, v in traj.items():
        q[:, cmap.index(name)] += v
    return q


def _markers(pkg, q: np.ndarray, rng: np.random.Generator, noise: float) -> tuple[list[str], np.ndarray]:
    import mujoco

    m = pkg.model
    d = mujoco.MjData(m)
    cmap = pkg.coordinate_map()
    markers = pkg.meta["markers"]
    sid = [m.site(mk["site"]).id for mk in markers]
    xyz = np.zeros((q.shape[0], len(markers), 3))
    for i, qi in enumerate(q):
        d.qpos[:] = cmap.qpos(qi)
        mujoco.mj_kinematics(m, d)
        xyz[i] = d.site_xpos[sid]
    return [mk["name"] for mk in markers], xyz + rng.normal(scale=noise, size=xyz.shape)


def make_session(folder: Path, seed: int = 0) -> dict[str, Path]:
    """A motion-lab session of the default model's subject: static.trc, walk.trc (a leg swing
    and a squat, 50 Hz), walk_grf.mot + walk_ext_loads.xml (one plate under the right foot)."""
    from readysim_mj.io.table import Table, write_table
    from readysim_mj.io.trc import MarkerTrial, write_trc
    from readysim_mj.mjcf.default_model import load_default

    folder.mkdir(parents=True, exist_ok=True)
    pkg = load_default()
    rng = np.random.default_rng(seed)
    q = _poses(pkg, {}, 10)
    names, xyz = _markers(pkg, q, rng, 0.0005)
    t = np.arange(10) / RATE
    write_trc(MarkerTrial(time=t, frame=np.arange(1, 11), markers=names, xyz=xyz, rate=RATE), folder / "static.trc")

    t = np.arange(N_DYNAMIC) / RATE
    ph = 0.5 * (1 - np.cos(2 * np.pi * t / t[-1]))
    q = _poses(pkg, {"hip_flex_r": 0.5 * ph, "knee_flex_r": 0.2 + 0.7 * ph, "ankle_flex_r": 0.2 * ph,
                     "pelvis_ty": -0.05 * ph}, N_DYNAMIC)
    names, xyz = _markers(pkg, q, rng, 0.001)
    write_trc(MarkerTrial(time=t, frame=np.arange(1, N_DYNAMIC + 1), markers=names, xyz=xyz, rate=RATE),
              folder / "walk.trc")
    tg = np.arange(0, t[-1] + 1e-9, 1 / 200.0)
    fy = np.where((tg > 0.1) & (tg < 0.45), 400.0 * np.sin(np.pi * (tg - 0.1) / 0.35), 0.0)
    heel = xyz[0, names.index("RHEE")]
    cols = ["time", "ground_force_vx", "ground_force_vy", "ground_force_vz", "ground_force_px",
            "ground_force_py", "ground_force_pz", "ground_torque_x", "ground_torque_y", "ground_torque_z"]
    data = np.zeros((tg.shape[0], len(cols)))
    data[:, 0] = tg
    data[:, 2] = fy
    data[:, 4:7] = heel + np.array([0.05, -0.03, 0.0])
    write_table(Table(columns=cols, data=data, header={"name": "walk_grf"}), folder / "walk_grf.mot")
    (folder / "walk_ext_loads.xml").write_text(EXT_LOADS.format(datafile="walk_grf.mot"), encoding="utf-8")
    return {"static": folder / "static.trc", "walk": folder / "walk.trc",
            "grf": folder / "walk_grf.mot", "loads": folder / "walk_ext_loads.xml"}


def _config_text(scale: bool = True, extra: str = "") -> str:
    pairs = "\n".join(f'{k} = [{", ".join(f"[{a!r}, {b!r}]" for a, b in v)}]' for k, v in DEFAULT_PAIRS.items())
    pairs = pairs.replace("'", '"')
    text = """
[subject]
height_m = 1.70
sex = "female"
age_years = 30

[model]
source = "default"
"""
    if scale:
        text += f"""
[scale]
static = "data/static.trc"
place_markers = false

[scale.pairs]
{pairs}
"""
    text += """
[[trial]]
name = "walk"
markers = "data/walk.trc"
loads = "data/walk_ext_loads.xml"

[ik]
knee = "model"

[so]
cutoff_hz = 6.0

[output]
dir = "run"
""" + extra
    return text


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pipeline")
    make_session(root / "data")
    (root / "run.toml").write_text(_config_text(), encoding="utf-8")
    return root


FIGURES_SEEN: list[dict] = []


@pytest.fixture(scope="module")
def run(session):
    """The full run; every figure's axes are captured as it is closed (labels, legend)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    real_close = plt.close

    def spy(fig=None):
        if fig is not None and hasattr(fig, "axes"):
            FIGURES_SEEN.append({"axes": [
                {"x": ax.get_xlabel(), "y": ax.get_ylabel(), "legend": ax.get_legend() is not None,
                 "empty": not ax.get_xticks().size, "title": ax.get_title()} for ax in fig.axes]})
        real_close(fig)

    mp = pytest.MonkeyPatch()
    mp.setattr(plt, "close", spy)
    try:
        return run_pipeline(session / "run.toml")
    finally:
        mp.undo()


def _quiet(session: Path, name: str, edit: tuple[str, str] | None = None) -> Path:
    """The session's config without report and recording (same stage keys), optionally edited."""
    text = (session / "run.toml").read_text().replace('dir = "run"', 'dir = "run"\nrecord = false\nreport = false')
    if edit:
        text = text.replace(*edit)
    p = session / name
    p.write_text(text, encoding="utf-8")
    return p


# ----------------------------------------------------------------------------- config


def _write(tmp_path: Path, text: str) -> Path:
    make_session(tmp_path / "data") if not (tmp_path / "data").exists() else None
    p = tmp_path / "c.toml"
    p.write_text(text, encoding="utf-8")
    return p


def test_config_reads_and_resolves_paths(tmp_path):
    cfg = read_config(_write(tmp_path, _config_text()))
    assert cfg.model.kind == "default"
    assert cfg.subject.height_m == 1.70 and cfg.subject.mass_kg is None
    assert cfg.scale.enabled and cfg.scale.static == tmp_path / "data" / "static.trc"
    assert cfg.scale.pairs["pelvis"] == (("RASI", "LASI"), ("RPSI", "LPSI"))
    assert cfg.trials[0].name == "walk" and cfg.trials[0].loads == tmp_path / "data" / "walk_ext_loads.xml"
    assert cfg.output.dir == tmp_path / "run"
    assert cfg.so.mode == "rigid" and cfg.so.exponent == 2.0


@pytest.mark.parametrize(
    ("edit", "key", "expected"),
    [
        (('cutoff_hz = 6.0', 'cutoff_hz = "six"'), "so.cutoff_hz", "a finite number"),
        (('knee = "model"', 'knee = "wobbly"'), "ik.knee", "one of"),
        (('sex = "female"', 'sex = 3'), "subject.sex", "a non-empty string"),
        (('[output]', '[outputs]'), "outputs", "unknown section"),
        (('cutoff_hz = 6.0', 'cutoff_hz = 6.0\nexponant = 2'), "so.exponant", "unknown key"),
        (('name = "walk"', 'name = "walk"\ntime_range = [2.0, 1.0]'), "trial[0].time_range", "start <= end"),
        (('cutoff_hz = 6.0', 'cutoff_hz = 6.0\nexecutor = "cluster"'), "so.executor", "'serial'"),
    ],
)
def test_config_errors_name_file_key_and_expectation(tmp_path, edit, key, expected):
    text = _config_text().replace(*edit)
    p = _write(tmp_path, text)
    with pytest.raises(FormatError) as e:
        read_config(p)
    msg = str(e.value)
    assert str(p) in msg and key in msg and expected in msg


def test_config_missing_file_and_toml_syntax(tmp_path):
    p = _write(tmp_path, _config_text().replace("data/walk.trc", "data/nope.trc"))
    with pytest.raises(MissingFileError, match=r"trial\[0\]\.markers.*does not exist"):
        read_config(p)
    p.write_text("[subject]\nmass_kg = = 3\n", encoding="utf-8")
    with pytest.raises(FormatError) as e:
        read_config(p)
    assert e.value.line == 2
    with pytest.raises(MissingFileError):
        read_config(tmp_path / "absent.toml")


def test_config_scale_needs_one_pair_source(tmp_path):
    text = _config_text().replace("[scale.pairs]", "setup = \"data/walk.trc\"\n[scale.pairs]")
    with pytest.raises(FormatError, match="exactly one source of marker pairs"):
        read_config(_write(tmp_path, text))


def test_config_without_trial_refused():
    with pytest.raises(FormatError, match=r"no \[\[trial\]\]"):
        parse_config({"model": {"source": "default"}}, "x.toml")



def test_config_knee_table_only_with_settled_mode(tmp_path):
    (tmp_path / "knee.npz").write_bytes(b"x")
    doc = {"model": {"source": "default"}, "trial": [{"markers": "knee.npz"}],
           "ik": {"knee": "settled", "knee_table": "knee.npz"}}
    cfg = parse_config(doc, tmp_path / "c.toml")
    assert cfg.ik.knee_table == tmp_path / "knee.npz"
    doc["ik"]["knee"] = "model"
    with pytest.raises(FormatError, match="ik.knee_table.*expected ik.knee = 'settled'"):
        parse_config(doc, tmp_path / "c.toml")
    doc["ik"] = {"knee": "settled", "knee_table": "absent.npz"}
    with pytest.raises(MissingFileError, match="ik.knee_table"):
        parse_config(doc, tmp_path / "c.toml")

@pytest.mark.slow
def test_deformable_mode_runs_and_flags_its_frames(tmp_path):
    p = _write(tmp_path, _config_text(extra="").replace('cutoff_hz = 6.0', 'cutoff_hz = 6.0\nmode = "deformable"'))
    res = run_pipeline(p)
    so = res.trials[0].so
    assert so.mode == "deformable" and so.secondary.shape[0] == so.time.shape[0]
    n_bad = int(np.sum(~so.converged))
    assert n_bad == 0 or any("did not converge" in n for n in res.trials[0].notes)
    # the knee loads are taken at the solved secondary pose, not the IK pose
    assert np.all(np.isfinite(res.trials[0].knee.ligament_force))
    # both compartments of the built-in knee carry load on converged frames
    ok = so.converged
    assert ok.any() and np.all(so.tf_medial_n[ok] > 0) and np.all(so.tf_lateral_n[ok] > 0)


# ----------------------------------------------------------------------------- full run


def test_run_produces_every_output(run, session):
    out = session / "run"
    tr = run.trials[0]
    assert run.mass_kg == pytest.approx(19.389, abs=0.01)  # the default model's own mass
    assert run.scale_table and all(0.9 < r["factor"] < 1.1 for r in run.scale_table)
    assert tr.ik.n_frames == N_DYNAMIC and np.all(tr.ik.converged)
    assert 1e3 * np.nanmean(tr.ik.rms) < 5.0  # 1 mm marker noise
    assert tr.so.muscle_force.shape == (N_DYNAMIC, 20)
    assert np.mean(tr.so.converged) == 1.0
    assert np.max(np.abs(tr.so.torque_residual)) < 1e-3
    # external load reaches the SO: the right foot plate is loaded mid-trial
    assert tr.loads.k == 1 and np.max(tr.loads.force[:, 0, 1]) > 300
    assert tr.knee.ligament_force.shape == (N_DYNAMIC, 76)
    assert tr.knee.contact_force.shape[1] == len(tr.knee.contact_names) > 0
    for k in ("ik_mot", "marker_errors", "so_activation", "so_force", "knee_loads", "recording"):
        assert tr.files[k].is_file(), k
    assert (out / "trials" / "walk" / "walk.rrd").stat().st_size > 10_000
    assert run.report == out / "report.md"
    assert [p.name for p in run.figures] == list(figure_names("walk"))
    for p in run.figures:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5_000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["trials"][0]["frames"] == N_DYNAMIC


def test_report_is_readable(run):
    text = run.report.read_text()
    for needle in ("## Summary", "IK RMS (mm)", "peak contact (BW)", "## Scaling", "femur_r",
                   "![joint angles](figures/walk_joint_angles.png)", "right-foot stance", "1.7 m"):
        assert needle in text, needle


def test_figures_have_labelled_axes(run):
    """Every axis of every figure names its quantity and unit, and carries a legend."""
    assert len(FIGURES_SEEN) == 5
    for fig in FIGURES_SEEN:
        for ax in fig["axes"]:
            if ax["empty"]:
                continue  # a panel with a note ("no ... in this model")
            assert "(" in ax["y"] and ")" in ax["y"], ax
            assert ax["x"] in ("time (s)", "marker"), ax
            assert ax["legend"], ax


def test_resume_reuses_every_stage(session, run, capsys):
    again = run_pipeline(_quiet(session, "quiet.toml"), resume=True)
    assert {"scale", "ik/walk", "so/walk", "knee/walk"} <= set(again.reused)
    np.testing.assert_array_equal(again.trials[0].ik.q, run.trials[0].ik.q)
    np.testing.assert_array_equal(again.trials[0].so.activation, run.trials[0].so.activation)
    out = capsys.readouterr().out
    assert "IK RMS (mm)" in out and "walk" in out


def test_resume_after_a_kill_recomputes_only_missing_frames(session, run):
    """Delete the SO stage's result and half of its frame checkpoints (as a killed run leaves
    them): resume recomputes those frames only, and gives the same activations."""
    from readysim_mj.pipeline.run import STATE_FILE

    out = session / "run"
    tdir = out / "trials" / "walk"
    (tdir / "so.npz").unlink()
    st = json.loads((out / STATE_FILE).read_text())
    st["stages"]["so/walk"]["done"] = False
    (out / STATE_FILE).write_text(json.dumps(st))
    frames = sorted((tdir / "so_frames" / "frames").glob("frame_*.npz"))
    assert len(frames) == N_DYNAMIC
    for p in frames[N_DYNAMIC // 2 :]:
        p.unlink()
    again = run_pipeline(_quiet(session, "quiet.toml"), resume=True)
    assert "so/walk" not in again.reused and "ik/walk" in again.reused
    summ = json.loads((tdir / "so_frames" / "summary.json").read_text())
    assert summ["computed_this_run"] == N_DYNAMIC - N_DYNAMIC // 2
    np.testing.assert_allclose(again.trials[0].so.activation, run.trials[0].so.activation, atol=1e-9)


def test_changed_setting_reruns_downstream_only(session, run, tmp_path):
    again = run_pipeline(_quiet(session, "run_4hz.toml", ("cutoff_hz = 6.0", "cutoff_hz = 4.0")), resume=True)
    assert "ik/walk" in again.reused and "so/walk" not in again.reused
    assert again.trials[0].kinematics.cutoff_hz == 4.0


def test_no_scale_uses_model_as_is(tmp_path):
    p = _write(tmp_path, _config_text(scale=False).replace("record = true", "").replace(
        'dir = "run"', 'dir = "run"\nrecord = false\nreport = false'))
    res = run_pipeline(p)
    assert not res.scale_table and res.report is None and res.trials[0].recording is None
    assert any("no scaling" in n for n in res.notes)


def test_zero_markers_get_weight_zero(tmp_path):
    from readysim_mj.io.trc import MarkerTrial
    from readysim_mj.pipeline.run import zero_markers

    xyz = np.ones((4, 3, 3))
    xyz[:, 1] = 0.0
    xyz[:2, 2] = np.nan
    tr = MarkerTrial(time=np.arange(4.0), frame=np.arange(1, 5), markers=["a", "b", "c"], xyz=xyz, rate=1.0)
    assert zero_markers(tr) == ("b",)
    assert zero_markers(tr, (0.0, 1.0)) == ("b", "c")


def test_cli_wiring_if_present(session, run, capsys):
    """`readysim-mj run CONFIG --resume` reuses the finished run."""
    from readysim_mj.cli import build_parser, main

    verbs = build_parser()._subparsers._group_actions[0].choices  # noqa: SLF001
    assert "run" in verbs
    assert main(["run", str(session / "run.toml"), "--resume"]) == 0
    assert "IK RMS (mm)" in capsys.readouterr().out


# ----------------------------------------------------------------------------- shared data


def _quick_config(root: Path, example: str, tmp_path: Path, t_range: tuple[float, float]) -> Path:
    src = (Path(__file__).resolve().parents[1] / "examples" / example).read_text()
    examples = Path(__file__).resolve().parents[1] / "examples"
    text = src.replace("../../shared/data", str(root))
    text = text.replace('cache = "../runs/cache"', f'cache = "{examples.parent / "runs" / "cache"}"')
    text = text.replace("visual_meshes = true", "visual_meshes = false")
    text = text.replace('executor = "process"', 'executor = "serial"')
    text = text.replace('dir = "../runs/lenhart2015_overground17"', f'dir = "{tmp_path / "run"}"')
    text = text.replace('dir = "../runs/DM_og3"', f'dir = "{tmp_path / "run"}"')
    text = text.replace("record = true", "record = false")
    text = text.replace("loads = ", f"time_range = [{t_range[0]}, {t_range[1]}]\nloads = ", 1)
    p = tmp_path / example
    p.write_text(text, encoding="utf-8")
    return p


@pytest.mark.shared_data
@pytest.mark.slow
def test_lenhart_quick_run(shared_data, tmp_path):
    p = _quick_config(shared_data, "lenhart2015_overground17.toml", tmp_path, (1.0, 1.2))
    res = run_pipeline(p)
    tr = res.trials[0]
    assert tr.ik.n_frames == 41
    assert 1e3 * np.nanmean(tr.ik.rms) < 25.0
    assert np.mean(tr.so.converged) > 0.9
    assert res.report is not None and res.report.is_file()
    assert all(0.9 < r["factor"] < 1.1 for r in res.scale_table)
    # the pairs use the elastic foundation; the rigid SO's TF joint reaction is read on the body
    # of knee_flex_r (lenhart2015: tibia_proximal_r, which carries the tibial cartilage)
    assert tr.knee.contact_law == "elastic foundation" and tr.knee.tf_reaction_n is not None
    tf = tr.knee.tf_reaction_n[:, 0] / tr.knee.body_weight_n
    assert np.all(np.isfinite(tf)) and 0.05 < np.max(tf) < 8.0


@pytest.mark.shared_data
def test_example_configs_validate(shared_data):
    examples = Path(__file__).resolve().parents[1] / "examples"
    for name in ("lenhart2015_overground17.toml", "DM_og3.toml"):
        cfg = read_config(examples / name)
        assert cfg.trials and cfg.trials[0].loads is not None and cfg.trials[0].loads.is_file()
        assert cfg.model.kind == "osim" and cfg.model.path.is_file()


def test_knee_mode_variant_runs_through_the_frame_executor(tmp_path):
    """A knee mode of readysim_mj.ik.knee_modes: the IK fits the variant (dependent secondary
    coordinates), the result holds every coordinate of the model."""
    pytest.importorskip("readysim_mj.ik.knee_modes")
    text = _config_text(scale=False).replace('knee = "model"', 'knee = "spline"').replace(
        'dir = "run"', 'dir = "run"\nrecord = false\nreport = false')
    res = run_pipeline(_write(tmp_path, text))
    ik = res.trials[0].ik
    cmap = res.package.coordinate_map()
    assert ik.coordinates == tuple(cmap.coordinates)
    tx = ik.coordinate("knee_tx_r")
    assert np.ptp(tx) > 0  # follows flexion through the spline
    assert (tmp_path / "run" / "trials" / "walk" / "ik_meta_spline.json").is_file()


def test_measured_contact_on_the_gait_cycle_time_axis(tmp_path):
    """A measured TF force (eTibia layout, % of the right gait cycle) mapped onto the trial's
    time axis by the plates' heel strikes, in BW, keyed by our TF pair; bad names are clear."""
    from types import SimpleNamespace

    from readysim_mj.errors import ReadySimError
    from readysim_mj.io.table import Table, write_table
    from readysim_mj.pipeline.config import TrialConfig
    from readysim_mj.pipeline.run import _measured_contact

    tg = np.arange(0, 2.0, 1 / 200.0)
    fy = np.where(((tg > 0.2) & (tg < 0.8)) | ((tg > 1.2) & (tg < 1.8)), 500.0, 0.0)
    cols = ["time", "ground_force_vx", "ground_force_vy", "ground_force_vz", "ground_force_px",
            "ground_force_py", "ground_force_pz", "ground_torque_x", "ground_torque_y", "ground_torque_z"]
    data = np.zeros((tg.shape[0], len(cols)))
    data[:, 0], data[:, 2] = tg, fy
    write_table(Table(columns=cols, data=data, header={"name": "g"}), tmp_path / "g_grf.mot")
    (tmp_path / "loads.xml").write_text(EXT_LOADS.format(datafile="g_grf.mot"), encoding="utf-8")
    pct = np.arange(101.0)
    rows = ["pct,X_walk_F_medial,X_walk_F_lateral,X_walk_F_total"] + [
        f"{p},{60 + p},{40.0},{100 + p}" for p in pct]
    (tmp_path / "et.csv").write_text("\n".join(rows) + "\n")
    tc = TrialConfig(name="walk", markers=tmp_path / "w.trc", loads=tmp_path / "loads.xml",
                     measured_contact=tmp_path / "et.csv", measured_trial="walk")
    knee = SimpleNamespace(contact_names=("pf_contact", "tf_contact"), body_weight_n=200.0)
    got = _measured_contact(tc, knee, np.linspace(0.0, 1.99, 100))
    assert set(got) == {"tf_contact"}
    t, bw = got["tf_contact"]
    assert t[0] == pytest.approx(0.2, abs=0.01) and t[-1] == pytest.approx(1.2, abs=0.01)
    assert bw[50] == pytest.approx(150.0 / 200.0)
    with pytest.raises(ReadySimError, match="measured_trial 'run'"):
        _measured_contact(TrialConfig(name="walk", markers=tc.markers, loads=tc.loads,
                                      measured_contact=tc.measured_contact, measured_trial="run"),
                          knee, np.linspace(0.0, 1.99, 100))


def test_knee_loads_carry_the_rigid_reaction(run, tmp_path):
    """The rigid SO's TF joint reaction rides along the knee loads as their own entry: in the
    CSV, as the summary's peak TF force (never the peak pair contact), keyed for the measured
    force; a reaction of other frames is refused. The built-in knee has no tibial contact mesh
    for the medial/lateral split, which the run's notes say."""
    from types import SimpleNamespace

    from readysim_mj.errors import ModelError
    from readysim_mj.io.table import read_csv_table
    from readysim_mj.pipeline.run import (
        REACTION_NAME,
        _full_q,
        _write_knee_csv,
        knee_loads,
        trial_summary,
    )

    tr = run.trials[0]
    assert tr.knee.tf_reaction_n is None
    assert any(nt.startswith("no tibiofemoral joint reaction") and "contact mesh" in nt for nt in tr.notes)
    pkg, kin = run.package, tr.kinematics
    n = kin.n
    total = np.linspace(100.0, 700.0, n)
    rx = SimpleNamespace(total=total, medial=0.6 * total, lateral=0.4 * total,
                         force=np.column_stack([np.zeros(n), -total, np.zeros(n)]), point=np.ones((n, 3)))
    qpos = pkg.coordinate_map().qpos(_full_q(pkg, kin))
    kn = knee_loads(pkg, kin.time, qpos, show_progress=False, reaction=rx)
    assert kn.contact_names[:-1] == tr.knee.contact_names and kn.contact_names[-1] == REACTION_NAME
    np.testing.assert_allclose(kn.contact_force[:, -1], rx.force)
    np.testing.assert_allclose(kn.contact_cop[:, -1], 1.0)
    f, src = kn.tf_force()
    assert src == REACTION_NAME and np.allclose(f, total)
    _write_knee_csv(kn, tmp_path / "k.csv")
    tab = read_csv_table(tmp_path / "k.csv")
    np.testing.assert_allclose(tab.column(f"{REACTION_NAME}_medial_BW"), 0.6 * total / kn.body_weight_n)
    row = trial_summary(SimpleNamespace(**{**tr.__dict__, "knee": kn}))
    assert row["peak_tf_BW"] == pytest.approx(700.0 / kn.body_weight_n) and row["tf_source"] == REACTION_NAME
    assert row["peak_contact_BW"] == pytest.approx(trial_summary(tr)["peak_contact_BW"])
    with pytest.raises(ModelError, match="knee reaction of 3 frames"):
        knee_loads(pkg, kin.time, qpos, show_progress=False,
                   reaction=SimpleNamespace(**{**rx.__dict__, "force": np.zeros((3, 3))}))


def test_so_floor_from_the_config_or_the_osim_it_runs(tmp_path):
    """so.min_activation when given; else deformable mode on an .osim takes the floor the
    model declares; else 0. A floor of 1 or more is refused with the file and key."""
    import dataclasses

    from readysim_mj.pipeline.run import so_floor

    cfg = read_config(_write(tmp_path, _config_text()))
    assert cfg.so.min_activation is None and so_floor(cfg) == (0.0, "")
    deformable = dataclasses.replace(cfg, so=dataclasses.replace(cfg.so, mode="deformable"))
    assert so_floor(deformable) == (0.0, "")  # the built-in model: no .osim to read
    osim = tmp_path / "m.osim"
    osim.write_text(
        "<?xml version='1.0' encoding='UTF-8' ?><OpenSimDocument Version='40000'><Model name='t'>"
        "<ForceSet name='forceset'><objects><Millard2012EquilibriumMuscle name='m'>"
        "<minimum_activation>0.02</minimum_activation><GeometryPath name='geometrypath'>"
        "<PathPointSet><objects><PathPoint name='a'><socket_parent_frame>/ground"
        "</socket_parent_frame><location>0 0 0</location></PathPoint><PathPoint name='b'>"
        "<socket_parent_frame>/ground</socket_parent_frame><location>0 0.1 0</location>"
        "</PathPoint></objects></PathPointSet></GeometryPath></Millard2012EquilibriumMuscle>"
        "</objects></ForceSet></Model></OpenSimDocument>")
    on_osim = dataclasses.replace(deformable, model=dataclasses.replace(cfg.model, kind="osim", path=osim))
    floor, why = so_floor(on_osim)
    assert floor == pytest.approx(0.02) and "m.osim" in why
    rigid_osim = dataclasses.replace(on_osim, so=cfg.so)
    assert so_floor(rigid_osim) == (0.0, "")  # rigid: OpenSim's SO bound
    given = read_config(_write(tmp_path, _config_text().replace("cutoff_hz = 6.0", "cutoff_hz = 6.0\nmin_activation = 0.05")))
    assert so_floor(given) == (0.05, "so.min_activation")
    p = _write(tmp_path, _config_text().replace("cutoff_hz = 6.0", "cutoff_hz = 6.0\nmin_activation = 1.5"))
    with pytest.raises(FormatError) as e:
        read_config(p)
    assert str(p) in str(e.value) and "so.min_activation" in str(e.value) and "< 1" in str(e.value)
