"""Episode success: counting, pooling, Wilson intervals and paired tests (the one aggregation path)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

from lightning_vrob.conditions import SHIFT_AXES

POOLED: str = "all"
"""The key of the pooled-over-suites entry in :func:`success_rates` and :func:`success_stats`."""


# ---------------------------------------------------------------------------------------------- episodes
def _get(result: Any, name: str, default: Any = None) -> Any:
    if isinstance(result, Mapping):
        if name in result:
            return result[name]
        spec = result.get("spec")
    else:
        if hasattr(result, name):
            return getattr(result, name)
        spec = getattr(result, "spec", None)
    if spec is not None:
        return _get(spec, name, default)
    return default


def episode_crashed(result: Any) -> bool:
    """Whether an episode result records a crash (a non-empty ``error`` field, or ``crashed`` true)."""
    return bool(_get(result, "error")) or bool(_get(result, "crashed", False))


def episode_success(result: Any) -> bool:
    """Success of one episode result (a mapping or an object, e.g. ``EpisodeResult``); a crash is a failure."""
    if episode_crashed(result):
        return False
    return bool(_get(result, "success", False))


def episode_record(result: Any) -> dict[str, Any]:
    """A plain dict of an episode result (mapping, dataclass, object with ``to_dict`` or ``__dict__``)."""
    if isinstance(result, Mapping):
        return dict(result)
    if dataclasses.is_dataclass(result) and not isinstance(result, type):
        return dataclasses.asdict(result)
    if hasattr(result, "to_dict"):
        return dict(result.to_dict())
    return dict(vars(result))


def success_counts(results: Iterable[Any]) -> dict[tuple[str, str], tuple[int, int, int]]:
    """Count episodes per ``(condition, suite)``: ``(successes, episodes, crashed)``.

    Results are ``EpisodeResult`` objects or their dict/JSONL form; ``condition`` and ``suite`` are read
    from the result or its ``spec``. A crashed episode (one with an ``error``) is never a success;
    ``episodes - crashed`` is the number of *completed* episodes (see :class:`SuccessStat`).

    Raises:
        ValueError: a result has no ``suite`` or ``condition``.
    """
    counts: dict[tuple[str, str], list[int]] = {}
    for i, r in enumerate(results):
        suite, cond = _get(r, "suite"), _get(r, "condition", "clean")
        if suite is None or cond is None:
            raise ValueError(f"results[{i}]: expected fields 'suite' and 'condition', got {episode_record(r)!r}")
        c = counts.setdefault((str(cond), str(suite)), [0, 0, 0])
        c[0] += int(episode_success(r))
        c[1] += 1
        c[2] += int(episode_crashed(r))
    return {k: (v[0], v[1], v[2]) for k, v in counts.items()}


def _counts_of(results_or_counts: Any) -> dict[tuple[str, str], tuple[int, int, int]]:
    if isinstance(results_or_counts, Mapping):
        return {k: tuple(int(x) for x in v) for k, v in results_or_counts.items()}  # type: ignore[misc]
    return success_counts(results_or_counts)


@dataclasses.dataclass(frozen=True)
class SuccessStat:
    """Episode counts of one ``(condition, suite)`` cell, or of a pool of cells (``a + b`` pools).

    Attributes:
        successes: completed episodes that succeeded.
        completed: episodes that ran to an outcome (success, or failure at the step limit).
        crashed: episodes recorded with an ``error`` (policy error, worker death, timeout): no outcome, so
            they are left out of :attr:`rate` and reported beside it.
    """

    successes: int = 0
    completed: int = 0
    crashed: int = 0

    @classmethod
    def from_counts(cls, successes: int, episodes: int, crashed: int) -> SuccessStat:
        """From a :func:`success_counts` cell ``(successes, episodes, crashed)``."""
        return cls(int(successes), int(episodes) - int(crashed), int(crashed))

    def __add__(self, other: SuccessStat) -> SuccessStat:
        return SuccessStat(
            self.successes + other.successes, self.completed + other.completed, self.crashed + other.crashed
        )

    @property
    def episodes(self) -> int:
        """Every recorded episode, crashed ones included."""
        return self.completed + self.crashed

    @property
    def rate(self) -> float:
        """``successes / completed``; nan when no episode completed (nothing was measured)."""
        return self.successes / self.completed if self.completed else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        """95 % Wilson interval of :attr:`rate` (:func:`wilson_interval`); ``(nan, nan)`` with no completed one."""
        return wilson_interval(self.successes, self.completed)

    @property
    def lo(self) -> float:
        return self.interval[0]

    @property
    def hi(self) -> float:
        return self.interval[1]


def success_stats(results_or_counts: Any) -> dict[str, dict[str, SuccessStat]]:
    """:class:`SuccessStat` per condition: pooled over suites (key :data:`POOLED`, first), then per suite.

    This is the one aggregation path: the closed-loop callback, the runner's ``summarize`` and the report
    read their rates, counts and intervals from here. Pooled means every episode of the condition counts
    once (suites with more episodes weigh more, the paper's convention), not an average of suite rates.

    Args:
        results_or_counts: episode results (see :func:`success_counts`) or the counts it returns.

    Example:
        >>> rs = [{"suite": "a", "condition": "clean", "success": s} for s in (1, 1, 0)]
        >>> rs += [{"suite": "b", "condition": "clean", "success": 0, "error": "boom"}]
        >>> st = success_stats(rs)["clean"]
        >>> st["all"].rate, st["all"].completed, st["all"].crashed, st["b"].rate
        (0.6666666666666666, 3, 1, nan)
    """
    cells: dict[str, dict[str, SuccessStat]] = {}
    for (cond, suite), c in _counts_of(results_or_counts).items():
        cells.setdefault(cond, {})[suite] = SuccessStat.from_counts(*c)
    out: dict[str, dict[str, SuccessStat]] = {}
    for cond, by_suite in cells.items():
        pooled = sum(by_suite.values(), SuccessStat())
        out[cond] = {POOLED: pooled, **dict(sorted(by_suite.items()))}
    return out


def pooled_stat(results_or_counts: Any, conditions: Iterable[str] | None = SHIFT_AXES) -> SuccessStat:
    """:class:`SuccessStat` pooled over every rollout of ``conditions`` (paper: LIBERO-Plus "Total").

    Args:
        results_or_counts: episode results or :func:`success_counts` output.
        conditions: conditions to pool (default: the seven shift axes); None pools every condition.
    """
    keep = None if conditions is None else set(conditions)
    total = SuccessStat()
    for (cond, _), c in _counts_of(results_or_counts).items():
        if keep is None or cond in keep:
            total = total + SuccessStat.from_counts(*c)
    return total


def success_rates(results_or_counts: Any, *, completed_only: bool = False) -> dict[str, dict[str, float]]:
    """Success rate per condition, pooled over suites (key ``"all"``) and per suite.

    Pooled means successes / episodes over every episode of the condition, so suites with more episodes
    weigh more (the paper's convention), not an average of per-suite rates.

    Args:
        results_or_counts: episode results (see :func:`success_counts`) or the counts it returns.
        completed_only: leave crashed episodes out (the rate the callback logs, :attr:`SuccessStat.rate`);
            False counts them as failures.

    Example:
        >>> rs = [{"suite": "a", "condition": "clean", "success": s} for s in (1, 1, 0)]
        >>> rs += [{"suite": "b", "condition": "clean", "success": 0, "error": "boom"}]
        >>> success_rates(rs)
        {'clean': {'all': 0.5, 'a': 0.6666666666666666, 'b': 0.0}}
    """
    out: dict[str, dict[str, float]] = {}
    for cond, by_suite in success_stats(results_or_counts).items():
        out[cond] = {k: st.rate if completed_only else _rate_all(st) for k, st in by_suite.items()}
    return out


def _rate_all(st: SuccessStat) -> float:
    return st.successes / st.episodes if st.episodes else float("nan")


def pooled_total(
    results_or_counts: Any, conditions: Iterable[str] | None = SHIFT_AXES, *, completed_only: bool = False
) -> float:
    """Success rate pooled over every rollout of ``conditions`` (paper: LIBERO-Plus "Total").

    Args:
        results_or_counts: episode results or :func:`success_counts` output.
        conditions: conditions to pool (default: the seven shift axes); None pools every condition.
        completed_only: leave crashed episodes out (see :func:`success_rates`).

    Returns:
        successes / episodes over the selected rollouts, ``nan`` when there are none.

    Example:
        >>> counts = {("camera", "a"): (1, 10, 0), ("noise", "a"): (9, 10, 0), ("clean", "a"): (5, 5, 0)}
        >>> pooled_total(counts)
        0.5
    """
    st = pooled_stat(results_or_counts, conditions)
    return st.rate if completed_only else _rate_all(st)


def paired_blackout_successes(results: Iterable[Any]) -> tuple[list[bool], list[bool], list[bool]]:
    """Per-episode successes under ``clean``, ``blackout_third`` and ``blackout_wrist``, paired by episode.

    Episodes are matched by ``(suite, task_id, init_state, seed)``; only episodes completed under all three
    conditions are kept (in sorted episode order), ready for :func:`collapse_index_interval`.
    """
    by_cond: dict[str, dict[tuple[Any, ...], bool]] = {"clean": {}, "blackout_third": {}, "blackout_wrist": {}}
    for r in results:
        cond = _get(r, "condition", "clean")
        if cond in by_cond and not episode_crashed(r):
            key = tuple(str(_get(r, k)) for k in ("suite", "task_id", "init_state", "seed"))
            by_cond[cond][key] = episode_success(r)
    keys = sorted(set(by_cond["clean"]) & set(by_cond["blackout_third"]) & set(by_cond["blackout_wrist"]))
    c, t, w = ([by_cond[n][k] for k in keys] for n in ("clean", "blackout_third", "blackout_wrist"))
    return c, t, w


# ---------------------------------------------------------------------------------------------- torchmetrics
class SuccessRate(Metric):
    """Episode success rate with sum states, so it reduces exactly across DDP ranks.

    ``update(success, crashed=None)`` takes per-episode booleans (crashed episodes count as failures);
    ``compute()`` returns successes / episodes (nan before any update). ``crashed`` and ``episodes`` stay
    readable as states after a sync.

    Example:
        >>> m = SuccessRate()
        >>> m.update(torch.tensor([True, False, True]), crashed=torch.tensor([False, False, True]))
        >>> float(m.compute()), int(m.crashed)
        (0.3333333432674408, 1)
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    successes: Tensor
    episodes: Tensor
    crashed: Tensor

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.add_state("successes", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("episodes", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("crashed", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, success: Tensor, crashed: Tensor | None = None) -> None:
        """Add a batch of episodes.

        Raises:
            ValueError: ``crashed`` has a different shape than ``success``.
        """
        s = torch.as_tensor(success, device=self.device).flatten().bool()
        c = torch.zeros_like(s) if crashed is None else torch.as_tensor(crashed, device=self.device).flatten().bool()
        if c.shape != s.shape:
            raise ValueError(f"crashed: expected shape {tuple(s.shape)} like success, got {tuple(c.shape)}")
        self.successes += (s & ~c).sum().to(torch.float64)
        self.episodes += float(s.numel())
        self.crashed += c.sum().to(torch.float64)

    def compute(self) -> Tensor:
        """successes / episodes as float32 (nan when no episode was added)."""
        if self.episodes == 0:
            return torch.tensor(float("nan"))
        return (self.successes / self.episodes).to(torch.float32)


# ------------------------------------------------------------------------------------------- uncertainty
# scipy provides the exact binomial machinery (Wilson score interval, the exact binomial test behind McNemar)
# and the paired bootstrap; only the collapse-index statistic itself is defined here.
def wilson_interval(successes: int | float, n: int | float, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate (``scipy.stats.binomtest(...).proportion_ci('wilson')``).

    Returns ``(nan, nan)`` when ``n`` is 0 (nothing was measured).

    Raises:
        ValueError: ``successes`` outside ``[0, n]``, a non-integer count, or ``confidence`` outside (0, 1).

    Example:
        >>> lo, hi = wilson_interval(36, 40)
        >>> round(lo, 3), round(hi, 3)
        (0.769, 0.96)
    """
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence: expected a number in (0, 1), got {confidence!r}")
    k, m = float(successes), float(n)
    if not (k.is_integer() and m.is_integer()) or m < 0 or not 0 <= k <= m:
        raise ValueError(f"successes, n: expected integer counts with 0 <= successes <= n, got {successes!r}, {n!r}")
    if m == 0:
        return math.nan, math.nan
    from scipy.stats import binomtest

    ci = binomtest(int(k), int(m)).proportion_ci(confidence_level=float(confidence), method="wilson")
    return float(ci.low), float(ci.high)


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> dict[str, float]:
    """Exact McNemar test of two policies' successes on the same episodes (paired by position).

    Only discordant episodes carry information: ``b01`` (a failed, b succeeded) and ``b10`` (a succeeded, b
    failed); under the null both are equally likely, so the two-sided p-value is the exact binomial test of
    ``b10`` out of ``b01 + b10`` at 1/2 (``scipy.stats.binomtest``). p is 1 when there is no discordant pair.

    Raises:
        ValueError: the sequences differ in length or are empty.

    Example:
        >>> r = mcnemar_exact([1] * 10 + [0] * 10, [1] * 10 + [1] * 10)
        >>> r["b01"], r["b10"], round(r["p_value"], 5)
        (10.0, 0.0, 0.00195)
    """
    if len(a) != len(b) or len(a) == 0:
        raise ValueError(f"a, b: expected two non-empty paired sequences of equal length, got {len(a)} and {len(b)}")
    b01 = sum(1 for x, y in zip(a, b, strict=True) if not x and y)
    b10 = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
    if b01 + b10 == 0:
        p = 1.0
    else:
        from scipy.stats import binomtest

        p = float(binomtest(b10, b01 + b10, 0.5).pvalue)
    return {"n": float(len(a)), "b01": float(b01), "b10": float(b10), "p_value": p}


def clustered_paired_test(
    a: Sequence[bool],
    b: Sequence[bool],
    clusters: Sequence[Any],
    *,
    confidence: float = 0.95,
    resamples: int = 100_000,
    seed: int = 0,
) -> dict[str, float]:
    """Two policies' successes on the same episodes when the episodes come in clusters that are not independent.

    A pooled cell such as LIBERO-Plus Total runs every start state under each of the seven shifts, so its
    episodes share start states and :func:`mcnemar_exact`, which counts each one as independent, is optimistic.
    Here the start state (any hashable cluster label) is the unit: with ``d_c`` = successes of ``a`` minus those
    of ``b`` in cluster ``c``, the two policies being exchangeable on every cluster makes the sign of each
    ``d_c`` a fair coin, which gives a two-sided sign-flip permutation test of ``sum(d_c)``
    (``scipy.stats.permutation_test``, ``permutation_type="samples"``: exact when the clusters with ``d_c != 0``
    have at most ``resamples`` sign patterns, else that many Monte Carlo draws). The interval is a percentile
    bootstrap over clusters of the pooled rate difference (``scipy.stats.bootstrap``, paired). With one episode
    per cluster the test is the exact McNemar test.

    Args:
        a: successes of the first policy (the run), one per episode.
        b: successes of the second (the baseline) on the same episodes, in the same order.
        clusters: each episode's cluster label (e.g. ``(suite, task_id, init_state)``).
        confidence: of the interval.
        resamples: permutation draws (when not exact) and bootstrap resamples.
        seed: of both.

    Returns:
        ``{"n", "clusters", "diff", "lo", "hi", "p_value"}``: episodes, clusters, pooled rate of ``a`` minus that
        of ``b``, its interval, the two-sided p-value (1 when no cluster differs).

    Raises:
        ValueError: the sequences are empty or differ in length, ``confidence`` is not in (0, 1), ``resamples``
            is below 1.

    Example:
        >>> r = clustered_paired_test([1, 1, 1, 0, 1, 1], [0, 0, 1, 0, 0, 1], ["s1", "s1", "s2", "s2", "s3", "s3"])
        >>> r["clusters"], r["diff"], r["p_value"]  # d = (2, 0, 1): sign patterns as extreme as +3: +-3 of 4
        (3.0, 0.5, 0.5)
    """
    if len(a) != len(b) or len(a) != len(clusters) or len(a) == 0:
        raise ValueError(
            f"a, b, clusters: expected three non-empty sequences of equal length, got {len(a)}, {len(b)} and "
            f"{len(clusters)}"
        )
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence: expected a value in (0, 1), got {confidence!r}")
    if not isinstance(resamples, int) or isinstance(resamples, bool) or resamples < 1:
        raise ValueError(f"resamples: expected an int >= 1, got {resamples!r}")
    import numpy as np
    from scipy.stats import bootstrap, permutation_test

    index: dict[Any, int] = {}
    labels = np.array([index.setdefault(c, len(index)) for c in clusters])
    diff = np.bincount(labels, weights=np.asarray(a, float) - np.asarray(b, float), minlength=len(index))
    size = np.bincount(labels, minlength=len(index)).astype(float)
    out = {"n": float(len(a)), "clusters": float(len(index)), "diff": float(diff.sum() / size.sum())}
    differing = diff[diff != 0]
    if differing.size == 0:
        return {**out, "lo": 0.0, "hi": 0.0, "p_value": 1.0}
    rng = np.random.default_rng(seed)
    if differing.size == 1:  # +d and -d are equally extreme (scipy needs two observations)
        p = 1.0
    else:
        p = permutation_test(
            (differing,),
            lambda d, axis: d.sum(axis=axis),
            permutation_type="samples",
            vectorized=True,
            n_resamples=resamples,
            rng=rng,
        ).pvalue
    if len(index) == 1:  # one cluster: nothing to resample
        lo = hi = out["diff"]
    else:
        ci = bootstrap(
            (diff, size),
            lambda d, m, axis: d.sum(axis=axis) / m.sum(axis=axis),
            paired=True,
            vectorized=True,
            n_resamples=resamples,
            confidence_level=float(confidence),
            method="percentile",
            rng=rng,
        ).confidence_interval
        lo, hi = float(ci.low), float(ci.high)
    return {**out, "lo": lo, "hi": hi, "p_value": min(1.0, float(p))}


def across_seeds_test(diffs: Sequence[float], *, confidence: float = 0.95) -> dict[str, float]:
    """Whether a training procedure beats another over training seeds, from one paired difference per seed.

    :func:`mcnemar_exact` and :func:`clustered_paired_test` compare two *trained policies* on the same
    episodes; whether the *procedure* (e.g. View Swap vs plain SFT) helps is a question over trainings, and two
    seeds of one procedure can differ by more than the procedures do. Here each seed's difference (that seed's
    method run minus the same seed's baseline, on the same episodes) is one observation: the mean, its
    Student-t interval and the one-sample t-test of mean 0 (``scipy.stats.ttest_1samp``, ``n - 1`` degrees of
    freedom), and how many seeds went each way. With 3 seeds the interval is wide by construction (t = 4.30 at
    95 %), which is the honest width: the episodes' own noise sits inside each difference as well.

    Args:
        diffs: one difference per seed (any scale, e.g. success-rate differences as fractions).
        confidence: of the interval.

    Returns:
        ``{"seeds", "mean", "lo", "hi", "p_value", "up", "down"}``: the count, the mean difference, its
        interval and the two-sided p-value (all nan with one seed, and ``lo = hi = mean`` with p nan when every
        seed gave the same difference: no spread to test against), the seeds above and below 0.

    Raises:
        ValueError: ``diffs`` is empty or holds a non-finite value, ``confidence`` is not in (0, 1).

    Example:
        >>> r = across_seeds_test([0.10, 0.02, 0.06])
        >>> round(r["mean"], 3), round(r["lo"], 3), round(r["hi"], 3), r["up"]
        (0.06, -0.039, 0.159, 3.0)
    """
    values = [float(d) for d in diffs]
    if not values:
        raise ValueError("diffs: expected one difference per seed, got none")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"diffs: expected finite numbers, got {values}")
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence: expected a value in (0, 1), got {confidence!r}")
    mean = sum(values) / len(values)
    out = {
        "seeds": float(len(values)),
        "mean": mean,
        "up": float(sum(v > 0 for v in values)),
        "down": float(sum(v < 0 for v in values)),
    }
    if len(values) == 1:
        return {**out, "lo": math.nan, "hi": math.nan, "p_value": math.nan}
    if max(values) == min(values):
        return {**out, "lo": mean, "hi": mean, "p_value": math.nan}
    from scipy.stats import ttest_1samp

    res = ttest_1samp(values, 0.0)
    ci = res.confidence_interval(float(confidence))
    return {**out, "lo": float(ci.low), "hi": float(ci.high), "p_value": float(res.pvalue)}
