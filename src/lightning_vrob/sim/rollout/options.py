"""How the rollout scheduler runs episodes: :class:`RolloutOptions`, validated once at construction."""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass
from typing import Any

from lightning_vrob._checks import is_int
from lightning_vrob.sim.instructions import check_instruction_source
from lightning_vrob.sim.rollout.env import DEFAULT_ACTION_HORIZON, reset_env_kwargs

__all__ = ["RolloutOptions"]


def _int_at_least(name: str, v: Any, lo: int) -> None:
    if not is_int(v, lo):
        raise ValueError(f"{name}: expected an int >= {lo}, got {v!r}")


@dataclass(frozen=True)
class RolloutOptions:
    """How :class:`RolloutScheduler` runs episodes (validated once, at construction).

    Attributes:
        num_workers: env processes (one env each).
        results_path: JSONL file of results; episodes already in it are skipped and returned as they are.
        image_size: frame size the policy sees.
        action_horizon: actions executed open-loop per policy call (the first ones of each chunk).
        max_steps: step limit override (default per suite: 220/280/300/520).
        reset: ``"soft"`` or ``"hard"`` simulator resets, forwarded to the env builder
            (``make_env(..., hard_reset=...)``); None: the builder's default.
        mesh_detail: ``"full"`` or a face budget per visual mesh, forwarded to the env builder
            (``make_env(..., mesh_detail=...)``); None: the builder's default (full detail). Recorded in every
            episode's result; evaluate at the detail the training frames were rendered at.
        video_episodes: record the first K episodes (in ``specs`` order) of each condition.
        video_dir: where the MP4s go (default ``<results_path dir>/videos``).
        video_fps: frames per second of the videos.
        device: device for the policy's inputs (default: the policy's parameters' device, else CPU).
        worker_timeout_s: a worker silent this long on one command is killed; its episode fails (no retry).
        batch_wait_s: longest a worker waiting for actions waits for other workers to join its policy batch;
            None adapts it to the measured duration of one policy call (0 never waits, ``inf`` always batches
            every worker that is not resetting).
        retry_errors: on a rerun, run again the episodes recorded with an ``error`` instead of returning their
            failed result; the new result is appended (the last line per key wins).
        retry_crashes: times an episode whose worker died is started again before it is recorded as failed.
        show_progress: tqdm bar with the running success rate.
        context: multiprocessing start method: None picks ``forkserver`` (with the simulator modules preloaded)
            where available, else ``spawn``. ``fork`` is refused: a forked GL/OpenMP state is not safe.
        worker_init: a picklable callable run once in every worker before its env is built (workers do not see
            what the parent registered at run time, e.g. a ``sim.envs.register_suite`` suite: register it here).
        train_init_states: ``(suite, task_id, init_state)`` of the training demos; None: not checked.
        on_train_overlap: ``"raise"`` (default) or ``"warn"`` when a spec starts from a training init state.
        instruction_source: the instruction a LIBERO task hands the policy: ``"bddl"`` (the BDDL ``:language``),
            ``"task_language"`` (LIBERO's ``task.language``, what LeRobot's and the RLDS LIBERO datasets carry) or
            ``"auto"`` (default): the one ``train_instructions`` follow, else ``"bddl"``
            (:mod:`lightning_vrob.sim.instructions`).
        train_instructions: the training data's instructions; when given, every evaluated LIBERO task's
            instruction (before a language shift) must be among them.
        on_instruction_mismatch: ``"raise"`` (default) or ``"warn"`` when one is not.
        policy_threads: torch's intra-op threads in this (the scheduling) process while the episodes run, restored
            afterwards. The policy's batches are as small as the worker count, and a parent thread pool competes
            with the env workers for the cores (on 2 cores with 2 workers torch's default of 2 threads made the
            same episodes ~1.14x slower: ``benchmarks/eval_overhead.py``). None (default): the cores the workers
            leave free, ``max(1, os.cpu_count() - num_workers)``; 0: leave torch's setting as it is.
        substitution_bank: the :class:`~lightning_vrob.sim.rollout.SubstitutionBank` the ``swap_<view>``
            conditions take their frames from (required when a spec has one).

    Raises:
        ValueError: a field out of range (the message names it and its value).
    """

    num_workers: int = 2
    results_path: str | os.PathLike | None = None
    image_size: int = 128
    action_horizon: int = DEFAULT_ACTION_HORIZON
    max_steps: int | None = None
    reset: str | None = None
    mesh_detail: int | str | None = None
    video_episodes: int = 0
    video_dir: str | os.PathLike | None = None
    video_fps: int = 20
    device: Any = None
    worker_timeout_s: float = 900.0
    batch_wait_s: float | None = None
    retry_errors: bool = False
    retry_crashes: int = 1
    show_progress: bool = False
    context: str | None = None
    worker_init: Callable[[], Any] | None = None
    train_init_states: Iterable[tuple[str, int, int]] | None = None
    on_train_overlap: str = "raise"
    policy_threads: int | None = None
    instruction_source: str = "auto"
    train_instructions: Collection[str] | None = None
    on_instruction_mismatch: str = "raise"
    substitution_bank: Any = None

    def __post_init__(self) -> None:
        _int_at_least("num_workers", self.num_workers, 1)
        _int_at_least("action_horizon", self.action_horizon, 1)
        _int_at_least("video_episodes", self.video_episodes, 0)
        _int_at_least("image_size", self.image_size, 8)
        _int_at_least("video_fps", self.video_fps, 1)
        _int_at_least("retry_crashes", self.retry_crashes, 0)
        if self.max_steps is not None:
            _int_at_least("max_steps", self.max_steps, 1)
        if self.policy_threads is not None:
            _int_at_least("policy_threads", self.policy_threads, 0)
        if self.batch_wait_s is not None and not self.batch_wait_s >= 0:
            raise ValueError(f"batch_wait_s: expected None or a number >= 0, got {self.batch_wait_s!r}")
        if not self.worker_timeout_s > 0:
            raise ValueError(f"worker_timeout_s: expected > 0, got {self.worker_timeout_s!r}")
        if self.context not in (None, "forkserver", "spawn"):
            raise ValueError(f"context: expected None, 'forkserver' or 'spawn', got {self.context!r}")
        if self.worker_init is not None and not callable(self.worker_init):
            raise ValueError(f"worker_init: expected None or a callable, got {type(self.worker_init).__name__}")
        if self.on_train_overlap not in ("raise", "warn"):
            raise ValueError(f"on_train_overlap: expected 'raise' or 'warn', got {self.on_train_overlap!r}")
        if self.video_episodes and self.video_dir is None and self.results_path is None:
            raise ValueError("video_dir: required when video_episodes > 0 and results_path is None")
        check_instruction_source(self.instruction_source)
        if self.on_instruction_mismatch not in ("raise", "warn"):
            raise ValueError(
                f"on_instruction_mismatch: expected 'raise' or 'warn', got {self.on_instruction_mismatch!r}"
            )
        if self.train_instructions is not None and (
            isinstance(self.train_instructions, str) or not all(isinstance(t, str) for t in self.train_instructions)
        ):
            raise ValueError("train_instructions: expected None or a collection of instruction strings")
        reset_env_kwargs(self.reset)  # raises on a bad value
        if self.substitution_bank is not None and not callable(getattr(self.substitution_bank, "frame", None)):
            raise ValueError(
                f"substitution_bank: expected a SubstitutionBank, got {type(self.substitution_bank).__name__}"
            )
        if self.mesh_detail is not None:
            from lightning_vrob.sim._lod import parse_mesh_detail

            parse_mesh_detail(self.mesh_detail)  # raises on a bad value

    @property
    def parent_threads(self) -> int:
        """torch threads of the scheduling process during a run (0: unchanged)."""
        if self.policy_threads is not None:
            return self.policy_threads
        return max(1, (os.cpu_count() or 1) - self.num_workers)

    @property
    def start_method(self) -> str:
        if self.context is not None:
            return self.context
        return "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return {
            "image_size": self.image_size,
            "action_horizon": self.action_horizon,
            "max_steps": self.max_steps,
            "reset": self.reset,
            "mesh_detail": self.mesh_detail,
        }

    def check_instructions(
        self, specs: Iterable[Any], *, what: str = "run_episodes", flag: str = "on_instruction_mismatch"
    ) -> str:
        """The instruction convention the episodes run with, after checking them against ``train_instructions``.

        Only LIBERO suites' tasks are looked up (their names and BDDL instructions, no env is built); a run that
        sets neither ``train_instructions`` nor a convention other than ``"bddl"`` looks nothing up.
        """
        if self.train_instructions is None and self.instruction_source in ("auto", "bddl"):
            return "bddl"
        from lightning_vrob.conditions import ALL_LIBERO_SUITES
        from lightning_vrob.sim.instructions import check_instructions, resolve_instruction_source, task_instruction
        from lightning_vrob.sim.tasks import libero_task_info

        tasks = {(s.suite, s.task_id): None for s in specs if s.suite in ALL_LIBERO_SUITES}
        infos = {k: libero_task_info(*k) for k in tasks}
        source = resolve_instruction_source(
            self.instruction_source, self.train_instructions, [(i.name, i.instruction) for i in infos.values()]
        )
        if self.train_instructions is not None:
            evaluated = {k: task_instruction(i.name, i.instruction, source) for k, i in infos.items()}
            check_instructions(
                evaluated,
                self.train_instructions,
                self.on_instruction_mismatch,
                what=what,
                flag=flag,
            )
        return source

    def check_substitutions(self, specs: Iterable[Any]) -> None:
        """Every ``swap_<view>`` episode has a substitute: a bank is given and holds another task's demo.

        Raises:
            ValueError: a ``swap_<view>`` spec without ``substitution_bank``, or one the bank has no substitute for.
        """
        from lightning_vrob.conditions import parse_condition

        swaps = [s for s in specs if parse_condition(s.condition).kind == "swap"]
        if swaps and self.substitution_bank is None:
            raise ValueError(
                f"substitution_bank: condition {swaps[0].condition!r} replaces a view by another task's demo frame; "
                "give a SubstitutionBank (e.g. SubstitutionBank.from_dataset(<training dataset>))"
            )
        for s in swaps:
            self.substitution_bank.choose(s)  # raises naming the task without a substitute
