"""Training recipes: grouped, typed configuration and one ``run`` function shared by ``recipes/*.py``.

Every option is a dataclass field with the paper's value as default (:mod:`lightning_vrob.recipe.config`); a
recipe script is a typed ``main(...)`` whose CLI (jsonargparse) exposes each field as ``--group.field`` and
reads YAML presets with ``--config``. ``run`` validates the whole configuration first, then builds the data
module, the policy, the callbacks (Fast-AT, View Swap, the offline probe, closed-loop evaluation) and a
Lightning ``Trainer`` from them. ``run(..., dry_run=True)`` stops after the validation and the (cheap) build of
every object, before any demo generation, file or training, and returns what would run.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import lightning as L
import torch

from lightning_vrob.recipe.build import (
    RecipeConfigError,
    accumulation_for,
    build_callbacks,
    build_datamodule,
    build_loggers,
    checkpoint_step,
    eval_mesh_detail,
    expand_run_names,
    heldout_init_states,
    load_init_weights,
    locate_backbone,
    make_data,
    num_devices,
    plan_data,
    prepare_run_dir,
    resolve_path,
    validate_config,
)
from lightning_vrob.recipe.config import (
    DataConfig,
    FastATConfig,
    ModelConfig,
    ProbeConfig,
    RecipeConfig,
    RolloutConfig,
    TrainConfig,
    ViewSwapConfig,
)

__all__ = [
    "DataConfig",
    "FastATConfig",
    "ModelConfig",
    "ProbeConfig",
    "RecipeConfig",
    "RecipeConfigError",
    "RolloutConfig",
    "TrainConfig",
    "ViewSwapConfig",
    "load_init_weights",
    "locate_backbone",
    "run",
    "run_and_print",
]


def _trainer(train: TrainConfig, data: DataConfig, run_dir: Path, callbacks: list, loggers: list) -> L.Trainer:
    world = num_devices(train.devices, train.accelerator) * train.num_nodes
    accumulate = accumulation_for(train, data.batch_size, world)
    return L.Trainer(  # Lightning appends its default callbacks to the list it is given
        max_steps=train.max_steps,
        accelerator=train.accelerator,
        devices=train.devices,
        strategy=train.strategy,
        num_nodes=train.num_nodes,
        precision=train.precision,
        accumulate_grad_batches=accumulate,
        logger=loggers,
        callbacks=callbacks,
        # Lightning counts training batches: validate every `val_every_n_steps` optimiser steps.
        val_check_interval=train.val_every_n_steps * accumulate,
        check_val_every_n_epoch=None,
        default_root_dir=run_dir,
        log_every_n_steps=train.log_every_n_steps,
        limit_val_batches=train.limit_val_batches,
        num_sanity_val_steps=0,
    )


def _build_module(model_kwargs: dict[str, Any], backbone: dict[str, Any]) -> Any:
    """The policy; a checkpoint that cannot be loaded names ``--model.backbone``."""
    from lightning_vrob.module import MultiViewVLAModule

    try:
        return MultiViewVLAModule(**model_kwargs)
    except OSError as err:  # transformers' "could not find / connect": the option to change is the backbone
        if backbone["source"] == "built-in":
            raise
        msg = f"--model.backbone: could not load {backbone['name']!r} ({backbone['source']}): {err}"
        raise RecipeConfigError(msg) from err


def _describe(
    plan: Any, module: Any, callbacks: list, trainer: L.Trainer, eval_inits: list[int] | None, backbone: dict
) -> dict:
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint

    cbs = []
    for cb in callbacks:
        if isinstance(cb, (ModelCheckpoint, LearningRateMonitor)):
            continue
        desc: dict[str, Any] = {"callback": type(cb).__name__}
        plan_ = getattr(cb, "plan", None)
        if plan_ is not None:
            desc["episodes"] = len(plan_)
            desc["conditions"] = list(dict.fromkeys(s.condition for s in plan_))
        cbs.append(desc)
    return {
        "data": {
            "source": plan.source,
            "generate": [{k: str(v) if isinstance(v, Path) else v for k, v in job.items()} for job in plan.generate],
            "paths": [str(p) for p in plan.paths],
        },
        "model": {
            "class": type(module).__name__,
            "backbone": backbone,
            "trainable_parameters": sum(p.numel() for p in module.parameters() if p.requires_grad),
            "parameters": sum(p.numel() for p in module.parameters()),
        },
        "callbacks": cbs,
        "eval_init_states": eval_inits,
        "trainer": {
            "max_steps": trainer.max_steps,
            "accumulate_grad_batches": trainer.accumulate_grad_batches,
            "precision": str(trainer.precision),
            "loggers": [type(lg).__name__ for lg in trainer.loggers],
        },
    }


def run(
    data: DataConfig,
    model: ModelConfig,
    train: TrainConfig,
    at: FastATConfig,
    swap: ViewSwapConfig,
    probe: ProbeConfig,
    rollout: RolloutConfig,
    *,
    dry_run: bool = False,
    prepare_data: bool = False,
) -> dict[str, Any]:
    """Train (and evaluate) one configuration; returns where its artefacts are and the final metrics.

    Args:
        data, model, train, at, swap, probe, rollout: the configuration groups.
        dry_run: validate every option and build the data module, policy, callbacks and Trainer objects, then
            return a description of what would run, before any demo generation, file or training.
        prepare_data: validate every option, generate (or find in the cache) the demonstrations, and return
            their paths, without creating the run folder or training: several runs that read the same demos
            (``recipes/side_by_side.py``) generate them once, before they start side by side.

    The run folder is ``train.output_dir/train.run_name`` after ``{recipe}`` (and ``{output_dir}`` in
    ``train.init_from``) are replaced (:func:`~lightning_vrob.recipe.build.expand_run_names`); a fresh run in a
    folder that holds another run's checkpoints is refused unless ``train.overwrite``
    (:func:`~lightning_vrob.recipe.build.prepare_run_dir`); ``model.backbone`` is located first
    (:func:`~lightning_vrob.recipe.build.locate_backbone`: ``model.backbone`` in the result says where from).

    Raises:
        RecipeConfigError: an option has a bad value (the message names ``--group.field``).
    """
    t0 = time.perf_counter()
    train = expand_run_names(train, model)
    groups = RecipeConfig(data, model, train, at, swap, probe, rollout)
    warnings = validate_config(groups, dry_run=dry_run)
    rollout = dataclasses.replace(rollout, mesh_detail=eval_mesh_detail(data, rollout))  # null: the data's
    run_dir = resolve_path(train.output_dir) / train.run_name
    warnings += prepare_run_dir(run_dir, train, dry_run=True)  # only checks: nothing is deleted yet
    backbone = locate_backbone(model.backbone)
    L.seed_everything(train.seed, workers=True, verbose=not dry_run)
    plan = plan_data(data, rollout, train.seed)
    config = dataclasses.asdict(groups)  # {group: {field: value}}, what config.json holds

    if dry_run:
        eval_inits = rollout.init_states
        callbacks = build_callbacks(at, swap, probe, rollout, train, run_dir, eval_inits)  # cheap: options first
        dm = build_datamodule(plan.paths or [Path(j["out_dir"]) for j in plan.generate], data, model, train.seed)
        module = _build_module(config["model"], backbone)
        trainer = _trainer(train, data, run_dir, list(callbacks), build_loggers(train, run_dir))
        out = _describe(plan, module, callbacks, trainer, eval_inits, backbone)
        out.update(dry_run=True, run_dir=str(run_dir), datamodule=type(dm).__name__, warnings=warnings)
        out["seconds"] = round(time.perf_counter() - t0, 2)
        return out

    # every callback option is checked before anything is written or generated (cheap: no model, no data)
    build_callbacks(at, swap, probe, rollout, train, run_dir, rollout.init_states)
    if prepare_data:
        paths, used = make_data(plan, data, train.seed)
        demo_inits = {f"{suite}/{task}": inits for (suite, task), inits in sorted(used.items())}
        return {
            "prepare_data": True,
            "paths": [str(p) for p in paths],
            "demo_init_states": demo_inits,
            "warnings": warnings,
            "seconds": round(time.perf_counter() - t0, 1),
        }
    for line in prepare_run_dir(run_dir, train, dry_run=False):  # deletes the folder when overwrite says so
        print(line)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(config, indent=2, default=str))
    paths, used = make_data(plan, data, train.seed)
    eval_inits = heldout_init_states(rollout, used) if rollout.enabled else None
    dm = build_datamodule(paths, data, model, train.seed)
    module = _build_module(config["model"], backbone)
    if train.init_from:
        load_init_weights(module, train.init_from)
    callbacks = build_callbacks(at, swap, probe, rollout, train, run_dir, eval_inits)
    ckpt_path = train.ckpt_path
    if ckpt_path == "last":
        last = run_dir / "checkpoints" / "last.ckpt"
        ckpt_path = str(last) if last.exists() else None
    trainer = _trainer(train, data, run_dir, callbacks, build_loggers(train, run_dir, checkpoint_step(ckpt_path)))
    t_fit = time.perf_counter()
    trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path, weights_only=True)  # never unpickle code
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if torch.is_tensor(v) and v.numel() == 1}
    csv = next(iter(run_dir.glob("csv/metrics.csv")), None)
    out = {
        "run_dir": str(run_dir),
        "backbone": backbone,
        "metrics_csv": str(csv) if csv else None,
        "metrics": metrics,
        "eval_init_states": eval_inits,
        "checkpoints": str(run_dir / "checkpoints"),
        "plots": sorted(str(p) for p in run_dir.rglob("*.png")),
        "videos": sorted(str(p) for p in run_dir.rglob("*.mp4")),
        "fit_seconds": round(time.perf_counter() - t_fit, 1),
        "wall_seconds": round(time.perf_counter() - t0, 1),
    }
    if trainer.is_global_zero:
        (run_dir / "summary.json").write_text(json.dumps(out, indent=2))
    return out


def run_and_print(*groups: Any, dry_run: bool = False, prepare_data: bool = False) -> dict[str, Any]:
    """:func:`run` for a recipe script: print its result (the final clean success and the wall time), and exit
    with the message (status 1) on a bad option instead of a traceback."""
    import sys

    try:
        out = run(*groups, dry_run=dry_run, prepare_data=prepare_data)
    except RecipeConfigError as err:
        sys.exit(f"error: {err}")
    shown = out if dry_run or prepare_data else {k: v for k, v in out.items() if k != "metrics"}
    print(json.dumps(shown, indent=2, default=str))
    if not (dry_run or prepare_data):
        if "val/rollout/clean/success" in out["metrics"]:
            print(f"val/rollout/clean/success = {out['metrics']['val/rollout/clean/success']:.3f}")
        print(f"wall time {out['wall_seconds']:.0f} s (training loop incl. evaluation {out['fit_seconds']:.0f} s)")
    return out
