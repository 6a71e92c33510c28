"""Paired statistics: per-sample ones (the probe's per-view loss differences, paper Appendix C) and the tests of two
policies on the same episodes (:func:`mcnemar_exact`, :func:`clustered_paired_test`) or two procedures over seeds
(:func:`across_seeds_test`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor


# ---------------------------------------------------------------------------------------------- paired stats
@dataclasses.dataclass(frozen=True)
class PairedStats:
    """Paired comparison of two per-sample quantities ``a`` and ``b`` (``d = a - b``).

    Attributes:
        n: number of pairs.
        mean_a: mean of ``a``.
        mean_b: mean of ``b``.
        d_mean: mean of ``d``.
        d_std: sample standard deviation of ``d`` (``ddof=1``; nan for ``n < 2``).
        t_stat: paired t-statistic ``d_mean / (d_std / sqrt(n))``; ``+-inf`` when ``d_std == 0`` and
            ``d_mean != 0``, ``0`` when both are zero, nan for ``n < 2``.
        frac_a_gt_b: fraction of pairs with ``a > b`` (strict).
    """

    n: int
    mean_a: float
    mean_b: float
    d_mean: float
    d_std: float
    t_stat: float
    frac_a_gt_b: float


def paired_stats_from_sums(
    n: int, sum_a: float, sum_b: float, sum_d: float, sum_d2: float, n_pos: float
) -> PairedStats:
    """:class:`PairedStats` from sums, so shards can be reduced with a plain sum before the statistics.

    Args:
        n: number of pairs.
        sum_a: ``sum(a)``.
        sum_b: ``sum(b)``.
        sum_d: ``sum(a - b)``.
        sum_d2: ``sum((a - b) ** 2)``.
        n_pos: number of pairs with ``a > b``.

    Raises:
        ValueError: ``n`` is not positive.
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"n: expected at least one pair, got {n!r}")
    mean = float(sum_d) / n
    if n > 1:
        var = max((float(sum_d2) - n * mean * mean) / (n - 1), 0.0)
        # cancellation in sum_d2 - n*mean^2 leaves ~1e-16 relative noise where all d are equal
        if var <= 1e-12 * max(float(sum_d2) / n, 1e-300):
            var = 0.0
        std = math.sqrt(var)
        if std > 0:
            t = mean / (std / math.sqrt(n))
        else:
            t = 0.0 if mean == 0 else math.copysign(math.inf, mean)
    else:
        std = t = float("nan")
    return PairedStats(
        n=n,
        mean_a=float(sum_a) / n,
        mean_b=float(sum_b) / n,
        d_mean=mean,
        d_std=std,
        t_stat=t,
        frac_a_gt_b=float(n_pos) / n,
    )


def paired_sums(a: Tensor | Sequence[float], b: Tensor | Sequence[float]) -> Tensor:
    """``[n, sum_a, sum_b, sum_d, sum_d2, n_pos]`` as a float64 tensor (the reducible form of :func:`paired_stats`).

    Raises:
        ValueError: ``a`` and ``b`` differ in length or are not 1-D.
    """
    ta = torch.as_tensor(a, dtype=torch.float64).detach().cpu()
    tb = torch.as_tensor(b, dtype=torch.float64).detach().cpu()
    if ta.ndim != 1 or ta.shape != tb.shape:
        raise ValueError(
            f"a, b: expected 1-D sequences of equal length, got shapes {tuple(ta.shape)} and {tuple(tb.shape)}"
        )
    d = ta - tb
    return torch.stack(
        [
            torch.tensor(float(ta.numel()), dtype=torch.float64),
            ta.sum(),
            tb.sum(),
            d.sum(),
            (d * d).sum(),
            (d > 0).sum().to(torch.float64),
        ]
    )


def paired_stats(a: Tensor | Sequence[float], b: Tensor | Sequence[float]) -> PairedStats:
    """Mean difference, paired t-statistic and fraction ``a > b`` of paired samples.

    The paper's per-view sensitivity (Appendix C) uses ``a = dloss_third``, ``b = dloss_wrist``.

    Raises:
        ValueError: lengths differ, inputs are not 1-D or empty.

    Example:
        >>> s = paired_stats([3.0, 4.0, 5.0, 6.0], [2.0, 2.0, 2.0, 2.0])
        >>> s.d_mean, round(s.t_stat, 4), s.frac_a_gt_b
        (2.5, 3.873, 1.0)
    """
    sums = paired_sums(a, b)
    if sums[0] < 1:
        raise ValueError("a, b: expected at least one pair, got empty sequences")
    return paired_stats_from_sums(*(float(x) for x in sums))


def paired_t_statistic(a: Tensor | Sequence[float], b: Tensor | Sequence[float]) -> float:
    """Paired t-statistic of ``a - b`` (see :func:`paired_stats`)."""
    return paired_stats(a, b).t_stat


# ---------------------------------------------------------------------------------------------- paired tests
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
