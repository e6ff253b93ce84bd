"""The frame executor: chunked warm starts, checkpoints and resume, crash retry, executors alike."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from readysim_mj.errors import ReadySimError
from readysim_mj.parallel import (
    FrameTask,
    check_executor,
    crashing_task,
    current_frame,
    load_checkpoint,
    run_frames,
)

TOY = FrameTask("readysim_mj.parallel:toy_frame", "readysim_mj.parallel:toy_init", (0.0,), "toy")


def _frames(n: int = 20) -> list[dict[str, np.ndarray]]:
    return [{"x": np.array([i, 0.5 * i, 1.0])} for i in range(n)]


def _expected_totals(n: int, chunk: int) -> np.ndarray:
    """Running sum of |x|^2 restarted (cold) at each chunk's first frame."""
    out = np.zeros(n)
    for i in range(n):
        x = np.array([i, 0.5 * i, 1.0])
        out[i] = (0.0 if i % chunk == 0 else out[i - 1]) + float(np.sum(x * x))
    return out


def _same(a, b, frames=None) -> bool:
    idx = range(a.n_frames) if frames is None else frames
    for i in idx:
        ra, rb = a.results[i], b.results[i]
        if (ra is None) != (rb is None):
            return False
        if ra is None:
            continue
        if ra.keys() != rb.keys():
            return False
        for k in ra:
            if ra[k].dtype != rb[k].dtype or ra[k].tobytes() != rb[k].tobytes():
                return False
    return True


def _ckpt(out: Path, i: int) -> Path:
    return out / "frames" / f"frame_{i:06d}.npz"


def test_serial_warm_starts_restart_at_each_chunk():
    run = run_frames(TOY, _frames(20), "serial", chunk=6, progress=False)
    assert run.ok and run.n_frames == 20 and run.computed.all()
    np.testing.assert_array_equal(run.stack("total"), _expected_totals(20, 6))
    np.testing.assert_array_equal(run.stack("square")[3], np.array([9.0, 2.25, 1.0]))
    assert run.results[4]["total"].dtype == np.float64 and run.results[4]["total"].shape == ()


def test_chunk_lengths_give_independent_chains(tmp_path):
    """chunk as a sequence of lengths: each chain's first frame starts cold, the pool gives the
    serial result, a resume with other lengths is refused, bad lengths are refused."""
    frames = _frames(9)
    s = run_frames(TOY, frames, "serial", chunk=[2, 4, 3], progress=False)
    starts = {0, 2, 6}
    want = np.zeros(9)
    for i in range(9):
        want[i] = (0.0 if i in starts else want[i - 1]) + float(np.sum(frames[i]["x"] ** 2))
    np.testing.assert_array_equal(s.stack("total"), want)
    p = run_frames(TOY, frames, "process", workers=2, chunk=(2, 4, 3), out_dir=tmp_path, progress=False)
    assert _same(s, p) and p.chunk == [2, 4, 3]
    assert json.loads((tmp_path / "manifest.json").read_text())["chunk"] == [2, 4, 3]
    with pytest.raises(ReadySimError, match="chunk"):
        run_frames(TOY, frames, "serial", chunk=[3, 3, 3], out_dir=tmp_path, resume=True, progress=False)
    with pytest.raises(ReadySimError, match="add up to 8 frames, expected 9"):
        run_frames(TOY, frames, "serial", chunk=[4, 4], progress=False)
    with pytest.raises(ReadySimError, match=">= 1 frame"):
        run_frames(TOY, frames, "serial", chunk=[9, 0], progress=False)


def test_process_pool_identical_to_serial_whatever_the_workers(tmp_path):
    frames = _frames(23)
    s = run_frames(TOY, frames, "serial", chunk=5, progress=False)
    p2 = run_frames(TOY, frames, "process", workers=2, chunk=5, out_dir=tmp_path / "p2", progress=False)
    p1 = run_frames(TOY, frames, "process", workers=1, chunk=5, progress=False)
    assert p2.ok and p1.ok
    assert _same(s, p2) and _same(s, p1)
    assert p2.workers == 2 and p2.executor == "process"
    manifest = json.loads((tmp_path / "p2" / "manifest.json").read_text())
    assert manifest["n_frames"] == 23 and manifest["chunk"] == 5 and manifest["executor"] == "process"
    assert len(list((tmp_path / "p2" / "frames").glob("frame_*.npz"))) == 23
    assert not list((tmp_path / "p2" / "frames").glob(".*tmp"))


def test_resume_recomputes_only_missing_frames_mid_chunk(tmp_path):
    frames = _frames(20)
    full = run_frames(TOY, frames, "serial", chunk=8, out_dir=tmp_path, progress=False)
    for i in (5, 6, 13, 19):  # 5, 6: warm from frame 4's checkpoint; 13 from 12's
        _ckpt(tmp_path, i).unlink()
    again = run_frames(TOY, frames, "serial", chunk=8, out_dir=tmp_path, resume=True, progress=False)
    assert sorted(np.flatnonzero(again.computed)) == [5, 6, 13, 19]
    assert _same(full, again)
    np.testing.assert_array_equal(again.stack("total"), _expected_totals(20, 8))


def test_corrupt_or_foreign_checkpoint_is_recomputed(tmp_path):
    frames = _frames(12)
    full = run_frames(TOY, frames, "serial", chunk=4, out_dir=tmp_path / "a", progress=False)
    _ckpt(tmp_path / "a", 2).write_bytes(b"PK\x03\x04 not really a zip")
    raw = _ckpt(tmp_path / "a", 9).read_bytes()
    _ckpt(tmp_path / "a", 9).write_bytes(raw[: len(raw) // 2])  # truncated
    # a checkpoint of another run (other inputs) put in place of frame 7
    run_frames(TOY, _frames(13), "serial", chunk=4, out_dir=tmp_path / "b", progress=False)
    _ckpt(tmp_path / "a", 7).write_bytes(_ckpt(tmp_path / "b", 7).read_bytes())
    assert load_checkpoint(_ckpt(tmp_path / "a", 2)) is None
    assert load_checkpoint(_ckpt(tmp_path / "a", 9)) is None
    again = run_frames(TOY, frames, "serial", chunk=4, out_dir=tmp_path / "a", resume=True, progress=False)
    assert sorted(np.flatnonzero(again.computed)) == [2, 7, 9]
    assert _same(full, again)


def test_resume_refuses_a_different_run_and_restart_clears(tmp_path):
    run_frames(TOY, _frames(10), "serial", chunk=4, out_dir=tmp_path, progress=False)
    with pytest.raises(ReadySimError, match="different run.*inputs_hash"):
        run_frames(TOY, _frames(11)[1:], "serial", chunk=4, out_dir=tmp_path, resume=True, progress=False)
    with pytest.raises(ReadySimError, match="chunk"):
        run_frames(TOY, _frames(10), "serial", chunk=5, out_dir=tmp_path, resume=True, progress=False)
    fresh = run_frames(TOY, _frames(10), "serial", chunk=4, out_dir=tmp_path, resume=False, progress=False)
    assert fresh.computed.all()
    done = run_frames(TOY, _frames(10), "serial", chunk=4, out_dir=tmp_path, resume=True, progress=False)
    assert not done.computed.any() and _same(fresh, done)


def test_worker_death_is_retried_once(tmp_path):
    frames = _frames(16)
    ref = run_frames(TOY, frames, "serial", chunk=4, progress=False)
    task = crashing_task(TOY, [6], tmp_path / "marker", times=1)
    run = run_frames(task, frames, "process", workers=2, chunk=4, out_dir=tmp_path / "out", progress=False)
    assert (tmp_path / "marker.6").read_bytes() == b"x"  # it did die once
    assert run.ok and 1 in run.retried_chunks
    assert _same(ref, run)


def test_worker_dying_every_time_flags_its_frame_and_the_rest_finish(tmp_path):
    frames = _frames(16)
    ref = run_frames(TOY, frames, "serial", chunk=4, progress=False)
    task = crashing_task(TOY, [6], tmp_path / "marker", times=99)
    run = run_frames(task, frames, "process", workers=2, chunk=4, progress=False)
    assert list(run.failed) == [6] and "died 2 times" in run.failed[6]
    assert len((tmp_path / "marker.6").read_bytes()) == 2  # first try, one retry
    assert run.results[6] is None
    assert _same(ref, run, [i for i in range(16) if i != 7 and i != 6])
    # frame 7 follows a failed frame: it starts cold
    assert float(run.results[7]["total"]) == pytest.approx(49 + 12.25 + 1)
    totals = run.stack("total")
    assert np.isnan(totals[6]) and totals.dtype == np.float64


def _raising_frame(state, frame, warm):
    if current_frame() == 3:
        raise ValueError("bad frame")
    from readysim_mj.parallel import toy_frame

    return toy_frame(state, frame, warm)


def test_frame_function_exception_flags_the_frame(tmp_path):
    task = FrameTask(f"{__name__}:_raising_frame", "readysim_mj.parallel:toy_init", (0.0,))
    run = run_frames(task, _frames(8), "serial", chunk=8, out_dir=tmp_path, progress=False)
    assert list(run.failed) == [3]
    assert "ValueError: bad frame" in run.failed[3] and "tried 2 times" in run.failed[3]
    assert float(run.results[4]["total"]) == pytest.approx(16 + 4 + 1)  # cold after the failure
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["failed"].keys() == {"3"} and summary["done"] == 7
    assert not _ckpt(tmp_path, 3).exists()


def test_bad_arguments_raise_readysim_errors():
    for bad in ("threads", "dask://nohost", "dask://h:port"):
        with pytest.raises(ReadySimError, match="executor"):
            check_executor(bad)
    assert check_executor("dask://10.0.0.1:8786") == "dask://10.0.0.1:8786"
    with pytest.raises(ReadySimError, match="chunk"):
        run_frames(TOY, _frames(3), chunk=0, progress=False)
    with pytest.raises(ReadySimError, match="module:function"):
        run_frames(FrameTask("no_colon"), _frames(3), progress=False)
    with pytest.raises(ReadySimError, match="cannot import"):
        run_frames(FrameTask("readysim_mj.parallel:nope"), _frames(3), progress=False)
    with pytest.raises(ReadySimError, match="frame 1 entry 'x'"):
        run_frames(TOY, [{"x": 1.0}, {"x": object()}], progress=False)
    with pytest.raises(ReadySimError, match="fingerprint"):
        run_frames(FrameTask(TOY.function, TOY.init, (object(),)), _frames(2), progress=False)


def test_failing_initialiser_is_reported_not_retried_forever():
    task = FrameTask(TOY.function, "readysim_mj.parallel:load_checkpoint", ())  # init raises TypeError
    with pytest.raises(ReadySimError, match="TypeError"):
        run_frames(task, _frames(4), "process", workers=1, chunk=2, progress=False)


@pytest.mark.slow
def test_dask_local_cluster_identical_and_crash_retried(tmp_path):
    pytest.importorskip("distributed")
    frames = _frames(18)
    ref = run_frames(TOY, frames, "serial", chunk=4, progress=False)
    task = crashing_task(TOY, [9], tmp_path / "marker", times=1)
    run = run_frames(task, frames, "dask", workers=2, chunk=4, out_dir=tmp_path / "out", progress=False)
    assert (tmp_path / "marker.9").is_file()
    assert run.ok and run.retried_chunks == (2,)
    assert _same(ref, run)


@pytest.mark.slow
def test_ik_frame_task_matches_the_ik_solver(shared_data, tmp_path):
    from readysim_mj.checks.parallel_checks import _ik_problem
    from readysim_mj.checks.registry import CheckContext
    from readysim_mj.parallel import ik_init

    task, frames = _ik_problem(CheckContext(shared_data), tmp_path)
    frames = frames[:12]
    run = run_frames(task, frames, "serial", chunk=6, progress=False)
    solver = ik_init(*task.init_args)
    xyz = np.stack([f["xyz"] for f in frames])
    for a in (0, 6):  # each chunk cold from the default pose, as _FrameSolver.run does
        out = solver.run(xyz[a : a + 6])
        np.testing.assert_array_equal(run.stack("q")[a : a + 6], out["q"])
        np.testing.assert_array_equal(run.stack("iters")[a : a + 6], out["iters"])
    assert run.stack("conv").all()
