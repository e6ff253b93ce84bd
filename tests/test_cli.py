"""The command line on small files the tests write: inspect, convert, errors without tracebacks."""

from __future__ import annotations

import numpy as np

from readysim_mj.cli import main
from readysim_mj.io.trc import MarkerTrial, write_trc
from tests.test_mjcf_build import OSIM


def _trial():
    xyz = np.random.default_rng(0).normal(size=(5, 2, 3))
    xyz[1, 1] = np.nan
    return MarkerTrial(time=np.arange(5) / 100.0, frame=np.arange(1, 6), markers=["A", "B"], xyz=xyz,
                       rate=100.0, units_in_file="mm", path=None)


def test_inspect_trc(tmp_path, capsys):
    p = tmp_path / "t.trc"
    write_trc(_trial(), p)
    assert main(["inspect", str(p)]) == 0
    out = capsys.readouterr().out
    assert "5 frames at 100 Hz" in out and "2 markers" in out and "B (20% missing)" in out


def test_inspect_osim_and_convert(tmp_path, capsys):
    p = tmp_path / "toy.osim"
    p.write_text(OSIM)
    assert main(["inspect", str(p)]) == 0
    out = capsys.readouterr().out
    assert "bodies: 2" in out and "markers: 1" in out
    assert main(["convert", str(p), "-o", str(tmp_path / "pkg"), "--no-visual"]) == 0
    out = capsys.readouterr().out
    assert "2 bodies" in out and "approximation" in out
    assert (tmp_path / "pkg" / "model.xml").is_file() and (tmp_path / "pkg" / "readysim.json").is_file()


def test_bad_input_is_one_clear_line(tmp_path, capsys):
    p = tmp_path / "bad.osim"
    p.write_text("<OpenSimDocument><Model name='x'><BodySet><objects><Body name='a'><mass>heavy</mass>")
    assert main(["inspect", str(p)]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "line 1" in err and "Traceback" not in err
    assert main(["convert", str(p), "-o", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()


def test_every_verb_has_working_help(capsys):
    import pytest

    for argv in (["inspect"], ["convert"], ["ik"], ["ik", "accuracy"], ["ik-accuracy"], ["scale"], ["so"],
                 ["knee", "calibrate"], ["knee", "passive"], ["compare", "dissertation"], ["compare", "abaqus"], ["run"], ["muscles", "fit"], ["muscles", "calibrate"], ["muscles", "chapter3"], ["gap", "twin"], ["gap", "diagnose"], ["view"], ["demo"], ["validate"], ["bench"]):
        with pytest.raises(SystemExit) as e:
            main([*argv, "--help"])
        assert e.value.code == 0, argv
        assert "usage:" in capsys.readouterr().out


def test_stages_write_recordings(tmp_path, capsys):
    """--rrd on ik, so, scale and knee passive writes a recording rerun reads back."""
    from readysim_mj.viz.readback import read_recording
    from tests.test_pipeline import make_session

    s = make_session(tmp_path / "data")
    out = tmp_path / "out"
    assert main(["ik", "default", str(s["walk"]), "-o", str(out), "--rrd", str(out / "ik.rrd")]) == 0
    mot = out / "walk_ik.mot"
    assert main(["so", "default", "--ik", str(mot), "--loads", str(s["loads"]), "-o", str(out / "so"),
                 "--rrd", str(out / "so.rrd")]) == 0
    cfg = tmp_path / "scale.toml"
    cfg.write_text('[[measurement]]\nname = "femur"\npairs = [["RTRO", "RKNE"]]\nbodies = ["femur_r"]\n'
                   '[placement]\napply = false\n')
    assert main(["scale", "default", str(s["static"]), "--mass", "19.4", "--config", str(cfg),
                 "-o", str(out / "scaled"), "--rrd", str(out / "scale.rrd")]) == 0
    assert main(["knee", "passive", "default", "-o", str(out / "knee"), "--start", "0", "--stop", "20",
                 "--step", "10", "--rrd", str(out / "knee.rrd")]) == 0
    capsys.readouterr()
    ik_rec = read_recording(out / "ik.rrd")
    assert any("markers" in k for k in ik_rec) and any("femur" in k for k in ik_rec)
    so_rec = read_recording(out / "so.rrd")
    assert any("muscle" in k for k in so_rec)
    knee_rec = read_recording(out / "knee.rrd")
    assert any("ligament" in k for k in knee_rec)
    assert read_recording(out / "scale.rrd")
