r"""
Closed-loop evaluation
======================

:class:`ClosedLoopEvalCallback` rolls the policy out in simulation during validation, on a fixed episode
plan (suites x tasks x init states x conditions), and logs success rates, the collapse index and the
reliance regime through ``pl_module.log`` (so ``ModelCheckpoint`` and ``EarlyStopping`` can monitor them).

Conditions are the public names of :mod:`lightning_vrob.conditions`: ``clean``, the seven env shifts
(``camera robot language light background noise layout``) and the view interventions
(``blackout_<view>``, ``gray_<view>``, ``blur_<view>_<s>``) that the rollout runner applies to the policy's
observation only.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from typing_extensions import override

from lightning_vrob._checks import is_int, is_real
from lightning_vrob.callbacks import _closed_loop_files as files
from lightning_vrob.callbacks._closed_loop_files import accepted_kwargs
from lightning_vrob.callbacks._common import NamedCallback, warn_if_metrics_collide
from lightning_vrob.callbacks._episode_plan import (
    DEFAULT_CONDITIONS,
    build_episode_plan,
    official_variant_plan,
    substitution_bank_for,
)
from lightning_vrob.conditions import LIBERO_SUITES, SHIFT_AXES
from lightning_vrob.metrics import (
    DEFAULT_SUFFICIENT_RATIO,
    EpisodeRecord,
    EvalPoint,
    EvalSummary,
    SuccessStat,
    summarize_evaluation,
)

Runner = Callable[..., Sequence[Any]]


def _episode_key(obj: Any) -> tuple[Any, ...]:
    from lightning_vrob.sim.rollout import episode_key

    return episode_key(obj)


class ClosedLoopEvalCallback(NamedCallback):
    r"""Roll the policy out on an episode plan during validation and log success, collapse index and regime.

    At the end of a selected validation epoch (never during sanity checking) every rank runs its shard of
    the plan (``plan[global_rank::world_size]``) through ``runner`` with the LightningModule as the policy
    (it must implement ``predict_action_chunk(views, instruction, proprio=None)``). Per-``(condition, suite)``
    counts of successes, episodes and crashes are summed over ranks with one
    ``trainer.strategy.reduce(..., reduce_op="sum")`` (exact: they are counts; a mean of per-rank rates
    would weigh unequal shards wrongly), then logged on every rank (identical values), all computed by
    :func:`lightning_vrob.metrics.success_stats`:

    - ``val/rollout/<condition>/success`` with ``.../success_lo``, ``.../success_hi`` (95 % Wilson interval) and
      ``.../n`` (completed episodes): pooled over suites, and ``val/rollout/<condition>/<suite>/...`` per suite
      (``log_per_suite``);
    - ``val/rollout/shift_total/success`` (and its interval and n): pooled over every rollout of the env-shift
      conditions in the plan (the paper's LIBERO-Plus "Total", not an average of the axes), when it has any;
    - ``val/rollout/liberoplus_<axis>/success`` and ``val/rollout/liberoplus_total/success``: the same on
      LIBERO-Plus's official variants (episodes with a ``variant``), apart from the runtime shifts;
    - ``val/view/collapse_index`` with ``val/view/collapse_index_lo`` / ``_hi`` (95 % paired bootstrap over
      episodes, :func:`~lightning_vrob.metrics.collapse_index_interval`) and ``val/view/regime`` (numeric code:
      0 both_needed, 1 wrist_dominant, 2 third_dominant, 3 either_sufficient; the name is printed and saved)
      when the plan has ``clean``, ``blackout_third`` and ``blackout_wrist``;
    - ``val/rollout/crashed``: number of crashed episodes.

    With ``name`` every key has the name after its first two parts (``val/rollout/<name>/clean/success``,
    ``val/view/<name>/collapse_index``, ...), so several evaluators in one Trainer log apart.

    An evaluation never logs a number it did not measure. A rate counts *completed* episodes only: an episode
    recorded with an ``error`` (a policy error, a worker that died twice or hung, a runner that raised) is
    crashed, reported with a warning and in ``val/rollout/crashed``, and never aborts training; a condition
    with no completed episode logs NaN (with a warning), never 0.

    Files, on global rank zero, under ``dirpath`` (default ``<trainer.log_dir>/closed_loop``), one folder
    ``epoch=E-step=S`` per evaluation: ``episodes.jsonl`` (one :class:`~lightning_vrob.metrics.EpisodeRecord` per
    planned episode, in plan order, crashed ones included; each rank appends its records to a progress log as
    episodes finish and the logs are merged at the end, no record ever rewritten), ``summary.json``
    (:meth:`~lightning_vrob.metrics.EvalSummary.to_json`: rates, intervals, counts, collapse index, regime name),
    ``reliance_map.png``, MP4 videos of the first ``video_episodes`` episodes per condition (rank zero's shard,
    side-by-side views) under ``videos/``; and ``curves.png`` (success per condition against the step,
    over all evaluations so far). Videos go to every logger with ``log_video`` (``WandbLogger``), the two
    pictures to ``TensorBoardLogger`` (``add_image``) and loggers with ``log_image`` (``WandbLogger``).
    An interrupted evaluation (Ctrl-C, a killed job) is finished in the same folder by the next evaluation at
    that epoch and step (e.g. after resuming from a checkpoint): the recorded episodes are kept, not rerun.

    Args:
        suites: suites of the plan.
        task_ids: task ids (all suites) or ``suite -> task ids``.
        init_states: the first ``n`` init states per task, or explicit indices (paper: 50 per task). Use
            init states the policy did not train on (see ``train_overlap``).
        conditions: condition names (see the module docstring).
        specs: an explicit plan (``EpisodeSpec`` objects, or mappings of their fields) instead of the product above.
        official_variants: also LIBERO-Plus's official variants of ``suites`` x ``task_ids`` (the trained tasks), one
            episode each (the benchmark's protocol): ``"all"`` (every runnable one) or ``N`` (a seeded subsample of at
            most N per axis and suite, the same at every evaluation); conditions ``liberoplus_<axis>`` (``conditions``
            may then be empty); ran and skipped ones in :attr:`official_plan` and each folder's ``plan.json``. A
            variant starts from init state 0 of its task (layout ones from their own files): see ``train_overlap``.
        official_axes: the axes of ``official_variants`` (default all seven).
        substitution_bank: where ``swap_<view>`` episodes take another task's demo frame from
            (:class:`~lightning_vrob.sim.rollout.SubstitutionBank`); None: built at ``setup`` from the datamodule's
            training set, two demos per task drawn with ``seed`` (the same at every evaluation). Its
            :meth:`~lightning_vrob.sim.rollout.SubstitutionBank.describe` goes to each folder's ``substitution.json``.
        every_n_epochs: evaluate at validations of epochs with ``(epoch + 1) % every_n_epochs == 0`` (once per
            epoch). Give ``None`` to use ``every_n_steps`` alone.
        every_n_steps: evaluate at the first validation after each multiple of ``every_n_steps`` optimiser
            steps (combine with ``Trainer(val_check_interval=...)``). Exclusive with ``every_n_epochs``.
        runner: ``runner(policy, specs, **kwargs) -> list[EpisodeResult]`` (or dicts of its fields: at least
            ``success``, or an ``error``; a result without them is recorded as crashed, the message naming the field);
            None: :func:`lightning_vrob.sim.rollout.run_episodes`. Keyword arguments it does not accept are not passed.
        runner_kwargs: extra keyword arguments for the runner (e.g. env settings).
        num_workers: parallel env workers per rank (passed to the runner).
        video_episodes: MP4 videos of the first ``K`` episodes per condition (0: none).
        seed: base seed of the plan's episode seeds.
        severity: shift severity for every spec (None: the runner's default).
        sufficient_ratio: threshold of :func:`lightning_vrob.metrics.regime`.
        dirpath: output folder (None: ``<trainer.log_dir>/closed_loop``).
        log_per_suite: also log per-suite success rates.
        progress_bar: show a progress bar over the episodes (rank zero).
        plots: write the PNG reliance map and curves.
        carry_forward: at validations without an evaluation, put the last evaluation's values into
            ``trainer.callback_metrics`` (not the loggers), so a ``ModelCheckpoint``/``EarlyStopping``
            monitoring them always finds its key (Lightning raises otherwise) while logged curves hold only real
            evaluations; the first validation of a fit then always evaluates.
        train_overlap: at ``setup``, when the datamodule has ``train_init_states`` (``(suite, task_id,
            init_state)`` of the training demos), an evaluated episode starting from one of them raises
            (``"raise"``) or warns (``"warn"``).
        mesh_detail: render detail of the evaluation's frames: ``"full"`` (default; meshes as authored, what
            LIBERO's and LeRobot's datasets were rendered at) or a face budget per visual mesh (``SimEnv``), passed
            to the runner. Part of the protocol: evaluate at the detail the training frames were rendered at.
        render_detail_check: at ``setup``, when the datamodule has ``render_details`` (the details its training
            frames were rendered at), a mismatch with ``mesh_detail`` raises (``"raise"``) or warns (``"warn"``).
        instruction_source: the instruction a LIBERO task hands the policy: ``"bddl"`` (the BDDL ``:language``, this
            library's demos), ``"task_language"`` (LIBERO's ``task.language``, LeRobot's and the RLDS datasets') or
            ``"auto"`` (default): at ``setup``, the one the datamodule's ``train_instructions`` follow, else
            ``"bddl"`` (:mod:`lightning_vrob.sim.instructions`). Passed to the runner when it is not ``"bddl"``.
        instruction_check: at ``setup``, when the datamodule has ``train_instructions``, an evaluated LIBERO task
            whose instruction (before a language shift) the training data never had raises (``"raise"``, naming the
            nearest training instruction) or warns (``"warn"``).
        name: tells several evaluators in one Trainer apart: their metrics are logged under it (see above) and it is
            part of the checkpoint key. The key is the plan, the schedule and the name, not ``dirpath``: a resumed run
            whose folder moved keeps its curve points.

    Raises:
        ValueError: an argument is out of range or malformed (the message names it and its value); at ``setup``,
            an evaluated episode was a training episode (with ``train_overlap="raise"``), or the training frames
            were rendered at another mesh detail (with ``render_detail_check="raise"``).
        AttributeError: at ``setup``, the LightningModule has no ``predict_action_chunk``.
        ModuleNotFoundError: at ``setup``, the default runner's simulator stack (the ``sim`` extra) is missing.

    Example:
        >>> import lightning as L, torch
        >>> def runner(policy, specs, **kw):  # a fake simulator: succeeds unless the wrist view is blacked out
        ...     return [{"suite": s.suite, "condition": s.condition, "success": s.condition != "blackout_wrist"}
        ...             for s in specs]
        >>> cb = ClosedLoopEvalCallback(["libero_object"], [0, 1], 2, runner=runner, plots=False,
        ...                             progress_bar=False)
        >>> class Policy(L.LightningModule):
        ...     def __init__(self):
        ...         super().__init__(); self.w = torch.nn.Parameter(torch.zeros(1))
        ...     def predict_action_chunk(self, views, instruction, proprio=None):
        ...         return torch.zeros(len(instruction), 8, 7)
        ...     def validation_step(self, batch, batch_idx):
        ...         pass
        >>> import tempfile
        >>> trainer = L.Trainer(callbacks=[cb], logger=False, enable_progress_bar=False, enable_model_summary=False,
        ...                     default_root_dir=tempfile.mkdtemp())
        >>> _ = trainer.validate(Policy(), torch.utils.data.DataLoader([0]), verbose=False)
        >>> float(trainer.callback_metrics["val/view/collapse_index"]), cb.last.regime, cb.last.rates["clean"]
        (1.0, 'wrist_dominant', 1.0)
    """

    metrics_root = "val/rollout"

    def __init__(
        self,
        suites: Sequence[str] = LIBERO_SUITES,
        task_ids: Sequence[int] | Mapping[str, Sequence[int]] = tuple(range(10)),
        init_states: int | Sequence[int] = 1,
        conditions: Sequence[str] = DEFAULT_CONDITIONS,
        *,
        specs: Sequence[Any] | None = None,
        official_variants: int | str | None = None,
        official_axes: Sequence[str] = SHIFT_AXES,
        substitution_bank: Any = None,
        every_n_epochs: int | None = 1,
        every_n_steps: int | None = None,
        runner: Runner | None = None,
        runner_kwargs: Mapping[str, Any] | None = None,
        num_workers: int = 1,
        video_episodes: int = 1,
        seed: int = 0,
        severity: int | None = None,
        sufficient_ratio: float = DEFAULT_SUFFICIENT_RATIO,
        dirpath: str | Path | None = None,
        log_per_suite: bool = True,
        progress_bar: bool = True,
        plots: bool = True,
        carry_forward: bool = True,
        train_overlap: str = "raise",
        mesh_detail: int | str | None = "full",
        render_detail_check: str = "raise",
        instruction_source: str = "auto",
        instruction_check: str = "raise",
        name: str | None = None,
    ) -> None:
        super().__init__(name)
        if every_n_epochs is not None and every_n_steps is not None:
            raise ValueError(
                f"every_n_steps: give either every_n_epochs or every_n_steps, got every_n_epochs={every_n_epochs!r} "
                f"and every_n_steps={every_n_steps!r} (set every_n_epochs=None)"
            )
        if every_n_epochs is None and every_n_steps is None:
            raise ValueError("every_n_epochs: expected an int >= 1 when every_n_steps is None, got None")
        for name, v in (("every_n_epochs", every_n_epochs), ("every_n_steps", every_n_steps)):
            if v is not None and not is_int(v, 1):
                raise ValueError(f"{name}: expected None or an int >= 1, got {v!r}")
        if not is_int(num_workers, 1):
            raise ValueError(f"num_workers: expected an int >= 1, got {num_workers!r}")
        if not is_int(video_episodes, 0):
            raise ValueError(f"video_episodes: expected an int >= 0, got {video_episodes!r}")
        if not is_int(seed, 0):
            raise ValueError(f"seed: expected an int >= 0, got {seed!r}")
        if not is_real(sufficient_ratio, 0, 1, lo_open=True):
            raise ValueError(f"sufficient_ratio: expected a number in (0, 1], got {sufficient_ratio!r}")
        if runner is not None and not callable(runner):
            raise ValueError(
                f"runner: expected a callable runner(policy, specs, **kwargs), got {type(runner).__name__}"
            )
        if runner_kwargs is not None and not isinstance(runner_kwargs, Mapping):
            raise ValueError(f"runner_kwargs: expected a mapping, got {type(runner_kwargs).__name__}")
        if train_overlap not in ("raise", "warn"):
            raise ValueError(f"train_overlap: expected 'raise' or 'warn', got {train_overlap!r}")
        if render_detail_check not in ("raise", "warn"):
            raise ValueError(f"render_detail_check: expected 'raise' or 'warn', got {render_detail_check!r}")
        if instruction_check not in ("raise", "warn"):
            raise ValueError(f"instruction_check: expected 'raise' or 'warn', got {instruction_check!r}")
        from lightning_vrob.sim.instructions import check_instruction_source

        self._instruction_source = check_instruction_source(instruction_source)
        self._instruction_check = instruction_check
        self._resolved_source = "bddl" if instruction_source == "auto" else instruction_source
        if runner_kwargs is not None and "mesh_detail" in runner_kwargs:
            raise ValueError(
                "runner_kwargs: 'mesh_detail' is an argument of ClosedLoopEvalCallback, not a runner kwarg"
            )
        from lightning_vrob.sim._lod import mesh_detail_tag, parse_mesh_detail

        self._mesh_detail = parse_mesh_detail(mesh_detail)
        self._detail_tag = mesh_detail_tag(mesh_detail)
        if specs is not None:
            specs = list(specs)
            if not specs:
                raise ValueError("specs: expected a non-empty sequence of EpisodeSpec, got an empty one")
            from lightning_vrob.sim.rollout import EpisodeSpec

            self._plan = [s if not isinstance(s, Mapping) else EpisodeSpec.from_dict(s, where=f"specs[{i}]")
                          for i, s in enumerate(specs)]  # fmt: skip
            for i, s in enumerate(self._plan):
                if not isinstance(s, EpisodeSpec):
                    raise ValueError(f"specs[{i}]: expected an EpisodeSpec (or a mapping of its fields), got {s!r}")
        elif official_variants is None or (conditions and not isinstance(conditions, str)):
            self._plan = build_episode_plan(suites, task_ids, init_states, conditions, seed=seed, severity=severity)
        else:
            self._plan = []
        self.official_plan: dict[str, Any] | None = None
        """With ``official_variants``: the variants run per axis, those available and the skipped ones by reason."""
        if official_variants is not None:
            variant_specs, self.official_plan = official_variant_plan(
                suites, task_ids, official_variants, official_axes, seed=seed
            )
            if not variant_specs:
                raise ValueError(
                    f"official_variants: no runnable LIBERO-Plus variant of suites {list(suites)} and task_ids "
                    f"{task_ids!r} on axes {list(official_axes)}; skipped: {self.official_plan['skipped']}"
                )
            self._plan += variant_specs
        self._keys = [_episode_key(s) for s in self._plan]
        # the render detail defines the evaluation too: a folder of another detail's records is never resumed (the
        # full detail adds nothing, so folders and checkpoints written before the option existed still match)
        detail_key = [] if self._mesh_detail is None else [("mesh_detail", self._detail_tag)]
        self._plan_hash = files.plan_hash(self._keys + detail_key)
        self._conditions = list(dict.fromkeys(s.condition for s in self._plan))
        self._suites = list(dict.fromkeys(s.suite for s in self._plan))
        self._every_n_epochs = every_n_epochs
        self._every_n_steps = every_n_steps
        self._bank, self._seed = substitution_bank, seed
        self._runner = runner
        self._runner_kwargs = dict(runner_kwargs or {})
        self._num_workers = num_workers
        self._video_episodes = video_episodes
        self._sufficient_ratio = float(sufficient_ratio)
        self._dirpath = None if dirpath is None else Path(dirpath)
        self._log_per_suite = bool(log_per_suite)
        self._progress_bar = bool(progress_bar)
        self._plots = bool(plots)
        self._carry_forward = bool(carry_forward)
        self._train_overlap = train_overlap
        self._render_detail_check = render_detail_check
        self._last_logged: dict[str, float] = {}
        self._last_epoch = -1
        self._last_bucket = 0
        self.history: list[EvalPoint] = []
        """One :class:`~lightning_vrob.metrics.EvalPoint` per evaluation (step, epoch, pooled rates, intervals, n,
        collapse index and its interval, regime); saved in checkpoints and drawn in ``curves.png``."""
        self.last: EvalSummary | None = None
        """The last evaluation's :class:`~lightning_vrob.metrics.EvalSummary` (what ``summary.json`` holds)."""

    @property
    def plan(self) -> list[Any]:
        """The episode plan (a copy)."""
        return list(self._plan)

    @property
    def view_prefix(self) -> str:
        """``val/view`` or ``val/view/<name>``: the prefix of the collapse index, regime and reliance map."""
        return "val/view" if self._name is None else f"val/view/{self._name}"

    def _metric(self, cond: str, suite: str | None, what: str) -> str:
        """``<metrics_prefix>/<cond>[/<suite>]/<what>`` for what in success, success_lo, success_hi, n."""
        return "/".join([self.metrics_prefix, cond, *([suite] if suite else []), what])

    @override
    def _state_key_arguments(self) -> dict[str, Any]:
        # what defines the evaluation (a cheap frequent plan and a full rare one differ), not where it is written
        return dict(plan=self._plan_hash, every_n_epochs=self._every_n_epochs, every_n_steps=self._every_n_steps)

    # --------------------------------------------------------------------------------------- hooks
    @override
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage not in ("fit", "validate"):
            return
        warn_if_metrics_collide(trainer, self)
        if not callable(getattr(pl_module, "predict_action_chunk", None)):
            raise AttributeError(
                f"{type(pl_module).__name__} has no predict_action_chunk(views, instruction, proprio=None): "
                "ClosedLoopEvalCallback needs the policy protocol"
            )
        if self._mesh_detail is not None:
            self._require_runner_kwarg("mesh_detail", repr(self._detail_tag))
        if self._runner is None:  # fail now, not as a crashed evaluation after the first training epoch
            from lightning_vrob.sim.rollout import check_sim_stack

            check_sim_stack("ClosedLoopEvalCallback's default runner (lightning_vrob.sim.rollout.run_episodes)")
        datamodule = getattr(trainer, "datamodule", None)
        train = getattr(datamodule, "train_init_states", None) if datamodule is not None else None
        if train is not None:
            from lightning_vrob.sim.rollout import check_train_overlap

            check_train_overlap(
                self._plan, train, self._train_overlap, what="ClosedLoopEvalCallback", flag="train_overlap"
            )
        details = getattr(datamodule, "render_details", None) if datamodule is not None else None
        if details is not None:
            from lightning_vrob.sim.rollout import check_render_detail

            check_render_detail(details, self._detail_tag, self._render_detail_check, flag="render_detail_check")
        self._check_instructions(datamodule)
        self._bank = substitution_bank_for(self._plan, self._bank, datamodule, self._seed)
        if self._bank is not None:
            self._require_runner_kwarg("substitution_bank", "a swap_<view> condition")

    def _require_runner_kwarg(self, kwarg: str, what: str) -> None:
        names, var_kw = accepted_kwargs(self._resolve_runner())
        if not var_kw and kwarg not in names:
            runner = getattr(self._runner, "__name__", type(self._runner).__name__)
            raise ValueError(f"{kwarg}: {what} needs a runner that accepts {kwarg}=...; {runner} does not")

    def _check_instructions(self, datamodule: Any) -> None:
        """Resolve the instruction convention and check the plan's instructions against the training data's."""
        train = getattr(datamodule, "train_instructions", None) if datamodule is not None else None
        if train is None and self._instruction_source in ("auto", "bddl"):
            self._resolved_source = "bddl"
            return
        from lightning_vrob.sim.rollout import RolloutOptions

        options = RolloutOptions(
            instruction_source=self._instruction_source, train_instructions=train,
            on_instruction_mismatch=self._instruction_check,
        )  # fmt: skip
        self._resolved_source = options.check_instructions(self._plan, what="ClosedLoopEvalCallback",
                                                           flag="instruction_check")  # fmt: skip
        if self._resolved_source != "bddl":
            self._require_runner_kwarg("instruction_source", repr(self._resolved_source))

    def _due(self, trainer: L.Trainer) -> bool:
        if trainer.sanity_checking:
            return False
        if trainer.state.fn != "fit":
            return True
        if self._carry_forward and not self._last_logged:
            # the first validation of a fit evaluates, so monitors of the rollout metrics always find a value
            self._last_epoch = trainer.current_epoch
            if self._every_n_steps is not None:
                self._last_bucket = max(self._last_bucket, trainer.global_step // self._every_n_steps)
            return True
        if self._every_n_steps is not None:
            bucket = trainer.global_step // self._every_n_steps
            if bucket > self._last_bucket:
                self._last_bucket = bucket
                return True
            return False
        assert self._every_n_epochs is not None
        epoch = trainer.current_epoch
        if (epoch + 1) % self._every_n_epochs == 0 and epoch != self._last_epoch:
            self._last_epoch = epoch
            return True
        return False

    @override
    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._due(trainer):
            self.evaluate(trainer, pl_module)
        elif self._carry_forward and self._last_logged and not trainer.sanity_checking:
            # into trainer.callback_metrics only: ModelCheckpoint/EarlyStopping (which read it in
            # on_validation_end) see the latest evaluation, the loggers' curves hold only real evaluations.
            # (pl_module.log(..., logger=False) cannot be used: Lightning forbids changing a key's arguments.)
            metrics = trainer.callback_metrics
            for name, value in self._last_logged.items():
                metrics.setdefault(name, torch.tensor(value))

    # --------------------------------------------------------------------------------------- evaluation
    def _resolve_runner(self) -> Runner:
        if self._runner is not None:
            return self._runner
        from lightning_vrob.sim.rollout import run_episodes

        return run_episodes

    def _out_dir(self, trainer: L.Trainer) -> Path:
        if self._dirpath is not None:
            return self._dirpath
        base = trainer.log_dir or trainer.default_root_dir  # log_dir broadcasts: called on every rank
        return Path(base) / "closed_loop"

    def _open_eval_dir(self, trainer: L.Trainer, epoch: int, step: int) -> tuple[Path, dict[int, EpisodeRecord]]:
        """This evaluation's folder (an unfinished one of the same plan is resumed) and the records already in it,
        chosen and read on rank zero and broadcast."""
        payload = None
        if trainer.is_global_zero:
            path, resumed = files.open_eval_dir(
                self._out_dir(trainer), f"epoch={epoch}-step={step}", self._plan_hash, len(self._plan)
            )
            done = files.done_records(path, self._keys, _episode_key) if resumed else {}
            if resumed:
                rank_zero_info(f"ClosedLoopEvalCallback: resuming {path} ({len(done)}/{len(self._plan)} episodes done)")
            payload = (str(path), done)
        path_s, done = trainer.strategy.broadcast(payload)
        return Path(path_s), done

    def _run_shard(
        self, trainer: L.Trainer, pl_module: L.LightningModule, todo: list[int], eval_dir: Path, step: int
    ) -> dict[int, EpisodeRecord]:
        """Run the plan indices ``todo``; each record is appended to this rank's progress log as it finishes."""
        runner = self._resolve_runner()
        names, var_kw = accepted_kwargs(runner)
        rank_zero = trainer.is_global_zero
        specs = [self._plan[i] for i in todo]
        index_of = {self._keys[i]: i for i in todo}
        log = _progress_log(eval_dir, trainer.global_rank)
        records: dict[int, EpisodeRecord] = {}
        epoch = int(trainer.current_epoch)

        def record(i: int, res: Any) -> EpisodeRecord:
            if i not in records:
                records[i] = self._record(i, res, step, epoch)
                log.append_line(records[i].to_json())
            return records[i]

        bar = None
        if self._progress_bar and rank_zero:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(specs), desc="closed-loop eval", unit="episode", leave=False, dynamic_ncols=True)
        n_ok = [0, 0]

        def on_result(result: Any) -> None:
            try:  # matched to the plan by its episode key; one the key does not match is recorded after the run
                i = index_of.get(_episode_key(EpisodeRecord.coerce(result)))
            except (TypeError, ValueError):
                i = None
            rec = record(i, result) if i is not None else None
            if bar is not None:
                n_ok[0] += int(rec is not None and rec.success)
                n_ok[1] += 1
                bar.update(1)
                bar.set_postfix(success=f"{n_ok[0] / n_ok[1]:.2f}")

        kwargs: dict[str, Any] = {
            "num_workers": self._num_workers,
            "video_dir": eval_dir / "videos" if rank_zero and self._video_episodes > 0 else None,
            "video_episodes": self._video_episodes if rank_zero else 0,
            "on_result": on_result,
        }
        if self._mesh_detail is not None:  # only a reduced detail needs the runner to know it
            kwargs["mesh_detail"] = self._mesh_detail
        if self._resolved_source != "bddl":  # nor does the BDDL instruction, every runner's default
            kwargs["instruction_source"] = self._resolved_source
        if self._bank is not None:
            kwargs["substitution_bank"] = self._bank
        kwargs.update(self._runner_kwargs)
        kwargs = {k: v for k, v in kwargs.items() if var_kw or k in names}
        results: list[Any]
        try:
            results = list(runner(pl_module, specs, **kwargs)) if specs else []
        except Exception as err:  # noqa: BLE001 - a broken rollout must never abort training
            rank_zero_warn(
                f"ClosedLoopEvalCallback: the runner raised {type(err).__name__}: {err}; the "
                f"{len(specs) - len(records)} episodes of rank {trainer.global_rank}'s shard without a result are "
                "recorded as crashed"
            )
            results = [{"success": False, "error": f"runner raised {type(err).__name__}: {err}"}] * len(specs)
        finally:
            if bar is not None:
                bar.close()
        if len(results) != len(specs):
            rank_zero_warn(
                f"ClosedLoopEvalCallback: the runner returned {len(results)} results for {len(specs)} episodes; "
                "missing episodes are recorded as crashed"
            )
            results = results[: len(specs)]
            results += [{"success": False, "error": "no result returned by the runner"}] * (len(specs) - len(results))
        for i, res in zip(todo, results, strict=True):
            record(i, res)  # episodes the runner did not report through on_result
        return records

    def _record(self, i: int, res: Any, step: int, epoch: int) -> EpisodeRecord:
        """The record of plan episode ``i`` (the plan says what was evaluated); a result that is no episode result
        (no ``success`` and no ``error``, a malformed field) is recorded as crashed, with the reason."""
        context = dict(plan_index=i, global_step=step, epoch=epoch)
        try:
            return EpisodeRecord.from_result(res, self._plan[i], where=f"runner result of plan[{i}]", **context)
        except (TypeError, ValueError) as err:
            return EpisodeRecord.from_result({"success": False, "error": str(err)}, self._plan[i], **context)

    def evaluate(self, trainer: L.Trainer, pl_module: L.LightningModule) -> EvalSummary:
        """Run the plan now (every rank its shard), log the metrics, write the files; returns the summary.

        Episodes already recorded in this evaluation's folder (an interrupted evaluation) are not run again.
        """
        t0 = time.perf_counter()
        world, rank = max(int(trainer.world_size), 1), int(trainer.global_rank)
        step, epoch = int(trainer.global_step), int(trainer.current_epoch)
        eval_dir, done = self._open_eval_dir(trainer, epoch, step)
        index = list(range(rank, len(self._plan), world))
        new = self._run_shard(trainer, pl_module, [i for i in index if i not in done], eval_dir, step)
        records = [done[i] if i in done else new[i] for i in index]

        # ---- reduce counts (successes, episodes, crashed) per (condition, suite)
        keys = [(c, s) for c in self._conditions for s in self._suites]
        pos = {k: j for j, k in enumerate(keys)}
        counts = torch.zeros(len(keys), 3, dtype=torch.float64)
        for rec in records:
            j = pos[(rec.condition, rec.suite)]
            counts[j] += torch.tensor([float(rec.success), 1.0, float(rec.crashed)], dtype=torch.float64)
        dev = pl_module.device
        counts = counts.to(dev, torch.float64 if dev.type != "mps" else torch.float32)
        counts = trainer.strategy.reduce(counts, reduce_op="sum").double().cpu()
        cells = {k: tuple(int(round(x)) for x in row) for k, row in zip(keys, counts.tolist(), strict=True) if row[1]}
        all_records = files.gather_records(records, world)  # every rank: the paired interval needs all episodes

        summary = summarize_evaluation(
            cells, all_records, conditions=self._conditions, sufficient_ratio=self._sufficient_ratio
        )
        summary = dataclasses.replace(summary, step=step, epoch=epoch, mesh_detail=self._detail_tag)
        self._log(pl_module, summary, sync=world > 1)
        summary = dataclasses.replace(summary, seconds=time.perf_counter() - t0)
        self.history.append(summary.point())
        if trainer.is_global_zero:
            self._write(trainer, eval_dir, summary, all_records)
        self.last = summary
        self._report(summary, all_records, eval_dir, step)
        return summary

    def _log(self, pl_module: L.LightningModule, summary: EvalSummary, sync: bool) -> None:
        logged: dict[str, float] = {}

        def log(name: str, value: float) -> None:
            logged[name] = float(value)
            pl_module.log(name, float(value), on_step=False, on_epoch=True, sync_dist=sync, batch_size=1)

        def log_rate(cond: str, suite: str | None, st: SuccessStat) -> None:
            # NaN (never 0) when nothing completed: a monitor keeps its key, the plots show a gap
            log(self._metric(cond, suite, "success"), st.rate)
            log(self._metric(cond, suite, "success_lo"), st.lo)
            log(self._metric(cond, suite, "success_hi"), st.hi)
            log(self._metric(cond, suite, "n"), st.completed)

        for cond, st in summary.stats.items():
            log_rate(cond, None, st)
            if self._log_per_suite:
                for suite, per_suite in summary.suite_stats[cond].items():
                    log_rate(cond, suite, per_suite)
        if summary.shift_total is not None:
            log_rate("shift_total", None, summary.shift_total)
        if summary.liberoplus_total is not None:
            log_rate("liberoplus_total", None, summary.liberoplus_total)
        log(f"{self.metrics_prefix}/crashed", summary.crashed)
        if summary.collapse_index is not None and summary.regime_code is not None:
            log(f"{self.view_prefix}/collapse_index", summary.collapse_index)
            if summary.collapse_index_interval is not None:
                log(f"{self.view_prefix}/collapse_index_lo", summary.collapse_index_interval[0])
                log(f"{self.view_prefix}/collapse_index_hi", summary.collapse_index_interval[1])
            log(f"{self.view_prefix}/regime", summary.regime_code)
        self._last_logged = logged

    def _report(self, summary: EvalSummary, records: list[EpisodeRecord], eval_dir: Path, step: int) -> None:
        crashed = [r for r in records if r.crashed]
        if crashed:
            errs = "; ".join(
                f"{r.condition}/{r.suite}/task {r.task_id}/init {r.init_state}: {r.error}" for r in crashed[:3]
            )
            rank_zero_warn(
                f"ClosedLoopEvalCallback: {summary.crashed} episode(s) crashed and are left out of the "
                f"success rates (first: {errs}); see {eval_dir / 'episodes.jsonl'}"
            )
        if summary.no_completed:
            rank_zero_warn(
                f"ClosedLoopEvalCallback: no completed episode for {summary.no_completed}: their success is "
                "logged as NaN (not measured)"
            )
        msg = ", ".join(f"{c} {st.rate:.3f} (n={st.completed})" for c, st in summary.stats.items())
        extra = (
            f"; collapse index {summary.collapse_index:+.3f}, regime {summary.regime}"
            if summary.collapse_index is not None
            else ""
        )
        rank_zero_info(f"ClosedLoopEvalCallback: step {step}: {msg}{extra} ({summary.seconds or 0.0:.1f}s)")

    def _write(self, trainer: L.Trainer, eval_dir: Path, summary: EvalSummary, records: list[EpisodeRecord]) -> None:
        files.write_records(eval_dir, records)
        if self.official_plan is not None:
            files.write_json(eval_dir / "plan.json", self.official_plan)
        if self._bank is not None:
            files.write_json(eval_dir / "substitution.json", self._bank.describe())
        files.write_summary(eval_dir, summary)  # last: marks the evaluation finished
        images: dict[str, Path] = {}
        if self._plots:
            from lightning_vrob.plots import plot_curves, plot_reliance_map

            try:
                images[f"{self.view_prefix}/reliance_map"] = plot_reliance_map(
                    summary.rates,
                    eval_dir / "reliance_map.png",
                    title=f"step {summary.step}",
                    sufficient_ratio=self._sufficient_ratio,
                    regime=summary.regime,
                    intervals=summary.intervals,
                )
            except ValueError:
                pass  # no corruption pair in the plan (or none measured): nothing to map
            images[f"{self.metrics_prefix}/curves"] = plot_curves(
                self.history, eval_dir.parent / "curves.png", title="closed-loop success"
            )
        step = int(summary.step or 0)
        files.log_images(trainer.loggers, images, step)
        files.log_videos(trainer.loggers, records, self._video_episodes, step, prefix=self.metrics_prefix)

    # --------------------------------------------------------------------------------------- state
    @override
    def state_dict(self) -> dict[str, Any]:
        return {
            "history": [h.to_dict() for h in self.history],
            "last_epoch": self._last_epoch,
            "last_bucket": self._last_bucket,
            "last_logged": dict(self._last_logged),
        }

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        # history entries are dicts in every checkpoint (EvalPoint.to_dict), read with defaults
        self.history = [EvalPoint.from_dict(h) for h in state_dict.get("history", [])]
        self._last_epoch = int(state_dict.get("last_epoch", -1))
        self._last_bucket = int(state_dict.get("last_bucket", 0))
        self._last_logged = {str(k): float(v) for k, v in state_dict.get("last_logged", {}).items()}


def _progress_log(eval_dir: Path, rank: int) -> Any:
    from lightning_vrob.sim.rollout import JsonlLog

    return JsonlLog(files.partial_log_path(eval_dir, rank))
