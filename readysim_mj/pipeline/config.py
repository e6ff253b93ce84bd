"""The pipeline's TOML config: read with :mod:`tomllib`, validated key by key.

Layout (every path relative to the config file; lengths m, mass kg, time s)::

    [subject]
    mass_kg = 61.0          # optional: the model's total mass when absent
    height_m = 1.65         # optional, reported
    sex = "female"          # optional: "female" | "male" | "other"
    age_years = 23          # optional

    [model]
    source = "default"      # "default" (built-in), a ModelPackage folder, or an .osim file
    marker_set = "markers.xml"   # .osim only: a MarkerSet XML added to the model
    geometry = ["Geometry"]      # .osim only: extra mesh folders
    visual_meshes = true         # .osim only
    cache = "cache"              # .osim only: convex decompositions / path fits cache

    [scale]                 # optional: no [scale] (or enabled = false) keeps the model as it is
    static = "static1.trc"
    setup = "Setup_Scale.xml"    # or config = "scale.toml", or [scale.pairs]
    model_pose = "default"       # "default" | "static"
    uniform = false
    mass_distribution = "proportional"   # | "hanavan"
    place_markers = true
    time_range = [0.0, 1.0]
    [scale.pairs]
    pelvis = [["R.ASIS", "L.ASIS"]]

    [[trial]]               # one or more dynamic trials
    name = "walk"            # optional: the marker file's stem
    markers = "walk.trc"
    loads = "walk_ext_loads.xml" # optional: OpenSim ExternalLoads (force plates)
    time_range = [0.5, 1.5]      # optional
    measured_contact = "etibia.csv"  # optional: measured TF force (eTibia layout), shown in the recording
    measured_trial = "og3"       # with measured_contact: the trial's name in that file

    [ik]
    knee = "model"               # knee mode: "model" (the model's own coordinates, all fitted)
    knee_table = "knee.npz"      # knee = "settled" only: a SettledTable (readysim_mj.ik.knee_modes)
                                 # of the secondary coordinates over flexion, instead of computing one
    setup = "Setup_IK.xml"       # optional: OpenSim IK setup (weights, coordinate tasks)
    accuracy = 1e-5
    executor = "serial"          # "serial" | "process" | "dask" | "dask://HOST:PORT"
    workers = 1
    [ik.weights]                 # marker -> weight (overrides the model's / the setup's)
    "R.ASIS" = 10.0

    [so]
    mode = "rigid"               # "rigid" | "deformable"
    cost = "activation"          # "activation" | "stress"
    exponent = 2.0
    cutoff_hz = 6.0              # low-pass of the IK coordinates; 0: none
    filter_order = 4
    step = 1                     # keep every step-th frame
    reserves = "reserves.xml"    # optional: OpenSim ForceSet of reserve actuators
    reserve_optimal_force = 1.0  # without reserves: one coordinate reserve of this force each
    load_threshold_n = 20.0      # vertical force below which a plate is off; negative: none
    executor = "serial"
    workers = 1
    min_activation = 0.01        # optional: the activations' floor; left out: in deformable mode
                                 # the floor an .osim source declares (0 otherwise), in rigid 0

    [output]
    dir = "run"                  # the run folder
    record = true                # rerun .rrd per trial
    report = true                # report.md + PNG figures
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from readysim_mj.errors import FormatError, MissingFileError

__all__ = [
    "IKConfig",
    "ModelConfig",
    "OutputConfig",
    "PipelineConfig",
    "SOConfig",
    "ScaleStageConfig",
    "SubjectConfig",
    "TrialConfig",
    "KNEE_MODES",
    "SO_MODES",
    "parse_config",
    "read_config",
]

SO_MODES = ("rigid", "deformable")


def _knee_modes() -> tuple[str, ...]:
    """Knee modes this build knows: "model" (the package's own coordinates) plus those of
    :mod:`readysim_mj.ik.knee_modes` when it is installed."""
    try:
        from readysim_mj.ik.knee_modes import KNEE_MODES as modes
    except ImportError:
        return ("model",)
    return ("model", *[m for m in modes if m != "model"])


KNEE_MODES = _knee_modes()
EXECUTOR_RE = re.compile(r"^(serial|process|dask|dask://[^\s:]+:\d+)$")


@dataclass(frozen=True)
class SubjectConfig:
    """mass_kg (None: the model's total mass), height_m, sex, age_years (None: not given)."""

    mass_kg: float | None = None
    height_m: float | None = None
    sex: str | None = None
    age_years: float | None = None


@dataclass(frozen=True)
class ModelConfig:
    """kind: 'default' | 'package' | 'osim'; path (None for the default); .osim options."""

    kind: str = "default"
    path: Path | None = None
    marker_set: Path | None = None
    geometry: tuple[Path, ...] = ()
    visual_meshes: bool = True
    cache: Path | None = None


@dataclass(frozen=True)
class ScaleStageConfig:
    """Scaling from a static trial: the marker pairs come from ``setup`` (OpenSim Scale XML),
    ``config`` (scale TOML) or ``pairs`` ({segment: ((a, b), ...)})."""

    enabled: bool = False
    static: Path | None = None
    setup: Path | None = None
    config: Path | None = None
    pairs: dict[str, tuple[tuple[str, str], ...]] = field(default_factory=dict)
    model_pose: str = "default"
    uniform: bool = False
    mass_distribution: str = "proportional"
    place_markers: bool | None = None
    time_range: tuple[float, float] | None = None


@dataclass(frozen=True)
class TrialConfig:
    """A dynamic trial: markers (TRC), loads (ExternalLoads XML or None), time_range (s);
    measured_contact: a measured tibiofemoral contact force over the right gait cycle (the
    eTibia CSV layout, :func:`readysim_mj.so.etibia.read_etibia`) with ``measured_trial``, its
    column prefix: drawn beside ours in the recording, never used by the computation."""

    name: str
    markers: Path
    loads: Path | None = None
    time_range: tuple[float, float] | None = None
    measured_contact: Path | None = None
    measured_trial: str | None = None


@dataclass(frozen=True)
class IKConfig:
    """knee mode, marker weights (override), OpenSim IK setup, accuracy, executor, workers;
    knee_table: a saved SettledTable for knee = 'settled' (None: computed from the model)."""

    knee: str = "model"
    weights: dict[str, float] = field(default_factory=dict)
    setup: Path | None = None
    accuracy: float = 1e-5
    max_iterations: int = 100
    executor: str = "serial"
    workers: int = 1
    knee_table: Path | None = None


@dataclass(frozen=True)
class SOConfig:
    """Static optimization options (see the module docstring)."""

    mode: str = "rigid"
    cost: str = "activation"
    exponent: float = 2.0
    cutoff_hz: float = 6.0
    filter_order: int = 4
    step: int = 1
    reserves: Path | None = None
    reserve_optimal_force: float = 1.0
    load_threshold_n: float | None = 20.0
    executor: str = "serial"
    workers: int = 1
    min_activation: float | None = None


@dataclass(frozen=True)
class OutputConfig:
    dir: Path
    record: bool = True
    report: bool = True


@dataclass(frozen=True)
class PipelineConfig:
    """A whole run; ``path`` the config file (None when built in code)."""

    path: Path | None
    subject: SubjectConfig
    model: ModelConfig
    scale: ScaleStageConfig
    trials: tuple[TrialConfig, ...]
    ik: IKConfig
    so: SOConfig
    output: OutputConfig


# ----------------------------------------------------------------------------- helpers


class _Reader:
    """Typed access to one table of the document; every error names the file and the key."""

    def __init__(self, doc: Mapping[str, Any], where: str, path: Path | None, base: Path) -> None:
        self.doc = doc
        self.where = where
        self.path = path
        self.base = base
        self.used: set[str] = set()

    def key(self, k: str) -> str:
        return f"{self.where}.{k}" if self.where else k

    def fail(self, k: str, found: Any, expected: str) -> FormatError:
        return FormatError(f"{self.key(k)} = {found!r}; expected {expected}", self.path,
                           element=self.key(k))

    def get(self, k: str, default: Any = None) -> Any:
        self.used.add(k)
        return self.doc.get(k, default)

    def has(self, k: str) -> bool:
        return k in self.doc

    def number(self, k: str, default: float | None, *, lo: float | None = None,
               lo_open: bool = False, required: bool = False) -> float | None:
        v = self.get(k)
        if v is None:
            if required:
                raise FormatError(f"{self.key(k)} is missing; expected a number", self.path,
                                  element=self.key(k))
            return default
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
            raise self.fail(k, v, "a finite number")
        v = float(v)
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise self.fail(k, v, f"a number {'>' if lo_open else '>='} {lo:g}")
        return v

    def integer(self, k: str, default: int, lo: int = 1) -> int:
        v = self.get(k)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise self.fail(k, v, f"an integer >= {lo}")
        return int(v)

    def boolean(self, k: str, default: bool | None) -> bool | None:
        v = self.get(k)
        if v is None:
            return default
        if not isinstance(v, bool):
            raise self.fail(k, v, "true or false")
        return v

    def string(self, k: str, default: str | None, choices: tuple[str, ...] | None = None,
               required: bool = False) -> str | None:
        v = self.get(k)
        if v is None:
            if required:
                raise FormatError(f"{self.key(k)} is missing; expected "
                                  + (f"one of {', '.join(map(repr, choices))}" if choices else "a string"),
                                  self.path, element=self.key(k))
            return default
        if not isinstance(v, str) or not v.strip():
            raise self.fail(k, v, "a non-empty string")
        if choices is not None and v not in choices:
            raise self.fail(k, v, f"one of {', '.join(map(repr, choices))}")
        return v

    def file(self, k: str, *, required: bool = False, folder: bool = False,
             must_exist: bool = True) -> Path | None:
        v = self.string(k, None, required=required)
        if v is None:
            return None
        p = Path(v).expanduser()
        p = Path(os.path.normpath(p if p.is_absolute() else (self.base / p)))
        if must_exist:
            ok = p.is_dir() if folder else p.exists()
            if not ok:
                raise MissingFileError(
                    f"{self.key(k)} = {v!r} names {p}, which does not exist; expected "
                    f"{'a folder' if folder else 'a file'} (paths are relative to the config file)",
                    self.path, element=self.key(k))
        return p

    def time_range(self, k: str) -> tuple[float, float] | None:
        v = self.get(k)
        if v is None:
            return None
        ok = (isinstance(v, list) and len(v) == 2
              and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v))
        if not ok or not all(math.isfinite(float(x)) for x in v) or float(v[1]) < float(v[0]):
            raise self.fail(k, v, "[start, end] in s with start <= end")
        return (float(v[0]), float(v[1]))

    def table(self, k: str) -> _Reader:
        v = self.get(k, {})
        if not isinstance(v, Mapping):
            raise self.fail(k, v, "a table")
        return _Reader(v, self.key(k), self.path, self.base)

    def done(self, allowed: tuple[str, ...] | None = None) -> None:
        """Refuse keys nobody read (typos), naming the allowed ones."""
        extra = [k for k in self.doc if k not in self.used and (allowed is None or k not in allowed)]
        if extra:
            known = sorted(self.used | set(allowed or ()))
            raise FormatError(
                f"unknown key {self.key(extra[0])!r}; expected one of {', '.join(known)}",
                self.path, element=self.key(extra[0]))


def _subject(r: _Reader) -> SubjectConfig:
    s = SubjectConfig(
        mass_kg=r.number("mass_kg", None, lo=0.0, lo_open=True),
        height_m=r.number("height_m", None, lo=0.0, lo_open=True),
        sex=r.string("sex", None, ("female", "male", "other")),
        age_years=r.number("age_years", None, lo=0.0),
    )
    r.done()
    return s


def _model(r: _Reader) -> ModelConfig:
    src = r.string("source", "default")
    assert src is not None
    if src == "default":
        kind, path = "default", None
    else:
        path = r.file("source")
        assert path is not None
        if path.is_dir():
            kind = "package"
        elif path.suffix.lower() == ".osim":
            kind = "osim"
        else:
            raise r.fail("source", src, "'default', a ModelPackage folder or an .osim file")
    geo = r.get("geometry", [])
    if isinstance(geo, str):
        geo = [geo]
    if not isinstance(geo, list) or not all(isinstance(g, str) for g in geo):
        raise r.fail("geometry", geo, "a folder or a list of folders")
    geometry = []
    for g in geo:
        p = Path(os.path.normpath(Path(g) if Path(g).is_absolute() else r.base / g))
        if not p.is_dir():
            raise MissingFileError(f"model.geometry names {p}, which is not a folder", r.path,
                                   element="model.geometry")
        geometry.append(p)
    m = ModelConfig(kind=kind, path=path, marker_set=r.file("marker_set"), geometry=tuple(geometry),
                    visual_meshes=bool(r.boolean("visual_meshes", True)),
                    cache=r.file("cache", must_exist=False))
    r.done()
    if kind != "osim" and (m.marker_set or m.geometry or m.cache):
        raise FormatError("model.marker_set, model.geometry and model.cache apply to an .osim "
                          f"source only; model.source is {src!r}", r.path, element="model")
    return m


def _pairs(r: _Reader) -> dict[str, tuple[tuple[str, str], ...]]:
    out = {}
    for seg, v in r.doc.items():
        r.used.add(seg)
        ok = isinstance(v, list) and v and all(
            isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) for x in p) for p in v)
        if not ok:
            raise r.fail(seg, v, 'a list of marker pairs [["A", "B"], ...]')
        out[str(seg)] = tuple((p[0], p[1]) for p in v)
    return out


def _scale(r: _Reader, present: bool) -> ScaleStageConfig:
    enabled = bool(r.boolean("enabled", present))
    if not present or not enabled:
        r.done(("static", "setup", "config", "pairs", "model_pose", "uniform", "mass_distribution",
                "place_markers", "time_range"))
        return ScaleStageConfig(enabled=False)
    static = r.file("static", required=True)
    setup, config = r.file("setup"), r.file("config")
    pairs = _pairs(r.table("pairs")) if r.has("pairs") else {}
    given = [k for k, v in (("setup", setup), ("config", config), ("pairs", pairs)) if v]
    if len(given) != 1:
        raise FormatError(
            f"scale needs exactly one source of marker pairs; found {given or 'none'}, expected one "
            "of scale.setup (OpenSim Scale XML), scale.config (scale TOML) or [scale.pairs]",
            r.path, element="scale")
    s = ScaleStageConfig(
        enabled=True, static=static, setup=setup, config=config, pairs=pairs,
        model_pose=r.string("model_pose", "default", ("default", "static")) or "default",
        uniform=bool(r.boolean("uniform", False)),
        mass_distribution=r.string("mass_distribution", "proportional",
                                   ("proportional", "hanavan")) or "proportional",
        place_markers=r.boolean("place_markers", None),
        time_range=r.time_range("time_range"),
    )
    r.done()
    return s


def _trials(doc: Mapping[str, Any], path: Path | None, base: Path) -> tuple[TrialConfig, ...]:
    raw = doc.get("trial")
    if raw is None:
        raise FormatError("no [[trial]]; expected at least one dynamic trial (markers = TRC)",
                          path, element="trial")
    if not isinstance(raw, list) or not all(isinstance(t, Mapping) for t in raw):
        raise FormatError(f"trial = {raw!r}; expected [[trial]] tables", path, element="trial")
    out, names = [], set()
    for i, t in enumerate(raw):
        r = _Reader(t, f"trial[{i}]", path, base)
        markers = r.file("markers", required=True)
        assert markers is not None
        name = r.string("name", None) or markers.stem
        if not re.fullmatch(r"[A-Za-z0-9_.\-]+", name):
            raise r.fail("name", name, "letters, digits, '_', '-' or '.' (it names output files)")
        if name in names:
            raise r.fail("name", name, "a name no other trial has")
        names.add(name)
        measured = r.file("measured_contact")
        mtrial = r.string("measured_trial", None)
        if measured is not None and (mtrial is None or r.file("loads") is None):
            raise r.fail("measured_contact", str(measured), "measured_trial (the trial's name in the "
                         "file, e.g. \"og3\") and loads (its gait cycle comes from the plates)")
        out.append(TrialConfig(name=name, markers=markers, loads=r.file("loads"),
                               time_range=r.time_range("time_range"), measured_contact=measured,
                               measured_trial=mtrial))
        r.done()
    return tuple(out)


def _executor(r: _Reader) -> tuple[str, int]:
    ex = r.string("executor", "serial") or "serial"
    if not EXECUTOR_RE.match(ex):
        raise r.fail("executor", ex, "'serial', 'process', 'dask' or 'dask://HOST:PORT'")
    return ex, r.integer("workers", 1)


def _ik(r: _Reader) -> IKConfig:
    w = r.get("weights", {})
    if not isinstance(w, Mapping):
        raise r.fail("weights", w, "a table marker = weight")
    weights = {}
    for k, v in w.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v >= 0):
            raise FormatError(f"ik.weights.{k} = {v!r}; expected a finite weight >= 0", r.path,
                              element=f"ik.weights.{k}")
        weights[str(k)] = float(v)
    ex, workers = _executor(r)
    c = IKConfig(knee=r.string("knee", "model", KNEE_MODES) or "model", weights=weights,
                 setup=r.file("setup"),
                 accuracy=float(r.number("accuracy", 1e-5, lo=0.0, lo_open=True) or 1e-5),
                 max_iterations=r.integer("max_iterations", 100), executor=ex, workers=workers,
                 knee_table=r.file("knee_table"))
    if c.knee_table is not None and c.knee != "settled":
        raise FormatError(f"ik.knee_table is given but ik.knee = {c.knee!r}; expected ik.knee = 'settled'",
                          r.path, element="ik.knee_table")
    r.done()
    return c


def _so(r: _Reader) -> SOConfig:
    ex, workers = _executor(r)
    thr = r.number("load_threshold_n", 20.0)
    c = SOConfig(
        mode=r.string("mode", "rigid", SO_MODES) or "rigid",
        cost=r.string("cost", "activation", ("activation", "stress")) or "activation",
        exponent=float(r.number("exponent", 2.0, lo=1.0) or 2.0),
        cutoff_hz=float(r.number("cutoff_hz", 6.0, lo=0.0) or 0.0),
        filter_order=r.integer("filter_order", 4, lo=2),
        step=r.integer("step", 1),
        reserves=r.file("reserves"),
        reserve_optimal_force=float(r.number("reserve_optimal_force", 1.0, lo=0.0, lo_open=True) or 1.0),
        load_threshold_n=None if thr is not None and thr < 0 else thr,
        executor=ex, workers=workers,
        min_activation=r.number("min_activation", None, lo=0.0),
    )
    if c.min_activation is not None and c.min_activation >= 1.0:
        raise r.fail("min_activation", c.min_activation, "a number >= 0 and < 1")
    if c.filter_order % 2:
        raise r.fail("filter_order", c.filter_order, "an even integer >= 2")
    r.done()
    return c


def _output(r: _Reader, path: Path | None) -> OutputConfig:
    d = r.file("dir", must_exist=False)
    if d is None:
        stem = path.stem if path is not None else "readysim"
        d = r.base / f"{stem}_run"
    o = OutputConfig(dir=d, record=bool(r.boolean("record", True)),
                     report=bool(r.boolean("report", True)))
    r.done()
    return o


def parse_config(doc: Mapping[str, Any], path: str | Path | None = None,
                 base: str | Path | None = None) -> PipelineConfig:
    """A validated PipelineConfig from a parsed TOML document; relative paths are resolved
    against ``base`` (default: the folder of ``path``, else the working folder)."""
    p = None if path is None else Path(path)
    b = Path(base) if base is not None else (p.parent if p is not None else Path.cwd())
    top = _Reader(doc, "", p, b)
    sections = ("subject", "model", "scale", "trial", "ik", "so", "output")
    for k in doc:
        if k not in sections:
            raise FormatError(f"unknown section {k!r}; expected one of {', '.join(sections)}", p,
                              element=k)
    for k in ("subject", "model", "scale", "ik", "so", "output"):
        if k in doc and not isinstance(doc[k], Mapping):
            raise FormatError(f"{k} = {doc[k]!r}; expected a [{k}] table", p, element=k)
    cfg = PipelineConfig(
        path=p,
        subject=_subject(top.table("subject")),
        model=_model(top.table("model")),
        scale=_scale(top.table("scale"), "scale" in doc),
        trials=_trials(doc, p, b),
        ik=_ik(top.table("ik")),
        so=_so(top.table("so")),
        output=_output(top.table("output"), p),
    )
    return cfg


def read_config(path: str | Path) -> PipelineConfig:
    """Read and validate a pipeline TOML config (errors name the file, the key and what was
    expected; TOML syntax errors their line and column)."""
    p = Path(path)
    if not p.is_file():
        raise MissingFileError("pipeline config not found", p)
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise FormatError(f"not UTF-8 text ({e.reason})", p) from None
    except OSError as e:
        raise MissingFileError(f"cannot read the config: {e.strerror or e}", p) from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = str(e)
        m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
        line = int(m.group(1)) if m else None
        col = int(m.group(2)) if m else None
        msg = re.sub(r"\s*\(at line \d+, column \d+\)", "", msg)
        raise FormatError(f"invalid TOML: {msg}; expected a TOML pipeline config", p, line=line,
                          column=col) from None
    return parse_config(doc, p.resolve())
