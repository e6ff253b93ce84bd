"""Per-frame work over an executor: serial, a local process pool or a Dask cluster, resumable.

A :class:`FrameTask` names a per-frame function ``fn(state, frame, warm) -> result`` and an
optional worker initialiser ``init(*init_args) -> state`` (both as ``"module:function"``),
loaded once per worker process (once per thread on a multi-threaded Dask worker). ``frame``
is a plain dict of numpy arrays; ``warm`` is the previous frame's result (same kind of dict)
or None for a cold start; the result is a dict of numpy arrays/scalars.

Warm starts and determinism. The frames are cut into chunks of ``chunk`` consecutive frames
(a fixed size, :data:`DEFAULT_CHUNK` unless given, or the chunks' lengths in order, never
derived from the executor or the worker count). A chunk's first frame always starts cold
(``warm=None``); every other frame starts from the result of the frame before it; a frame
whose predecessor failed starts cold.
Chunks are the unit handed to a worker. So, for a frame function that is a pure function of
``(frame, warm)``, the results are identical bit for bit whatever the executor, the number
of workers, and whether the run was interrupted and resumed (a checkpoint holds the exact
arrays, so warm-starting from a reloaded result equals warm-starting from the computed one).

Checkpoints. With ``out_dir`` each computed frame is written by the worker as
``out_dir/frames/frame_NNNNNN.npz`` (numpy arrays only, never pickle; a temporary file then
``os.replace``, so a kill leaves either the whole file or none), stamped with the run's key;
``out_dir/manifest.json`` records the task, the inputs' hash, the frame count, the chunk
size and the executor. ``resume=True`` reloads every valid checkpoint of the same run
(refusing a folder whose manifest describes a different task, inputs or chunking) and
computes only the rest; ``resume=False`` starts over, deleting the old frame checkpoints.
Without ``out_dir`` a temporary folder holds them for the run's length. With a remote Dask
scheduler (``dask://host:port``) this process writes the checkpoints as chunks come back
(the workers need not share its disk), so a chunk cut short by a dead worker is re-run whole.

Processes. The pool starts its workers with 'forkserver' ('spawn' where that is missing), so
they never inherit threads or locks of this process; as with any such pool, the main script
must guard its code with ``if __name__ == "__main__"`` (the ``readysim-mj`` entry point does).
Dask imports only when a Dask executor is asked for.

Failures. A frame whose function raises is retried ``retries`` times in the worker, then
flagged failed with the exception. A worker process that dies (killed, segfault, os._exit)
fails its chunk; the chunk is re-run from its first unfinished frame (finished frames were
checkpointed), up to ``retries`` times. In a process pool one death breaks the whole pool,
so the pool is recreated and the chunks that were in flight are re-run one at a time, which
tells the culprit from its bystanders; a chunk that fails once more has its first
unfinished frame flagged failed with the reason, and its later frames go on (cold start).
Other chunks finish either way.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import math
import multiprocessing
import os
import shutil
import sys
import tempfile
import threading
import time
import zipfile
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor
from concurrent.futures import wait as futures_wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import ReadySimError

__all__ = [
    "DEFAULT_CHUNK",
    "FrameRun",
    "FrameTask",
    "check_executor",
    "crashing_task",
    "current_frame",
    "ik_frame",
    "ik_init",
    "ik_task",
    "load_checkpoint",
    "run_frames",
    "toy_frame",
    "toy_init",
]

DEFAULT_CHUNK = 32
MANIFEST_FORMAT = "readysim-mj-frames"
MANIFEST_VERSION = 1
FRAMES_DIR = "frames"
MANIFEST_FILE = "manifest.json"
SUMMARY_FILE = "summary.json"

FrameInput = Mapping[str, Any]
Result = dict[str, np.ndarray]


@dataclass(frozen=True)
class FrameTask:
    """What runs per frame: ``function(state, frame, warm)`` after ``state = init(*init_args)``.

    function, init: ``"module:function"`` (init None: state is None); init_args must be
    picklable and made of None/bool/int/float/str/Path/numpy arrays/lists/tuples/dicts/
    dataclasses of those (they are part of the run's fingerprint); name: a label.
    """

    function: str
    init: str | None = None
    init_args: tuple = ()
    name: str = ""


@dataclass(frozen=True)
class FrameRun:
    """The outcome of :func:`run_frames`.

    results: per frame, its result dict, or None where the frame failed; failed: frame ->
    reason; computed (n,) bool: computed in this call (False: reloaded from a checkpoint or
    failed); retried_chunks: chunks re-run after a worker died; executor, chunk (frames per
    chunk, or the chunks' lengths), workers: how it ran; wall_s: s; out_dir: the checkpoint
    folder (None when temporary).
    """

    results: tuple[Result | None, ...]
    failed: dict[int, str]
    computed: np.ndarray
    retried_chunks: tuple[int, ...]
    executor: str
    chunk: int | list[int]
    workers: int
    wall_s: float
    out_dir: Path | None = None

    @property
    def n_frames(self) -> int:
        return len(self.results)

    @property
    def ok(self) -> bool:
        return not self.failed

    def stack(self, name: str, fill: float = math.nan) -> np.ndarray:
        """Result ``name`` of every frame stacked along a new first axis; failed frames get
        ``fill`` (the dtype is promoted to float when needed)."""
        good = [r for r in self.results if r is not None]
        if not good:
            raise ReadySimError(f"no frame has a result to stack for {name!r}")
        if name not in good[0]:
            raise ReadySimError(f"frame results have no entry {name!r}; they have {sorted(good[0])}")
        ref = good[0][name]
        dtype = ref.dtype if not self.failed else np.result_type(ref.dtype, np.float64)
        out = np.empty((self.n_frames, *ref.shape), dtype)
        for i, r in enumerate(self.results):
            out[i] = fill if r is None else r[name]
        return out


# ----------------------------------------------------------------------------- fingerprints


def _digest_into(h: Any, obj: Any) -> None:
    """Feed a canonical byte form of ``obj`` to hash ``h`` (lists and tuples alike)."""
    if obj is None:
        h.update(b"N")
    elif isinstance(obj, bool | np.bool_):
        h.update(b"B1" if obj else b"B0")
    elif isinstance(obj, int | np.integer):
        h.update(b"I" + str(int(obj)).encode())
    elif isinstance(obj, float | np.floating):
        h.update(b"F" + float(obj).hex().encode())
    elif isinstance(obj, str):
        h.update(b"S%d:" % len(obj.encode()) + obj.encode())
    elif isinstance(obj, bytes):
        h.update(b"Y%d:" % len(obj) + obj)
    elif isinstance(obj, Path):
        _digest_into(h, str(obj))
    elif isinstance(obj, np.ndarray):
        if obj.dtype.kind == "O":
            raise ReadySimError("cannot fingerprint a numpy array of Python objects; expected numbers or strings")
        a = np.ascontiguousarray(obj)
        h.update(b"A" + a.dtype.str.encode() + repr(a.shape).encode())
        h.update(a.tobytes())
    elif isinstance(obj, Mapping):
        h.update(b"M%d" % len(obj))
        for k in sorted(obj, key=str):
            _digest_into(h, str(k))
            _digest_into(h, obj[k])
    elif isinstance(obj, list | tuple):
        h.update(b"L%d" % len(obj))
        for v in obj:
            _digest_into(h, v)
    elif is_dataclass(obj) and not isinstance(obj, type):
        h.update(b"D" + type(obj).__qualname__.encode())
        # fields added later, at the value that behaves as before they existed, are left out,
        # so checkpoints written before them stay resumable (``__digest_neutral__``)
        neutral = getattr(type(obj), "__digest_neutral__", {})
        for f in fields(obj):
            v = getattr(obj, f.name)
            if f.name in neutral and v == neutral[f.name]:
                continue
            _digest_into(h, f.name)
            _digest_into(h, v)
    else:
        raise ReadySimError(
            f"cannot fingerprint a {type(obj).__name__} in the task arguments; expected None, "
            "numbers, strings, paths, numpy arrays, lists, tuples, dicts or dataclasses of those"
        )


def _digest(*objs: Any) -> str:
    h = hashlib.sha256()
    for o in objs:
        _digest_into(h, o)
    return h.hexdigest()


# ----------------------------------------------------------------------------- worker side

_LOCAL = threading.local()  # per thread: {task key: state}, and the frame being computed


def _resolve(ref: str) -> Callable:
    mod, sep, name = ref.partition(":")
    if not sep or not mod or not name:
        raise ReadySimError(f"task function {ref!r} must be written 'module:function'")
    try:
        fn = getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError) as e:
        raise ReadySimError(f"cannot import task function {ref!r}: {e}") from None
    if not callable(fn):
        raise ReadySimError(f"task function {ref!r} is not callable")
    return fn


def _state(task: FrameTask) -> Any:
    """The worker state of ``task``, made once per process (per thread) and cached."""
    cache = getattr(_LOCAL, "states", None)
    if cache is None:
        cache = _LOCAL.states = {}
    key = (task.function, task.init, _digest(task.init_args))
    if key not in cache:
        cache[key] = None if task.init is None else _resolve(task.init)(*task.init_args)
    return cache[key]


def _init_process(task: FrameTask) -> None:
    """Pool initialiser: build the state now. A failure is left for the first job to raise
    again as an ordinary exception (an initialiser that raises would break the pool)."""
    with contextlib.suppress(Exception):
        _state(task)


def current_frame() -> int | None:
    """The index of the frame being computed in this thread (inside a frame function)."""
    return getattr(_LOCAL, "frame", None)


def _as_result(out: Any) -> Result:
    if not isinstance(out, Mapping):
        raise ReadySimError(f"frame function returned a {type(out).__name__}; expected a dict of arrays")
    res: Result = {}
    for k, v in out.items():
        if not isinstance(k, str) or not k or k.startswith("__"):
            raise ReadySimError(f"frame result key {k!r}: expected a non-empty str not starting with '__'")
        a = np.asarray(v)
        if a.dtype.kind in "OV":
            raise ReadySimError(f"frame result {k!r} is not numeric or text (dtype {a.dtype}); npz needs plain arrays")
        res[k] = a
    return res


def _frame_path(ckdir: Path, i: int) -> Path:
    return ckdir / f"frame_{i:06d}.npz"


def _write_checkpoint(ckdir: Path, i: int, key: str, result: Result) -> None:
    """Write frame ``i`` atomically: a temporary file in the same folder, then os.replace."""
    path = _frame_path(ckdir, i)
    tmp = ckdir / f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp"
    try:
        with tmp.open("wb") as fh:
            np.savez(fh, __key__=np.array(key), __frame__=np.array(i, np.int64), **result)
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise ReadySimError(f"cannot write checkpoint: {e.strerror or e}", path) from None


def load_checkpoint(path: str | Path, key: str | None = None, frame: int | None = None) -> Result | None:
    """The result stored in checkpoint ``path``, or None when it is missing, unreadable,
    truncated, or stamped with another run key or frame index."""
    try:
        with np.load(path, allow_pickle=False) as z:
            names = list(z.files)
            if "__key__" not in names or "__frame__" not in names:
                return None
            if key is not None and str(z["__key__"]) != key:
                return None
            if frame is not None and int(z["__frame__"]) != frame:
                return None
            return {n: z[n] for n in names if not n.startswith("__")}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        return None


def _run_job(spec: dict[str, Any]) -> dict[str, Any]:
    """Compute the pending frames of one chunk in order (see the module docstring)."""
    task: FrameTask = spec["task"]
    fn = _resolve(task.function)
    state = _state(task)
    ckdir = spec["ckdir"]
    results: dict[int, Result] = {}
    failed: dict[int, str] = {}
    prev: tuple[int, Result] | None = None
    for i, frame in zip(spec["indices"], spec["frames"], strict=True):
        if i in spec["warm"]:
            warm = spec["warm"][i]
        elif prev is not None and prev[0] == i - 1:
            warm = prev[1]
        else:
            warm = None
        prev = None
        reason = ""
        for _attempt in range(spec["retries"] + 1):
            _LOCAL.frame = i
            try:
                res = _as_result(fn(state, dict(frame), warm))
            except Exception as e:  # noqa: BLE001 - any failure of user code flags the frame
                reason = f"{type(e).__name__}: {e}"
                continue
            finally:
                _LOCAL.frame = None
            if ckdir is not None and spec["worker_writes"]:
                _write_checkpoint(Path(ckdir), i, spec["key"], res)
            results[i] = res
            prev = (i, res)
            break
        else:
            failed[i] = f"frame function raised {reason} (tried {spec['retries'] + 1} times)"
    return {"results": results, "failed": failed, "pid": os.getpid()}


# ----------------------------------------------------------------------------- executors


def check_executor(executor: str) -> str:
    """``executor`` if it is 'serial', 'process', 'dask' or 'dask://HOST:PORT'."""
    if executor in ("serial", "process", "dask"):
        return executor
    if executor.startswith("dask://"):
        host, sep, port = executor[len("dask://") :].rpartition(":")
        if sep and host and port.isdigit():
            return executor
    raise ReadySimError(
        f"unknown executor {executor!r}; expected 'serial', 'process', 'dask' (a local Dask "
        "cluster) or 'dask://HOST:PORT' (an existing Dask scheduler)"
    )


class _Serial:
    shared_fate = False
    driver_writes = False

    def __init__(self) -> None:
        self.slots = 1

    def submit(self, spec: dict[str, Any]) -> Future:
        f: Future = Future()
        try:
            f.set_result(_run_job(spec))
        except Exception as e:  # noqa: BLE001 - handed back through the future like a pool
            f.set_exception(e)
        return f

    def wait_first(self, futs: list) -> set:
        return set(futs)

    def is_crash(self, e: BaseException) -> bool:
        return False

    def restart(self) -> None:
        pass

    def close(self) -> None:
        pass


def _mp_context():
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")


class _Process:
    """A concurrent.futures process pool whose workers build the task state once each."""

    shared_fate = True  # one dead worker breaks the whole pool
    driver_writes = False

    def __init__(self, task: FrameTask, workers: int) -> None:
        self.task = task
        self.slots = workers
        self.pool = self._new()

    def _new(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=self.slots, mp_context=_mp_context(), initializer=_init_process, initargs=(self.task,)
        )

    def submit(self, spec: dict[str, Any]) -> Future:
        return self.pool.submit(_run_job, spec)

    def wait_first(self, futs: list) -> set:
        return futures_wait(futs, return_when=FIRST_COMPLETED).done

    def is_crash(self, e: BaseException) -> bool:
        return isinstance(e, BrokenProcessPool)

    def restart(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)
        self.pool = self._new()

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Dask:
    """A dask.distributed client: a LocalCluster of worker processes, or a remote scheduler."""

    shared_fate = False  # the scheduler tells which task was on the dead worker

    def __init__(self, workers: int | None, address: str | None) -> None:
        try:
            import dask
            import distributed
        except ImportError:
            raise ReadySimError(
                "the Dask executor needs dask.distributed; install the extra: pip install 'readysim-mj[dask]'"
            ) from None
        self._distributed = distributed
        self.cluster = None
        if address is None:
            import logging

            # a task on a worker that dies fails at once (KilledWorker); run_frames retries it
            with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
                self.cluster = distributed.LocalCluster(
                    n_workers=workers or 2,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    silence_logs=logging.ERROR,
                )
            self.client = distributed.Client(self.cluster)
        else:
            try:
                self.client = distributed.Client(address, timeout=30)
            except OSError as e:
                raise ReadySimError(f"cannot reach the Dask scheduler at {address}: {e}") from None
        self.driver_writes = address is not None
        self.slots = max(1, sum(self.client.nthreads().values()))

    def submit(self, spec: dict[str, Any]):
        return self.client.submit(_run_job, spec, pure=False)

    def wait_first(self, futs: list) -> set:
        return set(self._distributed.wait(futs, return_when="FIRST_COMPLETED").done)

    def is_crash(self, e: BaseException) -> bool:
        return isinstance(e, self._distributed.KilledWorker)

    def restart(self) -> None:
        pass

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


# ----------------------------------------------------------------------------- progress


class _Progress:
    def __init__(self, total: int, enabled: bool) -> None:
        self.total = total
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self.last = -math.inf
        self.tty = enabled and sys.stderr.isatty()

    def update(self, done: int, computed: int, failed: int, final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not final and not self.tty and now - self.last < 2.0:
            return
        self.last = now
        rate = computed / max(now - self.t0, 1e-9)
        msg = f"frames {done}/{self.total} ({100.0 * done / max(self.total, 1):.0f}%), {rate:.1f} frames/s"
        if failed:
            msg += f", {failed} failed"
        end = "\n" if final or not self.tty else ""
        print(("\r" if self.tty else "") + msg, end=end, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- driver


def _normalise_frames(frames: Sequence[FrameInput]) -> list[dict[str, np.ndarray]]:
    out = []
    for i, fr in enumerate(frames):
        if not isinstance(fr, Mapping):
            raise ReadySimError(f"frame {i} is a {type(fr).__name__}; expected a dict of arrays")
        d = {}
        for k, v in fr.items():
            try:
                a = np.asarray(v)
            except (ValueError, TypeError) as e:
                raise ReadySimError(f"frame {i} entry {k!r} is not an array: {e}") from None
            if a.dtype.kind in "OV":
                raise ReadySimError(f"frame {i} entry {k!r} has dtype {a.dtype}; expected numbers or text")
            d[str(k)] = a
        out.append(d)
    return out


def _task_doc(task: FrameTask) -> dict[str, Any]:
    return {"function": task.function, "init": task.init, "name": task.name, "args_hash": _digest(task.init_args)}


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(doc, indent=2), encoding="utf-8")
        os.replace(tmp, path)
    except OSError as e:
        raise ReadySimError(f"cannot write file: {e.strerror or e}", path) from None


def _prepare_dir(out: Path, manifest: dict[str, Any], resume: bool) -> Path:
    """The checkpoint folder of ``out``; checks (resume) or writes the manifest."""
    ckdir = out / FRAMES_DIR
    try:
        ckdir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ReadySimError(f"cannot create the output folder: {e.strerror or e}", ckdir) from None
    mpath = out / MANIFEST_FILE
    if resume and mpath.is_file():
        try:
            old = json.loads(mpath.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise ReadySimError(f"cannot read the run manifest: {e}", mpath) from None
        if not isinstance(old, dict) or old.get("format") != MANIFEST_FORMAT:
            raise ReadySimError(f"not a frame-run manifest; expected format {MANIFEST_FORMAT!r}", mpath)
        diff = [k for k in ("task", "inputs_hash", "n_frames", "chunk") if old.get(k) != manifest[k]]
        if diff:
            raise ReadySimError(
                f"--resume refused: this folder holds a different run ({', '.join(diff)} differ: "
                f"found {[old.get(k) for k in diff]}, expected {[manifest[k] for k in diff]}); "
                "use another output folder or run without resume",
                mpath,
            )
    elif not resume:
        for p in ckdir.glob("frame_*.npz"):
            with contextlib.suppress(OSError):
                p.unlink()
    for p in ckdir.glob(".frame_*.tmp"):  # left by a killed writer
        with contextlib.suppress(OSError):
            p.unlink()
    _write_json(mpath, manifest)
    return ckdir


def _reraise(e: BaseException) -> None:
    if isinstance(e, ReadySimError):
        raise e
    raise ReadySimError(f"a frame worker failed outside the frame function: {type(e).__name__}: {e}") from e


def run_frames(
    task: FrameTask,
    frames: Sequence[FrameInput],
    executor: str = "serial",
    workers: int | None = None,
    out_dir: str | Path | None = None,
    resume: bool = False,
    retries: int = 1,
    chunk: int | Sequence[int] | None = None,
    progress: bool = True,
) -> FrameRun:
    """Run ``task`` on every frame; see the module docstring for chunks, checkpoints, retries.

    chunk: frames per chunk (None: :data:`DEFAULT_CHUNK`), or a sequence of chunk lengths
    (each >= 1, summing to the number of frames): independent chains of different lengths.

    executor: 'serial' (this process), 'process' (a local process pool of ``workers``,
    default the CPU count), 'dask' (a local Dask cluster of ``workers`` processes, default 2)
    or 'dask://HOST:PORT' (an existing scheduler, all its worker threads).
    """
    t0 = time.perf_counter()
    executor = check_executor(str(executor))
    if not isinstance(task, FrameTask):
        raise ReadySimError(f"task must be a FrameTask, got {type(task).__name__}")
    _resolve(task.function)
    if task.init is not None:
        _resolve(task.init)
    lengths = None
    if chunk is not None and not isinstance(chunk, int | np.integer):
        lengths = [int(c) for c in chunk]
        if any(c < 1 for c in lengths):
            raise ReadySimError(f"every chunk length must be >= 1 frame, got {lengths}")
        chunk = lengths
    else:
        chunk = DEFAULT_CHUNK if chunk is None else int(chunk)
        if chunk < 1:
            raise ReadySimError(f"chunk must be >= 1 frame, got {chunk}")
    retries = int(retries)
    if retries < 0:
        raise ReadySimError(f"retries must be >= 0, got {retries}")
    if workers is not None and int(workers) < 1:
        raise ReadySimError(f"workers must be >= 1, got {workers}")
    inputs = _normalise_frames(frames)
    n = len(inputs)
    if lengths is not None and sum(lengths) != n:
        raise ReadySimError(f"the chunk lengths {lengths} add up to {sum(lengths)} frames, expected {n}")
    inputs_hash = _digest(inputs)
    tdoc = _task_doc(task)
    key = _digest(tdoc, inputs_hash, n, chunk)
    manifest = {
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "key": key,
        "task": tdoc,
        "inputs_hash": inputs_hash,
        "n_frames": n,
        "chunk": chunk,
        "executor": executor,
        "workers": workers,
    }
    tmpdir = None
    if out_dir is None:
        tmpdir = tempfile.mkdtemp(prefix="readysim-frames-")
        ckdir = Path(tmpdir)
    else:
        ckdir = _prepare_dir(Path(out_dir), manifest, resume)

    results: list[Result | None] = [None] * n
    failed: dict[int, str] = {}
    computed = np.zeros(n, bool)
    if resume and out_dir is not None:
        for i in range(n):
            results[i] = load_checkpoint(_frame_path(ckdir, i), key, i)
    if lengths is None:
        bounds = [(a, min(a + chunk, n)) for a in range(0, n, chunk)]
    else:
        ends = np.cumsum(lengths).tolist()
        bounds = list(zip([0, *ends[:-1]], ends, strict=True))

    def pending(c: int) -> list[int]:
        a, b = bounds[c]
        return [i for i in range(a, b) if results[i] is None and i not in failed]

    def job(c: int) -> dict[str, Any] | None:
        idx = pending(c)
        if not idx:
            return None
        a = bounds[c][0]
        warm = {i: results[i - 1] for i in idx if i > a and results[i - 1] is not None}
        return {
            "task": task,
            "indices": idx,
            "frames": [inputs[i] for i in idx],
            "warm": warm,
            "key": key,
            "ckdir": str(ckdir),
            "worker_writes": not backend.driver_writes,
            "retries": retries,
        }

    if executor == "serial":
        backend: Any = _Serial()
    elif executor == "process":
        backend = _Process(task, int(workers or os.cpu_count() or 1))
    else:
        backend = _Dask(workers, None if executor == "dask" else "tcp://" + executor[len("dask://") :])
    prog = _Progress(n, progress)
    attempts = [0] * len(bounds)
    retried: list[int] = []
    todo = deque(c for c in range(len(bounds)) if pending(c))
    suspects: deque[int] = deque()
    inflight: dict[Any, int] = {}
    barren = 0  # consecutive worker deaths with no frame computed in between

    def merge(out: dict[str, Any]) -> None:
        for i, r in out["results"].items():
            results[i] = r
            computed[i] = True
            if backend.driver_writes:
                _write_checkpoint(ckdir, i, key, r)
        failed.update(out["failed"])

    try:
        while todo or suspects or inflight:
            # after a pool breakage, the chunks that were in flight run one at a time
            while (suspects or todo) and len(inflight) < (1 if suspects else backend.slots):
                if suspects and inflight:
                    break
                c = (suspects or todo).popleft()
                spec = job(c)
                if spec is not None:
                    inflight[backend.submit(spec)] = c
            if not inflight:
                continue
            crashed: list[tuple[int, str]] = []
            n_before = int(computed.sum())
            for fut in backend.wait_first(list(inflight)):
                c = inflight.pop(fut)
                try:
                    merge(fut.result())
                except Exception as e:
                    if not backend.is_crash(e):
                        _reraise(e)
                    crashed.append((c, f"{type(e).__name__}: {e}"))
            if crashed and backend.shared_fate:
                for fut, c in list(inflight.items()):  # the pool is broken: the rest fail too
                    inflight.pop(fut)
                    try:
                        merge(fut.result())
                    except Exception as e:
                        if not backend.is_crash(e):
                            _reraise(e)
                        crashed.append((c, f"{type(e).__name__}: {e}"))
                backend.restart()
            for c, reason in crashed:
                for i in pending(c):  # what the dead worker finished before dying
                    r = load_checkpoint(_frame_path(ckdir, i), key, i)
                    if r is not None:
                        results[i] = r
                        computed[i] = True
                left = pending(c)
                if not left:
                    continue
                attempts[c] += 1
                if attempts[c] > retries:
                    failed[left[0]] = (
                        f"worker process died {attempts[c]} times while computing this frame ({reason})"
                    )
                    attempts[c] = 0
                    todo.append(c)
                else:
                    retried.append(c)
                    (suspects if backend.shared_fate else todo).append(c)
            if crashed:
                barren = barren + 1 if int(computed.sum()) == n_before else 0
                if barren >= 3 * (retries + 1):
                    raise ReadySimError(
                        f"the workers died {barren} times in a row without computing a frame "
                        f"(last: {crashed[-1][1]}); check that the task's initialiser works in a "
                        "fresh process and that the main script guards its code with "
                        "if __name__ == '__main__'"
                    )
            elif int(computed.sum()) > n_before:
                barren = 0
            prog.update(sum(r is not None for r in results), int(computed.sum()), len(failed))
    finally:
        backend.close()
        if tmpdir is not None:
            shutil.rmtree(tmpdir, ignore_errors=True)
    prog.update(sum(r is not None for r in results), int(computed.sum()), len(failed), final=True)
    for i in failed:
        results[i] = None
    wall = time.perf_counter() - t0
    if out_dir is not None:
        _write_json(
            Path(out_dir) / SUMMARY_FILE,
            {
                "key": key,
                "n_frames": n,
                "done": int(sum(r is not None for r in results)),
                "computed_this_run": int(computed.sum()),
                "failed": {str(i): r for i, r in sorted(failed.items())},
                "retried_chunks": retried,
                "executor": executor,
                "wall_s": wall,
            },
        )
    return FrameRun(
        results=tuple(results),
        failed=dict(sorted(failed.items())),
        computed=computed,
        retried_chunks=tuple(retried),
        executor=executor,
        chunk=chunk,
        workers=int(backend.slots),
        wall_s=wall,
        out_dir=None if out_dir is None else Path(out_dir),
    )


# ----------------------------------------------------------------------------- stock tasks


def toy_init(delay_s: float = 0.0) -> dict[str, float]:
    """State of the toy task: a per-frame delay (s) to make runs long enough to interrupt."""
    return {"delay_s": float(delay_s)}


def toy_frame(state: Mapping[str, float] | None, frame: Mapping[str, np.ndarray], warm: Result | None) -> Result:
    """Toy frame: square = x^2, total = warm total + sum(x^2) (0 from a cold start)."""
    if state and state.get("delay_s", 0.0) > 0:
        time.sleep(state["delay_s"])
    x = np.asarray(frame["x"], float)
    sq = x * x
    prev = float(warm["total"]) if warm is not None else 0.0
    return {"square": sq, "total": np.float64(prev + float(np.sum(sq)))}


@dataclass(frozen=True)
class _Crashing:
    inner: FrameTask
    state: Any
    frames: tuple[int, ...]
    marker: str
    times: int


def crashing_task(task: FrameTask, frames: Sequence[int], marker: str | Path, times: int = 1) -> FrameTask:
    """``task`` whose worker process dies (os._exit(1)) on each frame of ``frames`` the first
    ``times`` times it meets it, counted in marker files ``marker.<frame>`` (they survive the
    dead process). For testing crash recovery with 'process' and Dask executors only."""
    return FrameTask(
        function="readysim_mj.parallel:_crashing_frame",
        init="readysim_mj.parallel:_crashing_init",
        init_args=(task.function, task.init, tuple(task.init_args), tuple(int(f) for f in frames), str(marker), int(times)),
        name=f"crashing({task.name or task.function})",
    )


def _crashing_init(function: str, init: str | None, init_args: Sequence, frames: Sequence[int], marker: str, times: int):
    inner = FrameTask(function=function, init=init, init_args=tuple(init_args))
    return _Crashing(inner, _state(inner), tuple(frames), marker, int(times))


def _crashing_frame(state: _Crashing, frame: Mapping[str, np.ndarray], warm: Result | None) -> Result:
    i = current_frame()
    if i in state.frames:
        path = Path(f"{state.marker}.{i}")
        count = len(path.read_bytes()) if path.is_file() else 0
        if count < state.times:
            with path.open("ab") as fh:
                fh.write(b"x")
                fh.flush()
                os.fsync(fh.fileno())
            os._exit(1)
    return _resolve(state.inner.function)(state.state, frame, warm)


def ik_task(
    package_path: str | Path,
    trial_markers: Sequence[str],
    weights: Mapping[str, float] | None = None,
    coordinate_tasks: Mapping[str, Sequence] | None = None,
    accuracy: float = 1e-5,
    max_iterations: int = 100,
) -> FrameTask:
    """Marker IK as a frame task: frames ``{"xyz": (m, 3) m}`` of the fitted markers (the trial
    columns ``readysim_mj.ik.prepare_problem`` selects, in its order); results q, err, cost,
    conv, iters as ``readysim_mj.ik.solve_frames`` returns them per frame; a cold frame starts
    from the model's default pose."""
    ct = {str(k): [float(v[0]), None if v[1] is None else float(v[1])] for k, v in (coordinate_tasks or {}).items()}
    return FrameTask(
        function="readysim_mj.parallel:ik_frame",
        init="readysim_mj.parallel:ik_init",
        init_args=(
            str(package_path),
            [str(m) for m in trial_markers],
            None if weights is None else {str(k): float(v) for k, v in weights.items()},
            ct,
            float(accuracy),
            int(max_iterations),
        ),
        name="ik",
    )


def ik_init(package_path, trial_markers, weights, coordinate_tasks, accuracy, max_iterations):
    """Worker state of the IK task: the package loaded and its mink frame solver."""
    from readysim_mj.ik.solve import _FrameSolver, prepare_problem
    from readysim_mj.mjcf.package import load_package

    pkg = load_package(package_path)
    ct = {k: (v[0], v[1]) for k, v in (coordinate_tasks or {}).items()}
    problem = prepare_problem(pkg, list(trial_markers), weights, ct, accuracy, max_iterations)
    return _FrameSolver(pkg.model, pkg.meta, problem)


def ik_frame(solver, frame: Mapping[str, np.ndarray], warm: Result | None) -> Result:
    """One IK frame: the mink fit of ``frame['xyz']`` from ``warm['q']`` or the default pose."""
    q0 = solver.cmap.defaults.copy() if warm is None else np.array(warm["q"], float)
    q, it, conv, f = solver.solve(np.asarray(frame["xyz"], float), q0)
    return {
        "q": np.array(q, float),
        "err": solver.marker_errors(q),
        "cost": np.float64(f),
        "conv": np.bool_(conv),
        "iters": np.int64(it),
    }
