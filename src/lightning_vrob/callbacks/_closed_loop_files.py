"""Files of :class:`~lightning_vrob.callbacks.ClosedLoopEvalCallback`: the evaluation folder, its episode records
(append-only progress logs merged without loss), resume, and pictures sent to the loggers.

One folder per evaluation, ``<dirpath>/epoch=E-step=S`` (``-vN`` when a *finished* evaluation holds it):

- ``plan.json``: the plan's hash and size, written first; an unfinished folder with the same plan is resumed;
- ``episodes.partial.rank<R>.jsonl``: each rank appends one record per finished episode (fsynced), never
  rewritten: what an interrupted evaluation resumes from (records are :class:`~lightning_vrob.metrics.EpisodeRecord`
  lines, :meth:`~lightning_vrob.metrics.EpisodeRecord.to_json`);
- ``episodes.jsonl``: at the end, every planned episode once, in plan order (the progress logs and any earlier
  ``episodes.jsonl`` merged, earlier records kept as they were); then the progress logs are removed;
- ``summary.json``: written last (:meth:`~lightning_vrob.metrics.EvalSummary.to_json`); its presence marks the
  evaluation finished.
"""

from __future__ import annotations

import hashlib
import inspect
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from lightning.pytorch.utilities import rank_zero_warn

from lightning_vrob._jsonio import read_jsonl, to_json_value
from lightning_vrob._jsonio import write_text_atomic as _write_atomic
from lightning_vrob.metrics import EpisodeRecord, EvalSummary

PARTIAL_GLOB = "episodes.partial.rank*.jsonl"


def accepted_kwargs(fn: Callable[..., Any]) -> tuple[set[str], bool]:
    """The parameter names of ``fn`` and whether it takes ``**kwargs`` (unknown signature: anything)."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return set(), True
    return set(params), any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def partial_log_path(eval_dir: Path, rank: int) -> Path:
    return eval_dir / f"episodes.partial.rank{rank}.jsonl"


def plan_hash(keys: Sequence[tuple[Any, ...]]) -> str:
    """A short content hash of the plan's episode keys (in order)."""
    return hashlib.sha1(json.dumps([list(k) for k in keys]).encode()).hexdigest()[:12]


def _resumable(path: Path, digest: str) -> bool:
    if (path / "summary.json").exists():
        return False
    try:
        meta = json.loads((path / "plan.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return meta.get("plan_hash") == digest


def open_eval_dir(base: Path, name: str, digest: str, n_episodes: int) -> tuple[Path, bool]:
    """The folder of this evaluation: an unfinished one with the same plan (resumed), else a fresh one.

    Returns:
        ``(path, resumed)``.
    """
    path, k = base / name, 0
    while path.exists() and not _resumable(path, digest):
        k += 1
        path = base / f"{name}-v{k}"
    resumed = path.exists()
    path.mkdir(parents=True, exist_ok=True)
    if not resumed:
        _write_atomic(path / "plan.json", json.dumps({"plan_hash": digest, "episodes": n_episodes}))
    return path, resumed


def done_records(
    eval_dir: Path, keys: Sequence[tuple[Any, ...]], key_of: Callable[[EpisodeRecord], tuple[Any, ...]]
) -> dict[int, EpisodeRecord]:
    """Records already written in ``eval_dir`` (``episodes.jsonl`` first, then the progress logs) by plan index.

    A record counts only when it reads as an :class:`~lightning_vrob.metrics.EpisodeRecord`, its ``plan_index`` is
    in the plan and its episode key matches the plan's episode at that index; the first record of an index wins (a
    record is never replaced).
    """
    out: dict[int, EpisodeRecord] = {}
    files = [eval_dir / "episodes.jsonl", *sorted(eval_dir.glob(PARTIAL_GLOB))]
    for f in files:
        for line in read_jsonl(f).rows:
            try:
                rec = EpisodeRecord.from_dict(line, where=str(f))
            except ValueError:
                continue  # not a record of this callback's: not done
            i = rec.plan_index
            if i is not None and 0 <= i < len(keys) and i not in out and key_of(rec) == keys[i]:
                out[i] = rec
    return out


def write_json(path: Path, value: Any) -> None:
    """Write a JSON document atomically (``to_json_value`` coercion)."""
    _write_atomic(path, json.dumps(to_json_value(value), indent=1) + "\n")


def write_records(eval_dir: Path, records: Sequence[EpisodeRecord]) -> None:
    """Write ``episodes.jsonl``: every record once by plan index, in plan order, earlier records kept.

    Records already in ``episodes.jsonl`` or in the progress logs win over ``records`` for their index (so a
    record written during the run is never replaced); the merged file replaces the old one atomically, then the
    progress logs (now contained in it) are removed.
    """
    merged: dict[int, Any] = {int(r.plan_index): r for r in records if r.plan_index is not None}
    existing_path = eval_dir / "episodes.jsonl"
    for f in [existing_path, *sorted(eval_dir.glob(PARTIAL_GLOB))]:
        for rec in read_jsonl(f).rows:
            if isinstance(rec.get("plan_index"), int) and rec["plan_index"] in merged:
                merged[rec["plan_index"]] = rec  # the record on disk, as it was written
    lines = [r.to_json() if isinstance(r, EpisodeRecord) else json.dumps(r) for r in map(merged.get, sorted(merged))]
    _write_atomic(existing_path, "".join(line + "\n" for line in lines))
    for f in eval_dir.glob(PARTIAL_GLOB):
        f.unlink(missing_ok=True)


def write_summary(eval_dir: Path, summary: EvalSummary) -> None:
    _write_atomic(eval_dir / "summary.json", summary.to_json())


def log_images(loggers: Sequence[Any], images: Mapping[str, Path], step: int) -> None:
    """Send PNG files to the loggers that take pictures: ``log_image`` (``WandbLogger`` and alike) or a
    TensorBoard ``SummaryWriter`` (``TensorBoardLogger.experiment.add_image``); other loggers are skipped."""
    if not images:
        return
    from lightning.pytorch.loggers import TensorBoardLogger

    for logger in loggers:
        log_image = getattr(logger, "log_image", None)
        try:
            if callable(log_image):
                for key, path in images.items():
                    log_image(key=key, images=[str(path)], step=step)
            elif isinstance(logger, TensorBoardLogger):
                import numpy as np
                from PIL import Image

                for key, path in images.items():
                    with Image.open(path) as im:
                        arr = np.asarray(im.convert("RGB"))
                    logger.experiment.add_image(key, arr, global_step=step, dataformats="HWC")
        except Exception as err:  # noqa: BLE001 - a logger failure must not abort training
            rank_zero_warn(f"ClosedLoopEvalCallback: logging images to {type(logger).__name__} failed: {err}")


def log_videos(
    loggers: Sequence[Any], records: Sequence[EpisodeRecord], per_condition: int, step: int, prefix: str = "val/rollout"
) -> None:
    """Send the episodes' MP4s to every logger with a ``log_video`` method (``WandbLogger``), per condition, as
    ``<prefix>/<condition>/video``."""
    if per_condition <= 0:
        return
    paths: dict[str, list[str]] = {}
    for rec in records:
        if rec.video_path and Path(rec.video_path).is_file():
            paths.setdefault(rec.condition, []).append(rec.video_path)
    for logger in loggers:
        log_video = getattr(logger, "log_video", None)
        if not callable(log_video):
            continue
        for cond, vids in paths.items():
            vids = vids[:per_condition]
            try:
                log_video(key=f"{prefix}/{cond}/video", videos=vids, step=step, format=["mp4"] * len(vids))
            except Exception as err:  # noqa: BLE001 - a logger failure must not abort training
                rank_zero_warn(f"ClosedLoopEvalCallback: {type(logger).__name__}.log_video failed: {err}")


def gather_records(records: list[EpisodeRecord], world: int) -> list[EpisodeRecord]:
    """All ranks' episode records (``torch.distributed.all_gather_object``; records are small dataclasses)."""
    import torch.distributed as dist

    if world <= 1 or not (dist.is_available() and dist.is_initialized()):
        return records
    out: list[Any] = [None] * world
    dist.all_gather_object(out, list(records))
    return [r for part in out for r in (part or [])]
