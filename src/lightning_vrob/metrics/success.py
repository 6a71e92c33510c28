"""Episode success: counting, pooling, Wilson intervals and paired tests (the one aggregation path)."""

from __future__ import annotations

import dataclasses
import json
import math
import operator
from collections.abc import Iterable, Mapping
from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

from lightning_vrob._jsonio import to_json_value
from lightning_vrob.conditions import SHIFT_AXES

POOLED: str = "all"
"""The key of the pooled-over-suites entry in :func:`success_rates` and :func:`success_stats`."""


# ---------------------------------------------------------------------------------------------- episodes
def _opt_int(value: Any, name: str, where: str) -> int | None:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    if not isinstance(value, bool):
        try:
            return operator.index(value)
        except TypeError:
            pass
        try:
            f = float(value)
        except (TypeError, ValueError):
            f = math.nan
        if f.is_integer():
            return int(f)
    raise ValueError(f"{where}: expected {name!r} to be an int or None, got {value!r}")


def _opt_float(value: Any, name: str, where: str) -> float | None:
    if value is None:
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected {name!r} to be a number or None, got {value!r}") from None


def _fields_of(obj: Any, where: str) -> dict[str, Any]:
    """The fields of an episode result as one flat dict: a mapping, a dataclass (``EpisodeResult``, ``EpisodeSpec``),
    an object with ``to_dict`` or plain attributes; a nested ``spec`` is merged in (the outer fields win)."""
    if isinstance(obj, Mapping):
        d = dict(obj)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        d = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    elif callable(getattr(obj, "to_dict", None)):
        d = dict(obj.to_dict())
    elif hasattr(obj, "__dict__"):
        d = dict(vars(obj))
    else:
        raise TypeError(f"{where}: expected an episode result (EpisodeResult, EpisodeRecord or a mapping), got "
                        f"{type(obj).__name__}")  # fmt: skip
    spec = d.pop("spec", None)
    return d if spec is None else {**_fields_of(spec, f"{where}.spec"), **d}


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    """One evaluated episode: what every function here counts and one line of the closed-loop ``episodes.jsonl``.

    Results arrive as the rollout runner's ``EpisodeResult``, a user runner's dicts or JSONL lines; they are turned
    into records once, at the boundary (:meth:`coerce`, :meth:`from_result`), with an error naming a missing or
    malformed field; past it every field is typed. :meth:`to_dict` / :meth:`to_json` write a flat record (the
    fields in order, then :attr:`extra`), :meth:`from_dict` / :meth:`from_json` read one back.

    Attributes:
        suite: the suite (required).
        task_id: task index (None when the input did not say; so for ``init_state``, ``seed``, ``severity``).
        init_state: init-state index.
        condition: the condition name (``clean`` when the input did not say).
        seed: the episode seed.
        severity: shift severity.
        success: the episode succeeded; always False for a crashed one.
        steps: policy steps executed (None: not reported).
        wall_s: seconds the episode took (None: not reported).
        error: why the episode ended without an outcome (``""`` when it ran to the end).
        instruction: the instruction the policy got.
        video_path: MP4 of the episode (``""`` when none).
        worker: index of the worker that ran it (-1: unknown).
        shift: parameters the env shift applied, or None.
        attempts: how many times the episode was started.
        mesh_detail: render detail of the frames (``"full"`` or ``"faces<=N"``).
        variant: the official LIBERO-Plus task of a ``liberoplus_<axis>`` episode, else None (then not written).
        start: ``"fixed"`` (a benchmark init state; not written) or ``"fresh"`` (a placement sampled by LIBERO's
            initializer, seeded by ``init_state``).
        crashed: no outcome (a non-empty ``error``, or ``crashed`` true in the input): left out of success rates.
        plan_index: the episode's index in the closed-loop callback's plan (None outside the callback).
        global_step: the training step that was evaluated (None outside the callback).
        epoch: the training epoch that was evaluated (None outside the callback).
        extra: every other field of the input, kept and written back as it was.

    Example:
        >>> r = EpisodeRecord.coerce({"suite": "a", "task_id": 3, "success": 1, "error": None, "reward": 0.5})
        >>> r.condition, r.success, r.crashed, r.error, r.extra
        ('clean', True, False, '', {'reward': 0.5})
        >>> EpisodeRecord.from_json(r.to_json()) == r
        True
    """

    suite: str
    task_id: int | None = None
    init_state: int | None = None
    condition: str = "clean"
    seed: int | None = None
    severity: int | None = None
    success: bool = False
    steps: int | None = None
    wall_s: float | None = None
    error: str = ""
    instruction: str = ""
    video_path: str = ""
    worker: int = -1
    shift: Mapping[str, Any] | None = None
    attempts: int = 1
    mesh_detail: str = "full"
    variant: str | None = None
    start: str = "fixed"
    crashed: bool = False
    plan_index: int | None = None
    global_step: int | None = None
    epoch: int | None = None
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, where: str = "record") -> EpisodeRecord:
        """A record from its flat dict form (a nested ``spec`` is merged in, unknown fields go to :attr:`extra`).

        Raises:
            ValueError: ``suite`` is missing, ``success`` is missing from an episode that did not crash, or a field
                has the wrong type (the message starts with ``where`` and names the field).
        """
        d = _fields_of(d, where)
        missing = [k for k in ("suite",) if d.get(k) is None]
        error = d.get("error")
        crashed = bool(error) or bool(d.get("crashed", False))
        if "success" not in d and not crashed:
            missing.append("success")
        if missing:
            raise ValueError(
                f"{where}: expected an episode record with field(s) {missing} (an episode's 'suite' and, unless it "
                f"has an 'error', its 'success'), got fields {sorted(d)}"
            )

        def opt_int(name: str) -> int | None:
            return _opt_int(d.get(name), name, where)

        def text(name: str) -> str:
            v = d.get(name)
            return "" if v is None else str(v)

        shift = d.get("shift")
        if shift is not None and not isinstance(shift, Mapping):
            raise ValueError(f"{where}: expected 'shift' to be a mapping or None, got {shift!r}")
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        extra = {**dict(d.get("extra") or {}), **{k: v for k, v in d.items() if k not in names and k != "extra"}}
        worker, attempts = opt_int("worker"), opt_int("attempts")
        return cls(
            suite=str(d["suite"]),
            task_id=opt_int("task_id"),
            init_state=opt_int("init_state"),
            condition=str(d.get("condition") or "clean"),
            seed=opt_int("seed"),
            severity=opt_int("severity"),
            success=bool(d.get("success", False)) and not crashed,
            steps=opt_int("steps"),
            wall_s=_opt_float(d.get("wall_s"), "wall_s", where),
            error=text("error"),
            instruction=text("instruction"),
            video_path=text("video_path"),
            worker=-1 if worker is None else worker,
            shift=None if shift is None else dict(shift),
            attempts=1 if attempts is None else attempts,
            mesh_detail=str(d.get("mesh_detail") or "full"),
            variant=None if d.get("variant") is None else str(d["variant"]),
            start=str(d.get("start") or "fixed"),
            crashed=crashed,
            plan_index=opt_int("plan_index"),
            global_step=opt_int("global_step"),
            epoch=opt_int("epoch"),
            extra=extra,
        )

    @classmethod
    def coerce(cls, result: Any, *, where: str = "result") -> EpisodeRecord:
        """``result`` as a record: a record as it is, an ``EpisodeResult``, a mapping or an object read with
        :meth:`from_dict`.

        Raises:
            TypeError: ``result`` is none of these.
            ValueError: as :meth:`from_dict`.
        """
        return result if isinstance(result, EpisodeRecord) else cls.from_dict(_fields_of(result, where), where=where)

    @classmethod
    def from_result(cls, result: Any, spec: Any = None, *, where: str = "result", **context: Any) -> EpisodeRecord:
        """The record of an episode that ``spec`` planned and a runner reported as ``result``.

        The spec's fields come first, the result's override them, the spec's ``suite`` and ``condition`` win (the
        plan says what was evaluated), then ``context`` (e.g. ``plan_index``, ``global_step``, ``epoch``).
        """
        d = _fields_of(result, where)
        if spec is not None:
            planned = _fields_of(spec, f"{where} (spec)")
            d = {**planned, **d, "suite": planned.get("suite"), "condition": planned.get("condition", "clean")}
        return cls.from_dict({**d, **context}, where=where)

    def to_dict(self) -> dict[str, Any]:
        """The flat form: the fields in order (:attr:`extra` spread after them)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "extra"}
        out["shift"] = None if self.shift is None else dict(self.shift)
        if self.variant is None:
            del out["variant"]  # episodes of every other condition keep the layout they always had
        if self.start == "fixed":
            del out["start"]
        return {**out, **{k: v for k, v in self.extra.items() if k not in out}}

    def to_json(self) -> str:
        """One JSON line (non-finite numbers written as null).

        Raises:
            TypeError: a value (e.g. in :attr:`extra`) is not JSON data (the rules of ``to_json_value``).
        """
        return json.dumps(to_json_value(self.to_dict()))

    @classmethod
    def from_json(cls, line: str, *, where: str = "record") -> EpisodeRecord:
        """The record of one JSON line (:meth:`to_json`).

        Raises:
            ValueError: the line is not a JSON object, or as :meth:`from_dict`.
        """
        obj = json.loads(line)
        if not isinstance(obj, dict):
            raise ValueError(f"{where}: expected a JSON object, got {type(obj).__name__}")
        return cls.from_dict(obj, where=where)


def as_records(results: Iterable[Any], where: str = "results") -> list[EpisodeRecord]:
    """:meth:`EpisodeRecord.coerce` of every result (errors name ``where[i]``)."""
    return [EpisodeRecord.coerce(r, where=f"{where}[{i}]") for i, r in enumerate(results)]


def episode_crashed(result: Any) -> bool:
    """Whether an episode result records a crash (a non-empty ``error``, or ``crashed`` true)."""
    return EpisodeRecord.coerce(result).crashed


def episode_success(result: Any) -> bool:
    """Success of one episode result (a record, an ``EpisodeResult`` or a mapping); a crash is a failure."""
    return EpisodeRecord.coerce(result).success


def episode_record(result: Any) -> dict[str, Any]:
    """The flat dict of an episode result (:meth:`EpisodeRecord.to_dict` of :meth:`EpisodeRecord.coerce`)."""
    return EpisodeRecord.coerce(result).to_dict()


def success_counts(results: Iterable[Any]) -> dict[tuple[str, str], tuple[int, int, int]]:
    """Count episodes per ``(condition, suite)``: ``(successes, episodes, crashed)``.

    Results are :class:`EpisodeRecord` objects, ``EpisodeResult`` objects or their dict/JSONL form (read once with
    :meth:`EpisodeRecord.coerce`). A crashed episode (one with an ``error``) is never a success;
    ``episodes - crashed`` is the number of *completed* episodes (see :class:`SuccessStat`).

    Raises:
        ValueError: a result has no ``suite`` (or no ``success`` and no ``error``); the message names it.
    """
    counts: dict[tuple[str, str], list[int]] = {}
    for r in as_records(results):
        c = counts.setdefault((r.condition, r.suite), [0, 0, 0])
        c[0] += int(r.success)
        c[1] += 1
        c[2] += int(r.crashed)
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
    for r in as_records(results):
        if r.condition in by_cond and not r.crashed:
            key = tuple(str(v) for v in (r.suite, r.task_id, r.init_state, r.seed))
            by_cond[r.condition][key] = r.success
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
