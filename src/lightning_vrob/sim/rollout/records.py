"""Episode specs and results, the append-only JSONL log, and the held-out check (numpy and stdlib only)."""

from __future__ import annotations

import json
import os
import re
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from lightning_vrob._checks import is_int
from lightning_vrob._jsonio import read_jsonl, to_json_value
from lightning_vrob.conditions import parse_condition

EpisodeKey = tuple[Any, ...]
"""``(suite, task_id, init_state, condition, seed, severity)``, and the ``variant`` after them for an official
LIBERO-Plus episode: what identifies an episode."""


@dataclass(frozen=True)
class EpisodeSpec:
    """One evaluation episode.

    Attributes:
        suite: suite name (``libero_object``, ... or one added with ``sim.envs.register_suite``).
        task_id: task index in the suite.
        init_state: index of the task's fixed init state.
        condition: a public condition name (:func:`lightning_vrob.conditions.parse_condition`): ``clean``, an env
            shift (``camera``, ``robot``, ``language``, ``light``, ``background``, ``noise``, ``layout``) or a
            view intervention (``blackout_third``, ``gray_wrist``, ``blur_wrist_6``, ...).
        seed: seeds the env reset and the shift.
        severity: shift severity 1..5 (None: drawn per episode by the shift); ignored for other conditions.
        variant: the official LIBERO-Plus task (its name, e.g. ``"..._view_0_0_100_2_352_initstate_0"``) of a
            ``liberoplus_<axis>`` condition, whose base task is ``task_id`` of ``suite``; None for every other
            condition. ``init_state`` is then the index in the variant's own init states (the benchmark runs 0).
        start: ``"fixed"`` (default): ``init_state`` indexes the task's fixed init states (LIBERO's 50 per task);
            ``"fresh"``: the objects are placed by LIBERO's own placement initializer seeded with ``init_state``, a
            start no fixed init state (and so no demo) has: held-out by construction, recorded in the key.
    """

    suite: str
    task_id: int
    init_state: int
    condition: str = "clean"
    seed: int = 0
    severity: int | None = None
    variant: str | None = None
    start: str = "fixed"

    def __post_init__(self) -> None:
        if not isinstance(self.suite, str) or not self.suite:
            raise ValueError(f"suite: expected a non-empty str, got {self.suite!r}")
        for name in ("task_id", "init_state", "seed"):
            v = getattr(self, name)
            if not is_int(v, 0, numpy=True):
                raise ValueError(f"{name}: expected an int >= 0, got {v!r}")
        if self.severity is not None and not is_int(self.severity, 1, 5, numpy=True):
            raise ValueError(f"severity: expected None or an int in 1..5, got {self.severity!r}")
        if self.start not in ("fixed", "fresh"):
            raise ValueError(f"start: expected 'fixed' or 'fresh', got {self.start!r}")
        if self.start == "fresh" and self.variant is not None:
            raise ValueError("start: an official LIBERO-Plus variant runs from its own init states ('fixed')")
        cond = parse_condition(self.condition)
        if cond.is_official and (not isinstance(self.variant, str) or not self.variant):
            raise ValueError(
                f"variant: expected a LIBERO-Plus task name for condition {self.condition!r}, got {self.variant!r}"
            )
        if not cond.is_official and self.variant is not None:
            raise ValueError(
                f"variant: expected None for condition {self.condition!r} (only liberoplus_<axis> names one), got {self.variant!r}"
            )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, where: str = "spec") -> EpisodeSpec:
        """The spec of a mapping with its fields (other keys, e.g. a record's outcome, are ignored).

        Raises:
            ValueError: ``suite``, ``task_id`` or ``init_state`` is missing (named), or a field is invalid.
        """
        missing = [k for k in ("suite", "task_id", "init_state") if d.get(k) is None]
        if missing:
            raise ValueError(f"{where}: expected the EpisodeSpec fields {missing}, got keys {sorted(d)}")
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names and not (k in ("condition", "seed") and v is None)})

    @property
    def key(self) -> str:
        """Unique id used to skip finished episodes on a rerun."""
        sev = "-" if self.severity is None else str(self.severity)
        key = f"{self.suite}/{self.task_id}/{self.init_state}/{self.condition}/{sev}/{self.seed}"
        key = key if self.start == "fixed" else f"{key}/fresh"
        return key if self.variant is None else f"{key}/{self.variant}"


@dataclass
class EpisodeResult:
    """The outcome of one episode (one JSON line in the results file).

    Attributes:
        suite, task_id, init_state, condition, seed, severity: the :class:`EpisodeSpec` fields.
        success: the env's success check passed within the step limit.
        steps: policy steps executed (wait steps not counted).
        wall_s: seconds from the worker's reset to the end of the episode.
        error: why the episode ended without an outcome ("" when it ran to the end): a policy error, a worker
            exception, death or timeout. Such an episode is *not completed*: success rates leave it out.
        instruction: the instruction the policy got (after a language shift).
        video_path: MP4 of the episode ("" when none was recorded).
        worker: index of the worker that ran it.
        shift: parameters the env shift applied (``Shift.describe()``), or None.
        attempts: how many times the episode was started (2 after a worker death and its retry).
        mesh_detail: the render detail of the frames the policy saw (``"full"`` or ``"faces<=N"``; records
            written before it was recorded are ``"full"``).
    """

    suite: str
    task_id: int
    init_state: int
    condition: str
    seed: int
    severity: int | None
    success: bool
    steps: int
    wall_s: float
    error: str = ""
    instruction: str = ""
    video_path: str = ""
    worker: int = -1
    shift: dict[str, Any] | None = None
    attempts: int = 1
    mesh_detail: str = "full"
    variant: str | None = None  # the spec's (an official LIBERO-Plus episode's task)
    start: str = "fixed"  # the spec's: a fixed init state or a fresh placement

    @property
    def spec(self) -> EpisodeSpec:
        return EpisodeSpec(
            self.suite, self.task_id, self.init_state, self.condition, self.seed, self.severity, self.variant,
            self.start,
        )  # fmt: skip

    @property
    def key(self) -> str:
        return self.spec.key

    @classmethod
    def failed(
        cls,
        spec: EpisodeSpec,
        error: str,
        *,
        steps: int = 0,
        wall_s: float = 0.0,
        worker: int = -1,
        attempts: int = 1,
        mesh_detail: str = "full",
    ) -> EpisodeResult:
        return cls(
            spec.suite, spec.task_id, spec.init_state, spec.condition, spec.seed, spec.severity,
            success=False, steps=steps, wall_s=wall_s, error=error, worker=worker, attempts=attempts,
            mesh_detail=mesh_detail, variant=spec.variant, start=spec.start,
        )  # fmt: skip

    def to_json(self) -> str:
        d = asdict(self)
        if self.variant is None:
            del d["variant"]  # results of every other condition keep the layout they always had
        if self.start == "fixed":
            del d["start"]  # and of every fixed start
        return json.dumps(to_json_value(d))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EpisodeResult:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class RolloutContext:
    """What the runner tells a policy about each row of a batch (see ``set_rollout_context``).

    Attributes:
        spec: the episode.
        step: policy steps already executed in the episode (0 at the first call).
        worker: worker index.
        worker_pid: the worker's process id.
    """

    spec: EpisodeSpec
    step: int
    worker: int
    worker_pid: int


def episode_key(obj: Any) -> EpisodeKey:
    """The :data:`EpisodeKey` of an :class:`EpisodeSpec`, an :class:`EpisodeResult` or a
    :class:`~lightning_vrob.metrics.EpisodeRecord` (their fields as attributes; a record's unknown ``task_id`` and
    ``init_state`` read as -1, its unknown ``seed`` as 0); a mapping is read with :meth:`EpisodeSpec.from_dict`."""
    if isinstance(obj, Mapping):
        obj = EpisodeSpec.from_dict(obj)
    sev = obj.severity
    return (
        (
            str(obj.suite),
            -1 if obj.task_id is None else int(obj.task_id),
            -1 if obj.init_state is None else int(obj.init_state),
            str(obj.condition),
            0 if obj.seed is None else int(obj.seed),
            None if sev is None else int(sev),
        )
        + (("fresh",) if getattr(obj, "start", "fixed") == "fresh" else ())
        + ((str(variant),) if (variant := getattr(obj, "variant", None)) is not None else ())
    )


def load_results(path: str | os.PathLike) -> list[EpisodeResult]:
    """Read a results JSONL file; malformed lines (a torn last line after a kill) are skipped."""
    out = []
    for d in read_jsonl(path).rows:
        try:
            out.append(EpisodeResult.from_dict(d))
        except TypeError:
            continue
    return out


class JsonlLog:
    """Append-only JSONL with one fsynced line per record; repairs a torn last line before the first append.

    A line is never rewritten: a killed run leaves every finished record on disk, and the next run appends.

    Args:
        path: the file (its folder is created); None: a log that writes nothing.
    """

    def __init__(self, path: str | os.PathLike | None) -> None:
        self.path = None if path is None else Path(path)
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self.path.stat().st_size:
            with open(self.path, "rb+") as fh:
                fh.seek(-1, os.SEEK_END)
                if fh.read(1) != b"\n":  # torn last line: terminate it so the next record starts cleanly
                    fh.write(b"\n")
                    fh.flush()
                    os.fsync(fh.fileno())

    def append_line(self, line: str) -> None:
        """Append one JSON line (without its newline) and fsync it."""
        if self.path is None:
            return
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(line + "\n")
            fh.flush()
            os.fsync(fh.fileno())

    def append(self, record: EpisodeResult | Mapping[str, Any]) -> None:
        """Append an :class:`EpisodeResult` or a JSON-serialisable mapping."""
        if isinstance(record, EpisodeResult):
            self.append_line(record.to_json())
        else:
            self.append_line(json.dumps(to_json_value(dict(record))))


def _own_start(variant: str) -> bool:
    return bool(re.search(r"_add_\d+$|_level\d+_sample\d+$", variant))


def check_train_overlap(
    specs: Iterable[Any],
    train_init_states: Iterable[tuple[str, int, int]] | None,
    on_overlap: str = "raise",
    *,
    what: str = "run_episodes",
    flag: str = "on_train_overlap",
) -> list[tuple[str, int, int]]:
    """Refuse (or warn about) evaluated episodes that start from a training episode's init state.

    Closed-loop success is only meaningful on episodes the policy did not train on.

    Args:
        specs: the evaluated episodes (objects or mappings with ``suite``, ``task_id``, ``init_state``).
        train_init_states: ``(suite, task_id, init_state)`` of the training demos (e.g.
            ``MultiViewDataModule.train_init_states``); None: unknown, nothing is checked.
        on_overlap: ``"raise"`` or ``"warn"``.
        what: who checks (for the message).
        flag: the argument that turns the error into a warning (for the message).

    Returns:
        The overlapping ``(suite, task_id, init_state)``, sorted (empty when none or unknown).

    Raises:
        ValueError: ``on_overlap`` is neither value, or an evaluated episode was a training episode and
            ``on_overlap="raise"`` (the message lists them).
    """
    if on_overlap not in ("raise", "warn"):
        raise ValueError(f"{flag}: expected 'raise' or 'warn', got {on_overlap!r}")
    if train_init_states is None:
        return []
    train = {(str(s), int(t), int(i)) for s, t, i in train_init_states}
    # an official layout variant starts from its own init-state file (other objects, other placements); every other
    # official variant from its base task's (LIBERO-Plus runs init state 0 of it: a training start for many policies)
    keys = [k for k in map(episode_key, specs) if len(k) < 7 or not (k[6] == "fresh" or _own_start(k[6]))]
    overlap = sorted({k[:3] for k in keys} & train)
    if overlap:
        shown = ", ".join(map(str, overlap[:10])) + (f" ... ({len(overlap)} in all)" if len(overlap) > 10 else "")
        msg = (
            f"{what}: {len(overlap)} evaluated (suite, task_id, init_state) are training episodes: {shown}; "
            f"evaluate held-out init states (or pass {flag}='warn' to evaluate them anyway)"
        )
        if on_overlap == "raise":
            raise ValueError(msg)
        warnings.warn(msg, UserWarning, stacklevel=3)
    return overlap


def check_render_detail(
    train_details: Iterable[str], eval_detail: str, mode: str = "raise", *, flag: str = "render_detail_check"
) -> None:
    """Refuse (or warn about) an evaluation rendered at another mesh detail than the training frames.

    Args:
        train_details: the details the training frames were rendered at (``"full"``, ``"faces<=N"``; e.g.
            ``MultiViewDataModule.render_details``).
        eval_detail: the evaluation's (the same tags).
        mode: ``"raise"`` or ``"warn"``.
        flag: the option that switches to ``"warn"`` (named in the message).

    Raises:
        ValueError: the details differ and ``mode == "raise"``.
    """
    details = sorted(set(train_details))
    other = [d for d in details if d != eval_detail]
    if not other:
        return
    msg = (
        f"mesh_detail: the training frames were rendered at mesh detail {details}, this evaluation renders at "
        f"{eval_detail!r}: a policy evaluated on frames unlike its training frames measures the render change too. "
        f"Evaluate with mesh_detail={other[0]!r} (the recipe: --rollout.mesh_detail), or {flag}='warn' to "
        "evaluate anyway"
    )
    if mode == "raise":
        raise ValueError(msg)
    warnings.warn(msg, stacklevel=2)
