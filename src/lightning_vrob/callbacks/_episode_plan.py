"""The closed-loop evaluation's episode plan: suites x tasks x init states x conditions, with paired seeds."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from lightning_vrob._checks import is_int
from lightning_vrob.callbacks._schedule import mix_seed
from lightning_vrob.conditions import LIBERO_SUITES, SHIFT_AXES, parse_condition

__all__ = ["DEFAULT_CONDITIONS", "build_episode_plan", "official_variant_plan"]

DEFAULT_CONDITIONS: tuple[str, ...] = ("clean", "blackout_third", "blackout_wrist")
"""Default plan conditions: enough for the collapse index and the regime."""


def build_episode_plan(
    suites: Sequence[str] = LIBERO_SUITES,
    task_ids: Sequence[int] | Mapping[str, Sequence[int]] = tuple(range(10)),
    init_states: int | Sequence[int] = 1,
    conditions: Sequence[str] = DEFAULT_CONDITIONS,
    *,
    seed: int = 0,
    severity: int | None = None,
) -> list[Any]:
    """The episode plan: one ``EpisodeSpec`` per condition x suite x task x init state (in that nesting).

    Every episode of a ``(suite, task, init state)`` gets the same seed under every condition, so the
    conditions are paired; seeds differ across episodes and depend only on ``seed`` and the episode.

    Args:
        suites: suite names.
        task_ids: task ids for every suite, or a mapping ``suite -> task ids``.
        init_states: the first ``n`` init states (an int) or explicit init-state indices.
        conditions: public condition names (validated).
        seed: base seed.
        severity: shift severity passed to every spec (None: the runner's default).

    Raises:
        ValueError: an empty or malformed argument (the message names it and its value).

    Example:
        >>> plan = build_episode_plan(["libero_object"], [0, 1], 2, ["clean", "blackout_wrist"])
        >>> len(plan), plan[0].condition, plan[-1].condition, plan[0].seed == plan[4].seed
        (8, 'clean', 'blackout_wrist', True)
    """
    if isinstance(suites, str) or not suites or not all(isinstance(s, str) and s for s in suites):
        raise ValueError(f"suites: expected a non-empty sequence of suite names, got {suites!r}")
    if isinstance(conditions, str) or not conditions:
        raise ValueError(f"conditions: expected a non-empty sequence of condition names, got {conditions!r}")
    for c in conditions:
        parse_condition(c)
    if len(set(conditions)) != len(conditions):
        raise ValueError(f"conditions: duplicate names in {list(conditions)}")
    tasks = dict(task_ids) if isinstance(task_ids, Mapping) else {s: task_ids for s in suites}
    missing = [s for s in suites if s not in tasks]
    if missing:
        raise ValueError(f"task_ids: no task ids for suite(s) {missing}; got keys {sorted(tasks)}")
    for s in suites:
        ids = tasks[s]
        if isinstance(ids, (str, bytes)) or not ids or not all(is_int(t, 0) for t in ids):
            raise ValueError(f"task_ids: expected a non-empty sequence of ints >= 0 for suite {s!r}, got {ids!r}")
    if is_int(init_states, 0):
        if init_states < 1:
            raise ValueError(f"init_states: expected an int >= 1 or a sequence of ints >= 0, got {init_states!r}")
        inits = list(range(int(init_states)))
    elif isinstance(init_states, Sequence) and init_states and all(is_int(i, 0) for i in init_states):
        inits = [int(i) for i in init_states]
    else:
        raise ValueError(f"init_states: expected an int >= 1 or a sequence of ints >= 0, got {init_states!r}")
    if severity is not None and not is_int(severity, 1):
        raise ValueError(f"severity: expected None or an int >= 1, got {severity!r}")
    from lightning_vrob.sim.rollout import EpisodeSpec  # numpy-only import; the simulator is imported by workers

    plan = []
    for cond in conditions:
        for si, suite in enumerate(suites):
            for task in tasks[suite]:
                for init in inits:
                    ep_seed = mix_seed(seed, si, int(task), init) % (2**31)
                    plan.append(
                        EpisodeSpec(
                            suite=suite,
                            task_id=int(task),
                            init_state=init,
                            condition=cond,
                            seed=ep_seed,
                            severity=severity,
                        )
                    )
    return plan


def official_variant_plan(
    suites: Sequence[str],
    task_ids: Sequence[int] | Mapping[str, Sequence[int]],
    variants: int | str,
    axes: Sequence[str] = SHIFT_AXES,
    *,
    seed: int = 0,
) -> tuple[list[Any], dict[str, Any]]:
    """LIBERO-Plus's official variants of the given tasks as episodes, and what ``plan.json`` records of them.

    Args:
        suites: suite names.
        task_ids: the (trained) tasks whose variants run, for every suite or per suite.
        variants: ``"all"`` (every runnable variant: the benchmark's full set) or ``N`` (a stratified subsample of at
            most N per axis and suite, drawn with ``seed``: the same variants at every evaluation).
        axes: the axes (light and background need LIBERO-Plus's unpacked ``assets.zip`` at ``LIBERO_PLUS_ASSETS``;
            without it they are counted as skipped).
        seed: the subsample's and the episodes' seed.

    Returns:
        The episodes (one per variant, condition ``liberoplus_<axis>``; :meth:`VariantPlan.specs
        <lightning_vrob.sim.liberoplus_env.VariantPlan.specs>`) and :meth:`VariantPlan.summary
        <lightning_vrob.sim.liberoplus_env.VariantPlan.summary>` with ``per_axis`` and ``seed`` added.

    Raises:
        ValueError: a bad ``variants`` or axis (the message names it); FileNotFoundError: no LIBERO-Plus files.
    """
    if variants != "all" and not is_int(variants, 1):
        raise ValueError(f"official_variants: expected None, 'all' or an int >= 1, got {variants!r}")
    if isinstance(axes, str) or not axes or any(a not in SHIFT_AXES for a in axes):
        raise ValueError(f"official_axes: expected a non-empty sequence of axes from {list(SHIFT_AXES)}, got {axes!r}")
    from lightning_vrob.sim.liberoplus_env import plan_liberoplus_variants

    plan = plan_liberoplus_variants(
        suites, task_ids if isinstance(task_ids, Mapping) else list(task_ids), axes,
        per_axis=None if variants == "all" else int(variants), seed=seed,
    )  # fmt: skip
    return plan.specs(seed), {"per_axis": None if variants == "all" else int(variants), "seed": seed, **plan.summary()}


def substitution_bank_for(plan: Sequence[Any], bank: Any, datamodule: Any, seed: int = 0) -> Any:
    """The bank the plan's ``swap_<view>`` episodes take their frames from: ``bank`` when given, else one built from
    the datamodule's training set (two demos per task, drawn with ``seed``); None when the plan has none.

    Raises:
        ValueError: the plan has ``swap_<view>`` episodes, no ``bank`` and no training dataset to build one from, or
            the bank has no substitute for one of them.
    """
    swaps = [s for s in plan if parse_condition(s.condition).kind == "swap"]
    if not swaps:
        return None
    if bank is None:
        dataset = getattr(datamodule, "train_dataset", None) if datamodule is not None else None
        if dataset is None or not callable(getattr(dataset, "episode_frames", None)):
            raise ValueError(
                f"substitution_bank: condition {swaps[0].condition!r} needs frames of other tasks' demos: give "
                "substitution_bank=SubstitutionBank(...) or train with a datamodule whose train_dataset is a "
                "MultiViewChunkDataset (e.g. MultiViewDataModule), from which it is built"
            )
        from lightning_vrob.sim.rollout.substitution import SubstitutionBank

        bank = SubstitutionBank.from_dataset(dataset, 2, seed=seed)
    for s in swaps:
        bank.choose(s)  # raises naming the task without a substitute
    return bank
