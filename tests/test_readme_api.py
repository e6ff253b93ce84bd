"""The README's short Python API block, run as written there on the built-in default model with
a session the test generates (static.trc, walk.trc, walk_grf.mot, walk_ext_loads.xml)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from tests.test_pipeline import N_DYNAMIC, make_session

README = Path(__file__).resolve().parents[1] / "README.md"

#: the block proposed for the README (run when the README does not hold it yet)
PROPOSED = '''\
from readysim_mj.api import convert, load, scale, ik, so, record

pkg = load("default")            # or convert("lenhart2015.osim"), or load("path/to/package")
scaled = scale(pkg, "static.trc", mass=19.4,   # kg; the default model is a pelvis and one leg
               pairs={"pelvis": [("RASI", "LASI")], "femur_r": [("RTRO", "RKNE")],
                      "tibia_r": [("RKNE", "RANK")]})
kin = ik(scaled, "walk.trc")                               # joint angles, marker errors
loads = so(scaled, kin, "walk_ext_loads.xml", mode="rigid")  # or mode="deformable"
record(scaled, kin, loads, "run.rrd", trial="walk.trc")    # readysim-mj view run.rrd
print(scaled.factor("femur_r"), kin.rms.mean(), loads.muscle_force.max())
'''


def readme_block() -> str | None:
    """The README's python code block that calls the short API (``scale(`` and ``record(``)."""
    if not README.is_file():
        return None
    for block in re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), re.S):
        if "readysim_mj" in block and "scale(" in block and "record(" in block:
            return block
    return None


def _run_block(code: str, folder: Path, monkeypatch) -> dict:
    make_session(folder)
    monkeypatch.chdir(folder)
    ns: dict = {"__name__": "__readme__"}
    exec(compile(code, "README.md", "exec"), ns)  # noqa: S102 - the README's own example
    return ns


def _check(ns: dict, folder: Path) -> None:
    from readysim_mj.ik import IKResult
    from readysim_mj.scale import ScaleResult

    scaled, kin, loads = ns["scaled"], ns["kin"], ns["loads"]
    assert isinstance(scaled, ScaleResult)
    assert np.all(np.abs(scaled.factor("femur_r") - 1.0) < 0.05)  # the subject is the model
    assert isinstance(kin, IKResult) and kin.n_frames == N_DYNAMIC and 1e3 * kin.rms.mean() < 5.0
    assert loads.muscle_force.shape == (N_DYNAMIC, 20) and loads.muscle_force.max() > 0
    assert np.all(loads.result.converged)
    assert loads.knee.ligament_force.shape[1] == 76
    assert (folder / "run.rrd").stat().st_size > 10_000


def test_proposed_block_runs(tmp_path, monkeypatch, capsys):
    ns = _run_block(PROPOSED, tmp_path, monkeypatch)
    _check(ns, tmp_path)
    assert capsys.readouterr().out.strip()


def test_readme_block_runs_as_written(tmp_path, monkeypatch):
    code = readme_block()
    if code is None:
        pytest.skip("README.md holds no short-API block yet (see PROPOSED in this file)")
    ns = _run_block(code, tmp_path, monkeypatch)
    _check(ns, tmp_path)


def test_api_errors_are_clear(tmp_path):
    from readysim_mj import api
    from readysim_mj.errors import MissingFileError, ReadySimError

    make_session(tmp_path)
    pkg = api.load("default")
    with pytest.raises(ReadySimError, match="mode 'floppy'; expected 'rigid' or 'deformable'"):
        api.so(pkg, tmp_path / "nothing.mot", mode="floppy")
    with pytest.raises(ReadySimError, match="expected 'default', a package folder"):
        api.load(tmp_path / "walk.trc")
    with pytest.raises(MissingFileError):
        api.ik(pkg, tmp_path / "absent.trc")
    with pytest.raises(ReadySimError, match="expected an IKResult"):
        api.so(pkg, 42)
