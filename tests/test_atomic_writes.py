"""Atomic outputs: a failed write of an SO result or a recording keeps the previous files whole
and leaves no temporary file; `muscles calibrate` reports bad input through the CLI handler."""

from __future__ import annotations

import importlib
from pathlib import Path

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import FormatError, ReadySimError
from readysim_mj.mjcf.package import load_package, write_package
from readysim_mj.so import SOSettings, inverse_dynamics, static_optimization, write_so_result
from readysim_mj.so.problem import Reserve
from readysim_mj.viz import RecordFrames, record, verify_rrd
from tests.test_so import _kin, _pendulum

table_mod = importlib.import_module("readysim_mj.io.table")
record_mod = importlib.import_module("readysim_mj.viz.record")


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


# ------------------------------------------------------------------------- SO results


@pytest.fixture(scope="module")
def so_results():
    pkg = _pendulum(muscles=True)
    t = np.linspace(0, 0.5, 6)
    reserve = (Reserve("theta_reserve", "coordinate", 1.0, coordinate="theta"),)
    out = []
    for slope in (0.2, 0.5):
        kin = _kin(t, 0.1 + slope * t, np.full_like(t, slope), np.zeros_like(t))
        out.append(static_optimization(pkg, kin, inverse_dynamics(pkg, kin), reserve, SOSettings(solver="qp")))
    return out


def test_so_result_written_whole_and_replaced(so_results, tmp_path):
    a, b = so_results
    paths = write_so_result(a, tmp_path)
    first = _files(tmp_path)
    assert set(first) == {p.name for p in paths.values()}  # no temporary file beside them
    paths = write_so_result(b, tmp_path)
    second = _files(tmp_path)
    assert set(second) == set(first)
    assert second[paths["activation"].name] != first[paths["activation"].name]


@pytest.mark.parametrize("fail_on", [1, 2, 3])
def test_failed_so_write_keeps_previous_result(so_results, tmp_path, monkeypatch, fail_on):
    """The n-th table write dies half way: every earlier file is unchanged, none is half new."""
    a, b = so_results
    write_so_result(a, tmp_path)
    before = _files(tmp_path)
    real = table_mod.write_table
    calls = []

    def dies(table, path):
        calls.append(path)
        if len(calls) == fail_on:
            Path(path).write_text("half a tab")
            raise OSError(28, "No space left on device", str(path))
        real(table, path)

    def summary_dies(self, text, *a, **k):
        raise OSError(28, "No space left on device", str(self))

    monkeypatch.setattr(table_mod, "write_table", dies)
    if fail_on > 2:  # only two tables on a rigid-knee result: fail the summary instead
        monkeypatch.setattr(Path, "write_text", summary_dies)
    with pytest.raises(ReadySimError, match="No space left") as ei:
        write_so_result(b, tmp_path)
    monkeypatch.undo()
    assert _files(tmp_path) == before
    assert ei.value.path is not None and not Path(ei.value.path).name.startswith(".")
    assert Path(ei.value.path).parent == tmp_path


def test_so_write_error_names_the_destination(so_results, tmp_path, monkeypatch):
    def bad(table, path):
        Path(path).write_text("x")
        raise FormatError("data has the wrong shape", path)

    monkeypatch.setattr(table_mod, "write_table", bad)
    with pytest.raises(FormatError) as ei:
        write_so_result(so_results[0], tmp_path, prefix="run")
    assert ei.value.path == str(tmp_path / "run_activation.sto")
    assert _files(tmp_path) == {}


# ------------------------------------------------------------------------- recordings


@pytest.fixture(scope="module")
def leg(tmp_path_factory):
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="thigh", pos=[0, 1.0, 0])
    body.add_joint(name="hip", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.03, 0.2, 0], pos=[0, -0.2, 0])
    return load_package(write_package(spec, {"name": "leg"}, tmp_path_factory.mktemp("leg") / "leg"))


def _rec_frames(n: int, amp: float) -> RecordFrames:
    t = np.arange(n) * 0.01
    return RecordFrames(time=t, qpos=amp * np.sin(np.linspace(0, 3, n))[:, None])


def test_recording_replaced_only_when_complete(leg, tmp_path, monkeypatch):
    path = tmp_path / "run.rrd"
    assert record(leg, _rec_frames(8, 0.3), path) == path
    good = path.read_bytes()
    assert verify_rrd(path)[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]

    def dies(*a, **k):
        raise ReadySimError("simulated failure half way through the recording")

    monkeypatch.setattr(record_mod, "_coordinate_series", dies)  # after meshes and bodies are logged
    with pytest.raises(ReadySimError, match="half way"):
        record(leg, _rec_frames(8, 0.9), path)
    monkeypatch.undo()
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]
    # a successful rewrite does replace it
    record(leg, _rec_frames(20, 0.9), path)
    assert path.read_bytes() != good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]


def test_recording_into_an_unwritable_place(leg, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(ReadySimError) as ei:
        record(leg, _rec_frames(4, 0.3), blocker / "run.rrd")
    assert "run.rrd" in str(ei.value)


# ------------------------------------------------------------------------- muscles calibrate CLI


def test_muscles_calibrate_missing_package_reported_by_cli(tmp_path, capsys):
    from readysim_mj.cli import main

    missing = tmp_path / "no_such_package"
    csv = tmp_path / "t.csv"
    csv.write_text("flexion_deg,extension_nm\n30,100\n60,150\n")
    rc = main(["muscles", "calibrate", str(missing), "--target", str(csv), "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc != 0
    assert str(missing) in err and err.startswith("readysim-mj: error:")
    assert "Traceback" not in err


def test_muscles_calibrate_anderson_needs_mass(tmp_path, capsys):
    from readysim_mj.cli import main

    rc = main(["muscles", "calibrate", str(tmp_path), "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc != 0 and "--mass" in err and err.startswith("readysim-mj: error:")


def test_muscles_calibrate_bad_target_names_the_csv(tmp_path, capsys):
    from readysim_mj.cli import main
    from readysim_mj.mjcf.default_model import default_package_path

    csv = tmp_path / "bad.csv"
    csv.write_text("knee,torque\n30,100\n")
    rc = main(["muscles", "calibrate", str(default_package_path()), "--target", str(csv),
               "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc != 0 and str(csv) in err and "flexion_deg" in err
