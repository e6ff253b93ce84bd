"""Attribution: which candidate effect explains the gap, and how far it shrinks on held-out data.

Residuals r = (pred - meas) / sigma on the training frames, each channel group weighted by
1 / sqrt(C_g n) so every group counts once (as in :func:`readysim_mj.gap.gapmap.overall_gap`).

1. Screening: each effect's Jacobian signature J (forward differences of r in its parameters,
   steps 5 % of the bounds) projected on the residual: the bounded Gauss-Newton step
   dp = -(J^T J)^+ J^T r predicts the change delta = J dp and the fraction of |r|^2 it removes.
2. Fit: bounded Levenberg-Marquardt on the training residual (forward-difference Jacobian,
   steps 2 % of the bounds), from the effect's "off" parameters (one-parameter effects: from the
   best point of a 6-point grid over the bounds, so a switch-like effect is not stuck at off).
   Uncertainty: sandwich covariance (J^T J)^-1 J^T D^2 J (J^T J)^-1 s^2 at the optimum in noise
   units (D: the group weights, s^2 = max(1, mean raw chi^2)); frames are taken as independent.
3. Score on held-out frames: shrink = (G_before - G_after) / G_before, G the overall excess gap;
   per channel likewise. Significance: per held-out frame gains, block means (5 frames), t =
   mean / standard error; an effect is *claimed* when t > 2, shrink > 0.1 and the held-out gap
   falls by more than 0.05 noise variances (a gain noise alone does not give). Ranking:
   shrink - 0.01 k (k parameters).
4. Identifiability: pairs whose predicted changes delta correlate (|corr| > 0.9) are flagged,
   with the measured channel group where their signatures differ most (or, failing that, the
   channel groups one effect moves and the other does not: the measurement that would separate
   them).
5. Forward selection over the claimed effects: add the one whose joint fit gains most on
   held-out data, while that gain is significant.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from readysim_mj.errors import ReadySimError
from readysim_mj.gap.channels import Measurement, pair
from readysim_mj.gap.effects import Effect, candidates
from readysim_mj.gap.gapmap import excess_by_channel, overall_gap
from readysim_mj.gap.pipeline import STAGES, RunInputs, RunOutput, run_pipeline

__all__ = ["Screen", "Fit", "Diagnosis", "Problem", "screen", "fit_effects", "diagnose"]

CLAIM_T = 2.0
CLAIM_SHRINK = 0.1
CLAIM_GAIN = 0.05  # noise variances of held-out overall gap
PENALTY = 0.01


@dataclass(frozen=True, eq=False)
class Screen:
    effect: str
    predicted_gain: float  # fraction of |r|^2 the first-order step removes
    step: np.ndarray
    delta: np.ndarray  # predicted change of the residual vector
    seconds: float


@dataclass(frozen=True, eq=False)
class Fit:
    effects: tuple[str, ...]
    params: np.ndarray
    sd: np.ndarray
    param_names: tuple[str, ...]
    train_cost_before: float
    train_cost_after: float
    heldout_before: float
    heldout_after: float
    shrink: float
    shrink_by_channel: dict[str, float]
    t_stat: float
    claimed: bool
    score: float
    evaluations: int
    seconds: float
    run: Any = None

    def split(self, effects: Sequence[Effect]) -> dict[str, np.ndarray]:
        out, k = {}, 0
        for e in effects:
            out[e.name] = self.params[k:k + len(e.params)]
            k += len(e.params)
        return out


@dataclass(frozen=True, eq=False)
class Diagnosis:
    baseline_gap_all: dict[str, float]
    baseline_gap_test: float
    screens: list[Screen]
    fits: list[Fit]
    ranking: list[Fit]
    selected: Fit | None
    confusable: list[dict[str, Any]]
    baseline: Any
    seconds: float
    notes: list[str] = field(default_factory=list)


@dataclass(eq=False)
class Problem:
    """Baseline inputs, measurement, masks and the cached baseline run."""

    inputs: RunInputs
    measured: Measurement
    train: np.ndarray
    test: np.ndarray
    base: RunOutput | None = None
    evaluations: int = 0
    runner: Callable[..., Any] | None = None

    def run_base(self) -> Any:
        """The baseline run (``runner(inputs, start=None, reuse=None)`` when one is given)."""
        return (run_pipeline(self.inputs) if self.runner is None
                else self.runner(self.inputs, start=None, reuse=None))

    def run(self, effects: Sequence[Effect], params: np.ndarray) -> RunOutput:
        inp, k = self.inputs, 0
        for e in effects:
            inp = e.apply(inp, params[k:k + len(e.params)])
            k += len(e.params)
        self.evaluations += 1
        if self.runner is not None:
            return self.runner(inp, start=tuple(e.stage for e in effects), reuse=self.base)
        start = min((STAGES.index(e.stage) for e in effects), default=len(STAGES) - 1)
        return run_pipeline(inp, start=STAGES[start], reuse=self.base)

    def residual(self, out: RunOutput, mask: np.ndarray, weighted: bool = True) -> np.ndarray:
        parts = []
        for _, (m, p) in pair(self.measured, out.channels).items():
            r = (p.values[mask] - m.values[mask]) / m.noise[None, :]
            r = np.where(np.isfinite(r), r, 0.0)
            if weighted:
                r = r / np.sqrt(r.size)
            parts.append(r.ravel())
        return np.concatenate(parts)

    def frame_scores(self, out: RunOutput, mask: np.ndarray) -> np.ndarray:
        """Per frame of ``mask``: sum over groups of the mean z^2 of the group's channels."""
        tot = np.zeros(int(mask.sum()))
        for _, (m, p) in pair(self.measured, out.channels).items():
            z = (p.values[mask] - m.values[mask]) / m.noise[None, :]
            tot += np.nanmean(z * z, axis=1)
        return tot

    def gap(self, out: RunOutput, mask: np.ndarray) -> tuple[float, dict[str, float]]:
        ex = excess_by_channel(pair(self.measured, out.channels), mask)
        return overall_gap(ex), ex


def _safe_run(prob: Problem, effects: Sequence[Effect], p: np.ndarray) -> RunOutput | None:
    try:
        return prob.run(effects, p)
    except ReadySimError:
        return None


def _jac(prob: Problem, effects: Sequence[Effect], p: np.ndarray, r0: np.ndarray, lo: np.ndarray,
         hi: np.ndarray, frac: float) -> np.ndarray:
    J = np.zeros((r0.size, p.size))
    for j in range(p.size):
        h = frac * (hi[j] - lo[j])
        pj = p.copy()
        pj[j] = p[j] + h if p[j] + h <= hi[j] else p[j] - h
        out = _safe_run(prob, effects, pj)
        if out is None:
            continue
        J[:, j] = (prob.residual(out, prob.train) - r0) / (pj[j] - p[j])
    return J


def _gn_step(J: np.ndarray, r: np.ndarray, p: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             lam: float = 1e-6) -> np.ndarray:
    A = J.T @ J
    d = np.diag(A).copy()
    d[d <= 0] = 1.0
    step = -np.linalg.solve(A + lam * np.diag(d) + 1e-12 * np.eye(len(p)), J.T @ r)
    return np.clip(p + step, lo, hi) - p


def screen(prob: Problem, effects: Sequence[Effect]) -> list[Screen]:
    """First-order screening of each effect at its off parameters."""
    r0 = prob.residual(prob.base, prob.train)
    out = []
    for e in effects:
        t0 = _time.perf_counter()
        if not e.params:  # a switch (a model choice without parameters): its actual change
            o1 = _safe_run(prob, [e], e.off)
            dp = np.zeros(0)
            delta = (prob.residual(o1, prob.train) - r0) if o1 is not None else np.zeros_like(r0)
        else:
            J = _jac(prob, [e], e.off, r0, e.lo, e.hi, 0.05)
            dp = _gn_step(J, r0, e.off, e.lo, e.hi)
            delta = J @ dp
        gain = (r0 @ r0 - (r0 + delta) @ (r0 + delta)) / max(r0 @ r0, 1e-30)
        out.append(Screen(e.name, float(gain), dp, delta, _time.perf_counter() - t0))
    return out


def _block_t(d: np.ndarray, block: int = 5) -> float:
    nb = len(d) // block
    if nb < 2:
        return float(np.mean(d) / (np.std(d) / np.sqrt(len(d)) + 1e-12))
    m = d[:nb * block].reshape(nb, block).mean(axis=1)
    return float(np.mean(m) / (np.std(m, ddof=1) / np.sqrt(nb) + 1e-12))


def fit_effects(prob: Problem, effects: Sequence[Effect], x0: np.ndarray | None = None,
                max_iter: int = 8, ref: RunOutput | None = None) -> Fit:
    """Fit the joint parameters of ``effects`` on the training frames; score on held-out."""
    t0 = _time.perf_counter()
    ev0 = prob.evaluations
    lo = np.concatenate([e.lo for e in effects])
    hi = np.concatenate([e.hi for e in effects])
    off = np.concatenate([e.off for e in effects])
    p = off.copy() if x0 is None else np.clip(np.asarray(x0, float), lo, hi)
    out = prob.run(effects, p) if x0 is not None else prob.base
    r = prob.residual(out, prob.train)
    if x0 is None and p.size == 1:  # one parameter: start from the best of a coarse grid
        for v in np.linspace(lo[0], hi[0], 6):
            o2 = _safe_run(prob, effects, np.array([v]))
            if o2 is not None:
                r2 = prob.residual(o2, prob.train)
                if r2 @ r2 < r @ r:
                    p, r, out = np.array([v]), r2, o2
    cost0 = float(prob.residual(prob.base, prob.train) @ prob.residual(prob.base, prob.train))
    lam = 1e-3
    J = np.zeros((r.size, p.size))
    if p.size == 0:  # a switch: nothing to fit
        out = prob.run(effects, p)
        r = prob.residual(out, prob.train)
        max_iter = 0
    for _ in range(max_iter):
        J = _jac(prob, effects, p, r, lo, hi, 0.02)
        improved = False
        for _ in range(5):
            dp = _gn_step(J, r, p, lo, hi, lam)
            if np.max(np.abs(dp) / (hi - lo)) < 1e-4:
                break
            o2 = _safe_run(prob, effects, p + dp)
            if o2 is None:
                lam *= 10
                continue
            r2 = prob.residual(o2, prob.train)
            if r2 @ r2 < r @ r:
                p, r, out, improved = p + dp, r2, o2, True
                lam = max(lam / 5, 1e-7)
                break
            lam *= 10
        if not improved:
            break
    # uncertainty (sandwich, noise units)
    raw = prob.residual(out, prob.train, weighted=False)
    w = np.divide(r, raw, out=np.zeros_like(r), where=np.abs(raw) > 1e-15)
    A = J.T @ J
    try:
        if p.size == 0:
            raise np.linalg.LinAlgError
        Ai = np.linalg.pinv(A)
        cov = Ai @ (J.T @ (J * (w * w)[:, None])) @ Ai
        cov *= max(1.0, float(np.mean(raw * raw)))
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        sd = np.full(p.size, np.nan)
    ref = ref or prob.base
    g_before, ex_b = prob.gap(ref, prob.test)
    g_after, ex_a = prob.gap(out, prob.test)
    shrink = (g_before - g_after) / g_before if g_before > 0 else 0.0
    by_ch = {c: (ex_b[c] - ex_a[c]) / ex_b[c] for c in ex_b if ex_b[c] > 0.5}
    d = prob.frame_scores(ref, prob.test) - prob.frame_scores(out, prob.test)
    t = _block_t(d)
    k = len(p)
    names = tuple(f"{e.name}.{q.name}" for e in effects for q in e.params)
    claimed = bool(t > CLAIM_T and shrink > CLAIM_SHRINK and g_before - g_after > CLAIM_GAIN)
    return Fit(tuple(e.name for e in effects), p, sd, names, cost0, float(r @ r), g_before, g_after,
               float(shrink), by_ch, t, claimed,
               float(shrink - PENALTY * k), prob.evaluations - ev0, _time.perf_counter() - t0, out)


def _confusable(screens: Sequence[Screen], prob: Problem, effects: dict[str, Effect],
                top: int = 6) -> list[dict[str, Any]]:
    groups = []
    for g, (m, _) in pair(prob.measured, prob.base.channels).items():
        groups.append((g, m.values[prob.train].size))
    bounds = np.cumsum([0] + [n for _, n in groups])
    s = sorted([x for x in screens if x.predicted_gain > 0.01], key=lambda x: -x.predicted_gain)[:top]
    out = []
    for i in range(len(s)):
        for j in range(i + 1, len(s)):
            a, b = s[i].delta, s[j].delta
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if na == 0 or nb == 0:
                continue
            c = float(a @ b / (na * nb))
            if abs(c) < 0.9:
                continue
            best, best_c = None, 1.0
            for k, (g, _) in enumerate(groups):
                aa, bb = a[bounds[k]:bounds[k + 1]], b[bounds[k]:bounds[k + 1]]
                if np.linalg.norm(aa) > 0.1 * na and np.linalg.norm(bb) > 0.1 * nb:
                    cg = abs(float(aa @ bb / (np.linalg.norm(aa) * np.linalg.norm(bb))))
                    if cg < best_c:
                        best, best_c = g, cg
            ea, eb = effects[s[i].effect], effects[s[j].effect]
            ga = {p.split(":")[0] for p in ea.channels}
            gb = {p.split(":")[0] for p in eb.channels}
            other = sorted(ga ^ gb)
            sep = (f"{best} (signature correlation {best_c:.2f} there)" if best and best_c < 0.7 else
                   (f"a measurement of {', '.join(other)}" if other else
                    "a different activity or loading condition"))
            out.append({"a": s[i].effect, "b": s[j].effect, "corr": c, "separated_by": sep})
    return out


_POOL_PROBLEM: Problem | None = None
_POOL_EFFECTS: dict[str, Effect] = {}


def _pool_init(prob: Problem, effects: dict[str, Effect]) -> None:
    global _POOL_PROBLEM, _POOL_EFFECTS
    _POOL_PROBLEM, _POOL_EFFECTS = prob, effects


def _pool_screen(name: str) -> Screen:
    assert _POOL_PROBLEM is not None
    return screen(_POOL_PROBLEM, [_POOL_EFFECTS[name]])[0]


def _pool_fit(name: str) -> tuple[Fit, int]:
    assert _POOL_PROBLEM is not None
    ev = _POOL_PROBLEM.evaluations
    f = fit_effects(_POOL_PROBLEM, [_POOL_EFFECTS[name]])
    return f, _POOL_PROBLEM.evaluations - ev


def _map(prob: Problem, by_name: dict[str, Effect], fn: Callable, names: list[str],
         workers: int) -> list:
    """``fn`` over effect ``names``: serially, or over a process pool of ``workers`` (each
    worker gets the problem once; model, baseline run and effects must pickle)."""
    if workers <= 1 or len(names) < 2:
        _pool_init(prob, by_name)
        return [fn(n) for n in names]
    with ProcessPoolExecutor(max_workers=min(workers, len(names)), initializer=_pool_init,
                             initargs=(prob, by_name)) as ex:
        return list(ex.map(fn, names))


def diagnose(inputs: Any, measured: Measurement, train: np.ndarray, test: np.ndarray,
             effect_names: Sequence[str] | None = None, max_fit: int = 5,
             max_select: int = 3, *, effects: Sequence[Effect] | None = None,
             runner: Callable[..., Any] | None = None, workers: int = 1) -> Diagnosis:
    """Gap, screening, fits, held-out ranking, confusable pairs and forward selection.

    ``effects``: the candidates (default: the registered ones available on ``inputs``, or
    those named); ``runner(inputs, start=, reuse=)``: the run when it is not the gait pipeline
    (a table-level case: anything returning an object with ``channels``); ``workers``: screening
    and single-effect fits over a process pool."""
    t0 = _time.perf_counter()
    train, test = np.asarray(train, bool), np.asarray(test, bool)
    if not train.any() or not test.any() or np.any(train & test):
        raise ReadySimError("diagnose: training and held-out frames must be non-empty and disjoint")
    prob = Problem(inputs, measured, train, test, runner=runner)
    prob.base = prob.run_base()
    g_test, _ = prob.gap(prob.base, test)
    _, ex_all = prob.gap(prob.base, np.ones(measured.n, bool))
    effs = list(effects) if effects is not None else candidates(inputs, effect_names)
    by_name = {e.name: e for e in effs}
    scr = _map(prob, by_name, _pool_screen, [e.name for e in effs], workers)
    order = sorted(scr, key=lambda s: -s.predicted_gain)
    fits = []
    for f, ev in _map(prob, by_name, _pool_fit, [s.effect for s in order[:max_fit]], workers):
        fits.append(f)
        prob.evaluations += ev if workers > 1 else 0
    ranking = sorted(fits, key=lambda f: -f.score)
    claimed = [f for f in ranking if f.claimed]
    selected = claimed[0] if claimed else None
    notes = []
    if selected is not None:
        current = selected
        pool = [f for f in claimed[1:max_select + 1]]
        while pool:
            best = None
            for f in pool:
                effs_c = [by_name[n] for n in (*current.effects, *f.effects)]
                x0 = np.concatenate([current.params, f.params])
                trial = fit_effects(prob, effs_c, x0=x0, max_iter=4)
                dfr = prob.frame_scores(current.run, test) - prob.frame_scores(trial.run, test)
                t = _block_t(dfr)
                extra = (current.heldout_after - trial.heldout_after) / max(g_test, 1e-12)
                ok = t > CLAIM_T and extra > CLAIM_SHRINK and \
                    current.heldout_after - trial.heldout_after > CLAIM_GAIN
                if ok and (best is None or trial.shrink > best[0].shrink):
                    best = (trial, f)
            if best is None:
                break
            current = best[0]
            pool.remove(best[1])
            notes.append(f"forward selection added {best[1].effects[0]}")
        selected = current
    return Diagnosis(baseline_gap_all=ex_all, baseline_gap_test=g_test, screens=scr, fits=fits,
                     ranking=ranking, selected=selected, confusable=_confusable(scr, prob, by_name),
                     baseline=prob.base, seconds=_time.perf_counter() - t0, notes=notes)
