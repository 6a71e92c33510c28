"""Build a run from the recipe configuration: validate, plan the data, the policy, the callbacks, the Trainer.

Everything here is split into a *plan* (pure, cheap: what would run, every option checked) and the *build*
(generation, model weights, training), so ``--dry_run true`` can validate a whole configuration in seconds
and exit before anything is written.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ModelCheckpoint

from lightning_vrob._cache import cache_root
from lightning_vrob._checks import is_int
from lightning_vrob.conditions import ALL_LIBERO_SUITES, SHIFT_AXES, parse_condition
from lightning_vrob.recipe._common import RecipeConfigError, _fail, resolve_path  # noqa: F401 - re-exported
from lightning_vrob.recipe.backbone import hf_cache_dir, hub_offline, locate_backbone, probe_hub  # noqa: F401
from lightning_vrob.recipe.config import (
    NUM_BENCHMARK_INIT_STATES,
    DataConfig,
    FastATConfig,
    ModelConfig,
    ProbeConfig,
    RecipeConfig,
    RolloutConfig,
    TrainConfig,
    ViewSwapConfig,
)
from lightning_vrob.recipe.run_dir import expand_run_names, prepare_run_dir  # noqa: F401 - re-exported
from lightning_vrob.sim._lod import parse_mesh_detail

LOGGERS = ("csv", "tensorboard", "wandb")
NORMALIZATIONS = ("bounds_q99", "mean_std", "none")


# ------------------------------------------------------------------------------------------------ validation
def _check_suites(option: str, suites: Sequence[str]) -> None:
    if isinstance(suites, str) or not suites:
        raise _fail(option, f"expected a non-empty list of LIBERO suites, got {suites!r}")
    bad = [s for s in suites if s not in ALL_LIBERO_SUITES]
    if bad:
        raise _fail(option, f"unknown suite(s) {bad}; expected some of {list(ALL_LIBERO_SUITES)}")


def _check_ids(option: str, ids: Sequence[int] | None, upper: int) -> None:
    if ids is None:
        return
    if not ids or not all(is_int(i, 0, upper - 1) for i in ids):
        raise _fail(option, f"expected a non-empty list of ints in [0, {upper}), got {ids!r}")


def _check_dataset_path(p: Path) -> None:
    """``data.source`` names a dataset the data module can read: an HDF5 file, a folder holding *.hdf5/*.h5 files
    (searched recursively, as the data module does) or a LeRobot dataset folder (``meta/info.json``)."""
    if not p.exists():
        raise _fail("data.source", f"{str(p)!r} is neither 'generate'/'synthetic' nor an existing path")
    from lightning_vrob.data.sources import find_hdf5_files, is_lerobot_dir

    if p.is_dir():
        if not is_lerobot_dir(p) and not find_hdf5_files(p):
            content = sorted(x.name for x in p.iterdir())
            shown = content[:10] + (["..."] if len(content) > 10 else [])
            raise _fail(
                "data.source",
                f"directory {str(p)!r} holds no dataset: no LeRobot dataset (meta/info.json) and no *.hdf5/*.h5 "
                f"files, searched recursively; it contains {shown}",
            )
        return
    import h5py

    if not h5py.is_hdf5(p):
        raise _fail(
            "data.source",
            f"expected an HDF5 file (.hdf5/.h5), a directory of them or a LeRobot dataset directory; {str(p)!r} is a "
            "file that is not HDF5",
        )


def _check_detail(option: str, value: Any) -> None:
    try:
        parse_mesh_detail(value)
    except ValueError as err:
        raise _fail(option, str(err).partition(": ")[2]) from None


def eval_mesh_detail(data: DataConfig, rollout: RolloutConfig) -> int | str:
    """The evaluation's render detail: ``rollout.mesh_detail``, else the training data's (``data.mesh_detail`` for
    generated demos; ``full`` for a dataset made elsewhere, rendered with the meshes as authored)."""
    if rollout.mesh_detail is not None:
        return rollout.mesh_detail
    return data.mesh_detail if data.source == "generate" else "full"


def _check_data(data: DataConfig) -> None:
    src = data.source
    if src not in ("generate", "synthetic"):
        _check_dataset_path(resolve_path(src))
    if src == "generate":
        _check_suites("data.suites", data.suites)
        _check_ids("data.tasks", data.tasks, 10)
        _check_ids("data.init_states", data.init_states, NUM_BENCHMARK_INIT_STATES)
    _check_detail("data.mesh_detail", data.mesh_detail)
    if data.normalization not in NORMALIZATIONS:
        raise _fail("data.normalization", f"expected one of {list(NORMALIZATIONS)}, got {data.normalization!r}")
    if not 0 <= data.action_noise < 1:
        raise _fail("data.action_noise", f"expected a std in [0, 1), got {data.action_noise!r}")
    if data.random_shift < 0:
        raise _fail("data.random_shift", f"expected an int >= 0, got {data.random_shift!r}")
    for name, v in (("data.episodes_per_task", data.episodes_per_task), ("data.batch_size", data.batch_size)):
        if v < 1:
            raise _fail(name, f"expected an int >= 1, got {v!r}")


def _check_train(train: TrainConfig, dry_run: bool) -> list[str]:
    warnings: list[str] = []
    name = train.run_name
    seps = [s for s in (os.sep, os.altsep, "/") if s]
    if not isinstance(name, str) or name in ("", ".", "..") or any(s in name for s in seps):
        raise _fail("train.run_name", f"expected one folder name (no '/', not '.' or '..'), got {name!r}")
    if not isinstance(train.overwrite, bool):
        raise _fail("train.overwrite", f"expected a bool, got {train.overwrite!r}")
    if train.overwrite and train.ckpt_path is not None:
        raise _fail(
            "train.overwrite",
            f"expected false when resuming (--train.ckpt_path {train.ckpt_path}): overwrite deletes the run folder, "
            "resuming continues it",
        )
    bad = [x for x in train.loggers if x not in LOGGERS]
    if bad or not train.loggers:
        raise _fail("train.loggers", f"expected a non-empty list from {list(LOGGERS)}, got {train.loggers!r}")
    for name, v in (
        ("train.max_steps", train.max_steps),
        ("train.val_every_n_steps", train.val_every_n_steps),
        ("train.checkpoint_every_n_steps", train.checkpoint_every_n_steps),
    ):
        if v < 1:
            raise _fail(name, f"expected an int >= 1, got {v!r}")
    if train.init_from and not resolve_path(train.init_from).is_file():
        err = _fail("train.init_from", f"checkpoint {train.init_from!r} does not exist (run its SFT preset first)")
        if not dry_run:
            raise err
        warnings.append(str(err))
    if train.ckpt_path not in (None, "last") and not resolve_path(train.ckpt_path).is_file():
        raise _fail("train.ckpt_path", f"checkpoint {train.ckpt_path!r} does not exist (or give 'last')")
    return warnings


def _check_rollout(rollout: RolloutConfig, chunk_len: int) -> None:
    _check_suites("rollout.suites", rollout.suites)
    _check_ids("rollout.tasks", rollout.tasks, 10)
    _check_ids("rollout.init_states", rollout.init_states, NUM_BENCHMARK_INIT_STATES)
    for opt, conds in (
        ("rollout.conditions", rollout.conditions),
        ("rollout.final_conditions", rollout.final_conditions),
    ):
        for c in conds:
            try:
                parse_condition(c)
            except ValueError as err:
                raise _fail(opt, str(err)) from None
    if not rollout.conditions:
        raise _fail("rollout.conditions", "expected at least one condition")
    dup = set(rollout.conditions) & set(rollout.final_conditions)
    if dup:
        raise _fail("rollout.final_conditions", f"{sorted(dup)} are already in rollout.conditions")
    if rollout.mesh_detail is not None:
        _check_detail("rollout.mesh_detail", rollout.mesh_detail)
    if rollout.official_variants not in (None, "all") and not is_int(rollout.official_variants, 1):
        raise _fail(
            "rollout.official_variants", f"expected null, all or an int >= 1, got {rollout.official_variants!r}"
        )
    if not rollout.official_axes or any(a not in SHIFT_AXES for a in rollout.official_axes):
        raise _fail("rollout.official_axes", f"expected axes from {list(SHIFT_AXES)}, got {rollout.official_axes!r}")
    if not 1 <= rollout.action_horizon <= chunk_len:
        raise _fail("rollout.action_horizon", f"expected 1..model.chunk_len={chunk_len}, got {rollout.action_horizon}")


def validate_config(config: RecipeConfig, *, dry_run: bool = False) -> list[str]:
    """Check every option that can be checked without building anything, group by group.

    Args:
        config: the seven configuration groups.
        dry_run: report a missing ``train.init_from`` checkpoint as a warning instead of raising.

    Returns:
        Warnings: in a dry run, an ``init_from`` checkpoint that does not exist *yet* (its SFT preset has not
        run) is reported here instead of raising.

    The checks that look at the machine rather than the options are separate: :func:`locate_backbone` (where
    ``model.backbone`` comes from) and :func:`prepare_run_dir` (whether the run folder is free).

    Raises:
        RecipeConfigError: naming the first bad option (``--group.field``) and its value.
    """
    _check_data(config.data)
    warnings = _check_train(config.train, dry_run)
    probe = config.probe
    if probe.alarm_action == "swap" and probe.alarm and not config.swap.enabled:
        raise _fail("probe.alarm_action", "'swap' raises the View Swap probability: enable --swap.enabled true")
    if probe.alarm_reference is not None and not probe.alarm:
        raise _fail("probe.alarm_reference", "sets the alarm's bands: enable --probe.alarm true")
    if config.rollout.enabled:
        _check_rollout(config.rollout, config.model.chunk_len)
    return warnings


# ------------------------------------------------------------------------------------------------ data plan
@dataclass
class DataPlan:
    """What ``build_datamodule`` will read or make: one entry per generated suite, or the given path."""

    source: str
    generate: list[dict[str, Any]] = field(default_factory=list)
    paths: list[Path] = field(default_factory=list)


def demo_cache_root(data: DataConfig) -> Path:
    """``data.cache_dir``, or ``demos`` under the library's cache root (``$VROB_CACHE`` or ~/.cache/lightning_vrob)."""
    return resolve_path(data.cache_dir) if data.cache_dir is not None else cache_root() / "demos"


def demo_cache_dir(data: DataConfig, suite: str) -> Path:
    """Cache folder of generated demos: one per suite, frame size, init-state choice, noise level and mesh detail."""
    name = f"{suite}_{data.frame_size}px"
    if data.init_states is not None:
        name += "_inits" + "-".join(str(i) for i in data.init_states[:3]) + f"_n{len(data.init_states)}"
    if data.action_noise:
        name += f"_dart{data.action_noise:g}"
    budget = parse_mesh_detail(data.mesh_detail, "data.mesh_detail")
    if budget is not None:  # full detail adds nothing: caches made before the option existed stay valid
        name += f"_faces{budget}"
    return demo_cache_root(data) / name


def plan_data(data: DataConfig, rollout: RolloutConfig, seed: int) -> DataPlan:
    """The data plan; generated demos exclude the explicit rollout init states of the same suites."""
    plan = DataPlan(data.source)
    if data.source == "generate":
        # explicit evaluation init states are kept out of the demos even while rollouts are off (a later
        # evaluation of the checkpoints, e.g. the study's, must still find them held out)
        exclude = list(rollout.init_states) if rollout.init_states is not None else []
        for suite in data.suites:
            plan.generate.append(
                dict(
                    suite=suite,
                    tasks=data.tasks if data.tasks is not None else list(range(10)),
                    episodes_per_task=data.episodes_per_task,
                    out_dir=demo_cache_dir(data, suite),
                    image_size=data.frame_size,
                    workers=data.generate_workers,
                    seed=seed,
                    init_states=data.init_states,
                    exclude_init_states=exclude if suite in rollout.suites else [],
                    action_noise=data.action_noise,
                    mesh_detail=data.mesh_detail,
                )
            )
    elif data.source == "synthetic":
        out = demo_cache_root(data) / f"synthetic_{data.episodes_per_task}x{data.frame_size}"
        plan.paths = [out / "synthetic_pick_demo.hdf5"]
    else:
        plan.paths = [resolve_path(data.source)]
    return plan


def make_data(plan: DataPlan, data: DataConfig, seed: int) -> tuple[list[Path], dict[tuple[str, int], list[int]]]:
    """Generate/write what the plan needs; returns the data paths and, for generated demos, the init states
    each ``(suite, task)``'s demos start from."""
    used: dict[tuple[str, int], list[int]] = {}
    if plan.generate:
        from lightning_vrob.data.generate import format_report, generate_demos

        paths: list[Path] = []
        for job in plan.generate:
            job = dict(job)
            reports = generate_demos(job.pop("suite"), job.pop("tasks"), job.pop("episodes_per_task"), **job)
            print(format_report(reports, data.episodes_per_task))
            for r in reports:
                if r.path and r.kept > 0:
                    paths.append(Path(r.path))
                    used[(r.suite, r.task_id)] = list(r.init_states)
        if not paths:
            raise RuntimeError("data.source=generate: the scripted expert kept no demonstration")
        return paths, used
    if plan.source == "synthetic":
        from lightning_vrob.data.synthetic import write_synthetic_libero_hdf5

        path = plan.paths[0]
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists():
            write_synthetic_libero_hdf5(path, num_demos=data.episodes_per_task, image_size=data.frame_size, seed=seed)
    return list(plan.paths), used


def heldout_init_states(rollout: RolloutConfig, used: dict[tuple[str, int], list[int]]) -> list[int]:
    """Evaluated init states: the explicit list, or every benchmark init state no planned task's demos used."""
    if rollout.init_states is not None:
        return list(rollout.init_states)
    tasks = rollout.tasks if rollout.tasks is not None else list(range(10))
    taken = {i for (suite, task), inits in used.items() if suite in rollout.suites and task in tasks for i in inits}
    free = [i for i in range(NUM_BENCHMARK_INIT_STATES) if i not in taken]
    if not free:
        raise _fail(
            "rollout.init_states", "every benchmark init state was used by the training demos: none is held out"
        )
    return free


def build_datamodule(paths: list[Path], data: DataConfig, model: ModelConfig, seed: int):
    """The :class:`~lightning_vrob.data.MultiViewDataModule` over ``paths`` (not set up); ``data.seed`` (if set)
    overrides ``seed`` for the split and the augmentation."""
    seed = seed if data.seed is None else data.seed
    from lightning_vrob.data import MultiViewDataModule

    return MultiViewDataModule(
        paths,
        batch_size=data.batch_size,
        num_workers=data.num_workers,
        chunk_len=model.chunk_len,
        val_fraction=data.val_fraction,
        normalization=data.normalization,
        cache_in_memory=data.cache_in_memory,
        use_proprio=model.proprio_dim > 0,
        seed=seed,
        random_shift=data.random_shift,
        view_keys=data.view_keys,
        action_key=data.action_key,
        proprio_keys=data.proprio_keys,
        # the demo cache of a suite keeps every demo ever generated: read the number this run asked for
        max_episodes_per_file=data.episodes_per_task if data.source == "generate" else None,
    )


# ------------------------------------------------------------------------------------------------ callbacks
def callback_kwargs(group: Any, *leave_out: str) -> dict[str, Any]:
    """The fields of a config group, less ``leave_out``, as keyword arguments of its callback.

    The groups :class:`FastATConfig`, :class:`ViewSwapConfig` and :class:`ProbeConfig` name their fields after the
    arguments of :class:`~lightning_vrob.callbacks.FastATCallback`, :class:`~lightning_vrob.callbacks.ViewSwapCallback`
    and :class:`~lightning_vrob.callbacks.ViewRelianceProbe`, so a new callback option is one new field (a test checks
    the names).

    Example:
        >>> sorted(callback_kwargs(ViewSwapConfig(), "enabled", "exclusive_with_at"))
        ['mode', 'prob', 'sample_prob', 'seed', 'views']
    """
    return {f.name: getattr(group, f.name) for f in dataclasses.fields(group) if f.name not in leave_out}


_ROLLOUT_ARGS = {"task_ids": "tasks", "every_n_steps": "every_n_validations", "image_size": "frame_size"}
_ROLLOUT_ARGS |= {"max_steps": "max_episode_steps"}  # ClosedLoopEvalCallback / runner argument -> rollout field


@contextmanager
def _options_of(group: str, config: Any, field_of: Callable[[str], str | None] | None = None) -> Iterator[None]:
    """Turn a callback's ``ValueError`` (``"<argument>: expected X, got Y"``) into a :class:`RecipeConfigError`
    naming the recipe option (``--<group>.<field>``; ``field_of`` maps an argument to its field when the names
    differ), or the group when no field matches."""
    try:
        yield
    except RecipeConfigError:
        raise
    except ValueError as err:
        msg = str(err)
        arg, sep, rest = msg.partition(":")
        name = (field_of(arg) if field_of is not None else None) or arg
        if sep and name in {f.name for f in dataclasses.fields(config)}:
            raise _fail(f"{group}.{name}", rest.strip()) from None
        raise _fail(group, msg) from None


def alarm_bands(probe: ProbeConfig) -> dict[str, tuple[float, float]] | None:
    """The alarm's per-share bands read off ``probe.alarm_reference``'s probe history (None: no reference).

    The reference's ``at_start`` probe (step 0, untrained weights) is left out.

    Raises:
        RecipeConfigError: the checkpoint is missing, has no single probe history, or lacks a monitored share.
    """
    if probe.alarm_reference is None:
        return None
    from lightning_vrob.callbacks.collapse_alarm import reference_bands
    from lightning_vrob.callbacks.view_reliance import probe_history

    try:
        history = probe_history(resolve_path(probe.alarm_reference))
        validations = [h for h in history if h.get("step", 0) > 0]
        return reference_bands(validations, monitors=probe.alarm_monitors, ratio=probe.alarm_reference_ratio)
    except (FileNotFoundError, ValueError) as err:
        field = "alarm_reference_ratio" if str(err).startswith("ratio:") else "alarm_reference"
        raise _fail(f"probe.{field}", str(err).partition(": ")[2] or str(err)) from None


def build_callbacks(
    at: FastATConfig,
    swap: ViewSwapConfig,
    probe: ProbeConfig,
    rollout: RolloutConfig,
    train: TrainConfig,
    run_dir: Path,
    eval_init_states: list[int] | None = None,
) -> list[Callback]:
    """Callbacks of a run in the order the paper composes them (swap edits the batch before the attack).

    Raises:
        RecipeConfigError: a callback refuses an option; the message names it (``--at.eps: expected ...``).
    """
    from lightning_vrob.callbacks import ClosedLoopEvalCallback, FastATCallback, ViewRelianceProbe, ViewSwapCallback
    from lightning_vrob.callbacks.view_swap import at_plus_swap

    cbs: list[Callback] = []
    at_kwargs = callback_kwargs(at, "enabled", "prob")
    swap_kwargs = callback_kwargs(swap, "enabled", "prob", "exclusive_with_at")
    if at.enabled and swap.enabled:
        # each group's options first, on its own (a bad --at.eps is not a --swap.prob error)
        with _options_of("at", at):
            FastATCallback(prob=at.prob, schedule_seed=train.seed, **at_kwargs)
        with _options_of("swap", swap):
            ViewSwapCallback(prob=swap.prob, schedule_seed=train.seed, **swap_kwargs)
        # one owner of the AT/Swap composition rule (shared schedule seed, disjoint windows when exclusive)
        try:
            at_cb, swap_cb = at_plus_swap(
                at.prob,
                swap.prob,
                exclusive=swap.exclusive_with_at,
                schedule_seed=train.seed,
                swap_kwargs=swap_kwargs,
                **at_kwargs,
            )
        except ValueError as err:  # the windows do not fit: name the recipe option
            raise _fail("swap.prob", str(err)) from None
        cbs += [swap_cb, at_cb]  # swap edits the batch before the attack
    elif swap.enabled:
        with _options_of("swap", swap):
            cbs.append(ViewSwapCallback(prob=swap.prob, schedule_seed=train.seed, **swap_kwargs))
    elif at.enabled:
        with _options_of("at", at):
            cbs.append(FastATCallback(prob=at.prob, schedule_seed=train.seed, **at_kwargs))
    if probe.enabled:
        alarm_fields = [f.name for f in dataclasses.fields(probe) if f.name.startswith("alarm")]
        probe_kwargs = callback_kwargs(probe, "enabled", "seed", *alarm_fields)
        with _options_of("probe", probe):
            cbs.append(ViewRelianceProbe(seed=train.seed if probe.seed is None else probe.seed, **probe_kwargs))
        if probe.alarm:
            from lightning_vrob.callbacks import CollapseAlarm

            bands = alarm_bands(probe)
            with _options_of("probe", probe, lambda a: "alarm_threshold" if a in ("low", "high") else "alarm_" + a):
                cbs.append(
                    CollapseAlarm(
                        monitors=tuple(probe.alarm_monitors),
                        bands=bands,
                        low=1.0 - probe.alarm_threshold,
                        high=probe.alarm_threshold,
                        patience=probe.alarm_patience,
                        require=probe.alarm_require,
                        action=probe.alarm_action,
                        swap_increment=probe.alarm_swap_increment,
                        max_swap_prob=probe.alarm_max_swap_prob,
                    )
                )
    if rollout.enabled:
        inits = eval_init_states if eval_init_states is not None else rollout.init_states
        if inits is None:
            inits = list(range(NUM_BENCHMARK_INIT_STATES))
        common = dict(
            suites=rollout.suites,
            task_ids=rollout.tasks if rollout.tasks is not None else tuple(range(10)),
            init_states=inits,
            every_n_epochs=None,
            num_workers=rollout.num_workers,
            video_episodes=rollout.video_episodes,
            seed=train.seed,
            severity=rollout.severity,
            sufficient_ratio=rollout.sufficient_ratio,
            log_per_suite=rollout.log_per_suite,
            progress_bar=rollout.progress_bar,
            plots=rollout.plots,
            runner_kwargs={
                "image_size": rollout.frame_size,
                "max_steps": rollout.max_episode_steps,
                "action_horizon": rollout.action_horizon,
                "reset": rollout.reset,
            },
            # the recipe monitors no rollout metric: nothing needs values carried to validations without rollouts
            carry_forward=False,
            train_overlap=rollout.train_overlap,
            mesh_detail="full" if rollout.mesh_detail is None else rollout.mesh_detail,
            render_detail_check=rollout.render_detail_check,
            instruction_source=rollout.instruction_source,
            instruction_check=rollout.instruction_check,
        )
        with _options_of("rollout", rollout, _ROLLOUT_ARGS.get):
            cbs.append(
                ClosedLoopEvalCallback(
                    conditions=rollout.conditions,
                    every_n_steps=train.val_every_n_steps * rollout.every_n_validations,
                    official_variants=rollout.official_variants,
                    official_axes=rollout.official_axes,
                    **common,
                )
            )
        if rollout.final_conditions or rollout.official_final:
            final_args = {**_ROLLOUT_ARGS, "conditions": "final_conditions", "official_variants": "official_final"}
            with _options_of("rollout", rollout, final_args.get):
                cbs.append(
                    ClosedLoopEvalCallback(
                        conditions=rollout.final_conditions,
                        # the benchmark's full runnable set of the trained tasks, each variant once
                        official_variants="all" if rollout.official_final else None,
                        official_axes=rollout.official_axes,
                        every_n_steps=train.max_steps,
                        dirpath=run_dir / "closed_loop_final",
                        # both evaluate at the last step: its keys go under val/rollout/final/..., val/view/final/...
                        name="final",
                        **common,
                    )
                )
    cbs.append(
        ModelCheckpoint(
            dirpath=run_dir / "checkpoints",
            save_last=True,
            save_top_k=-1,
            every_n_train_steps=train.checkpoint_every_n_steps,
            filename="step{step:06d}",
            auto_insert_metric_name=False,
        )
    )
    cbs.append(LearningRateMonitor(logging_interval="step"))
    return cbs


def resumed_csv_logger(run_dir: Path, resume_step: int | None) -> Any:
    """A ``CSVLogger`` under ``run_dir/csv`` that, when a run resumes from a checkpoint at global step
    ``resume_step``, keeps the rows its earlier part logged before that step.

    Lightning's CSV writer deletes an existing ``metrics.csv`` when it starts (a fresh run in the same folder must not
    append to an old one; Lightning-AI/pytorch-lightning#19446), so resuming a run in its own folder would lose every
    row logged before the resume. No option turns that off; this subclass takes the rows logged before the
    checkpoint's step (those after it are logged again by the resumed run) just before the writer starts, writes
    them back and gives the writer their header, so it appends as usual.
    """
    import csv

    from lightning.pytorch.loggers import CSVLogger

    class _ResumedCSVLogger(CSVLogger):
        @property
        def experiment(self) -> Any:
            if self._experiment is not None or resume_step is None:
                return super().experiment
            path = Path(self.log_dir) / "metrics.csv"
            header: list[str] = []
            kept: list[dict[str, str]] = []
            if path.is_file():
                with path.open(newline="") as fh:
                    reader = csv.DictReader(fh)
                    header = list(reader.fieldnames or [])
                    kept = [r for r in reader if r.get("step", "").isdigit() and int(r["step"]) < resume_step]
            exp = super().experiment  # deletes metrics.csv (rank zero)
            if header and kept and hasattr(exp, "metrics_keys"):
                with path.open("w", newline="") as fh:
                    writer = csv.DictWriter(fh, fieldnames=header)
                    writer.writeheader()
                    writer.writerows(kept)
                exp.metrics_keys = header
            return exp

    return _ResumedCSVLogger(run_dir, name="", version="csv")


def checkpoint_step(path: str | os.PathLike | None) -> int | None:
    """The global step a Lightning checkpoint was saved at (None: no checkpoint)."""
    if path is None:
        return None
    return int(torch.load(resolve_path(path), map_location="cpu", weights_only=True, mmap=True).get("global_step", 0))


def build_loggers(train: TrainConfig, run_dir: Path, resume_step: int | None = None) -> list[Any]:
    """The Lightning loggers named by ``train.loggers`` (CSV under ``run_dir/csv``, TensorBoard, W&B offline).

    ``resume_step``: the global step of the checkpoint the run resumes from; the CSV log keeps its earlier rows."""
    loggers: list[Any] = []
    for name in train.loggers:
        if name == "csv":
            loggers.append(resumed_csv_logger(run_dir, resume_step))
        elif name == "tensorboard":
            from lightning_vrob._optional import require

            require("tensorboard", "tensorboard", "the TensorBoard logger")
            from lightning.pytorch.loggers import TensorBoardLogger

            loggers.append(TensorBoardLogger(run_dir, name="", version="tb"))
        elif name == "wandb":
            from lightning_vrob._optional import require

            require("wandb", "wandb", "the W&B logger")
            from lightning.pytorch.loggers import WandbLogger

            loggers.append(
                WandbLogger(
                    save_dir=str(run_dir),
                    name=train.run_name,
                    offline=os.environ.get("WANDB_MODE", "offline") == "offline",
                )
            )
        else:
            raise _fail("train.loggers", f"unknown logger {name!r}; expected some of {list(LOGGERS)}")
    return loggers


def accumulation_for(train: TrainConfig, batch_size: int, world_size: int) -> int:
    """Gradient accumulation so that batch x accumulation x devices = ``effective_batch_size``."""
    if train.effective_batch_size is None:
        return 1
    per_step = batch_size * world_size
    if train.effective_batch_size % per_step:
        raise _fail(
            "train.effective_batch_size",
            f"{train.effective_batch_size} is not a multiple of data.batch_size x devices = {batch_size} x {world_size}",
        )
    return train.effective_batch_size // per_step


def num_devices(devices: int | str, accelerator: str) -> int:
    """Devices per node that Lightning will use (for the accumulation arithmetic)."""
    if isinstance(devices, int) or str(devices).isdigit():
        return int(devices)
    if isinstance(devices, str) and "," in devices:
        return len([d for d in devices.split(",") if d.strip()])
    if devices in ("auto", "-1") and accelerator in ("auto", "gpu", "cuda") and torch.cuda.is_available():
        return torch.cuda.device_count()
    return 1


def load_init_weights(module: Any, path: str) -> None:
    """Initialise ``module`` from a checkpoint's weights (and action statistics), nothing else."""
    ckpt_file = resolve_path(path)
    if not ckpt_file.is_file():
        raise FileNotFoundError(f"train.init_from: checkpoint {str(ckpt_file)!r} does not exist")
    ckpt = torch.load(ckpt_file, map_location="cpu", weights_only=True)
    restore = getattr(module, "restore_frozen_base", None)
    if callable(restore):  # a lean checkpoint: fill in (and fingerprint-check) the frozen base first
        restore(ckpt)
    missing, unexpected = module.load_state_dict(ckpt["state_dict"], strict=False)
    if unexpected or missing:
        raise RuntimeError(
            f"train.init_from: checkpoint does not match the model: missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    module.action_stats = ckpt.get("vrob_action_stats", module.action_stats)
