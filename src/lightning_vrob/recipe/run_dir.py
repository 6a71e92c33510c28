"""The run folder: ``{recipe}`` placeholders in run names, and refusing to start a fresh run over another run's
checkpoints."""

from __future__ import annotations

import dataclasses
import re
import shutil
from pathlib import Path

from lightning.pytorch.utilities.rank_zero import rank_zero_only

from lightning_vrob.recipe._common import _fail
from lightning_vrob.recipe.config import RECIPES, ModelConfig, TrainConfig

__all__ = ["expand_run_names", "prepare_run_dir"]

_PLACEHOLDER = re.compile(r"\{[^{}]*\}")


def expand_run_names(train: TrainConfig, model: ModelConfig) -> TrainConfig:
    """``train`` with ``{recipe}`` in ``run_name`` and ``init_from`` replaced by the recipe of ``model.head``
    (:data:`~lightning_vrob.recipe.config.RECIPES`: ``qwen_oft`` or ``qwen_pi``) and ``{output_dir}`` in
    ``init_from`` by ``train.output_dir``, so one preset gives each recipe its own run folder and continuation.

    Raises:
        RecipeConfigError: an unknown ``model.head``, or a placeholder other than these.

    Example:
        >>> t = TrainConfig(run_name="{recipe}_sft_at", init_from="{output_dir}/{recipe}_sft_init/last.ckpt")
        >>> t = expand_run_names(t, ModelConfig(head="flow"))
        >>> t.run_name, t.init_from
        ('qwen_pi_sft_at', 'runs/qwen_pi_sft_init/last.ckpt')
    """
    recipe = RECIPES.get(model.head)
    if recipe is None:
        raise _fail("model.head", f"expected one of {list(RECIPES)}, got {model.head!r}")

    def expand(option: str, value: str | None, allowed: dict[str, str]) -> str | None:
        if not isinstance(value, str):
            return value
        for key, v in allowed.items():
            value = value.replace(key, v)
        unknown = _PLACEHOLDER.findall(value)
        if unknown:
            raise _fail(option, f"unknown placeholder(s) {unknown} in {value!r}; expected {list(allowed)}")
        return value

    return dataclasses.replace(
        train,
        run_name=expand("train.run_name", train.run_name, {"{recipe}": recipe}),
        init_from=expand("train.init_from", train.init_from, {"{recipe}": recipe, "{output_dir}": train.output_dir}),
    )


def prepare_run_dir(run_dir: Path, train: TrainConfig, *, dry_run: bool) -> list[str]:
    """Make sure a fresh run does not start in the folder of another run; with ``train.overwrite``, empty it.

    A run *resumes* when ``train.ckpt_path`` is a checkpoint, or ``last`` and the folder has ``last.ckpt``;
    anything else starts fresh, and a fresh run in a folder whose ``checkpoints/`` holds ``*.ckpt`` files would
    overwrite that run's checkpoints, ``config.json`` and CSV log (and a continuation could ``init_from`` them).

    Args:
        run_dir: ``output_dir/run_name``.
        train: the train group (``ckpt_path``, ``overwrite``).
        dry_run: only check (and say what ``overwrite`` would delete); otherwise delete the folder (global rank
            zero; the re-launched ranks of a multi-process run leave it alone) when ``overwrite`` asks for it.

    Returns:
        Warnings (what ``overwrite`` deletes).

    Raises:
        RecipeConfigError: a fresh run, without ``overwrite``, in a folder holding checkpoints.
    """
    ckpt_dir = run_dir / "checkpoints"
    held = sorted(p.name for p in ckpt_dir.glob("*.ckpt")) if ckpt_dir.is_dir() else []
    resuming = train.ckpt_path is not None and (train.ckpt_path != "last" or "last.ckpt" in held)
    if not held or resuming:
        return []
    if not train.overwrite:
        shown = ", ".join(held[:3] + (["..."] if len(held) > 3 else []))
        raise _fail(
            "train.run_name",
            f"run folder {str(run_dir)!r} already holds checkpoints of a run ({shown}), which a fresh run would "
            "overwrite: resume it with --train.ckpt_path last, start afresh there with --train.overwrite true "
            "(deletes the folder first), or choose another --train.run_name / --train.output_dir",
        )
    msg = f"--train.overwrite: the run folder {str(run_dir)!r} (with {len(held)} checkpoint(s)) " + (
        "will be deleted before the run starts" if dry_run else "was deleted: the run starts afresh"
    )
    if not dry_run and rank_zero_only.rank == 0:
        shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
    return [msg]
