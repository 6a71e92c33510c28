"""Reading run directories: rollout JSONL files, closed-loop ``summary.json`` files, CSV logs, the run config.

A run directory is searched recursively for

- rollout JSONL files (``**/*.jsonl``), one episode per line with at least ``suite``, ``task_id``,
  ``init_state``, ``condition``, ``seed``, ``success``, ``steps``, ``wall_s``, ``error`` and ``global_step``
  (the training step of the evaluated checkpoint). When ``global_step`` is missing it is read from a
  ``summary.json`` beside the file (``"step"``, as :class:`~lightning_vrob.callbacks.ClosedLoopEvalCallback`
  writes it), else from a ``...step=S`` folder name such as ``closed_loop/epoch=0-step=500/episodes.jsonl``,
  else the file is one evaluation. Episode-spec fields may also sit in a nested ``spec`` object. A torn last
  line (a run still writing) is skipped with a note, and so are lines that are not episodes; an episode with
  an ``error`` counts as a failure; an episode recorded twice (same spec and ``global_step``, e.g. a resumed
  evaluation) counts once.
- Lightning ``CSVLogger`` files (``**/metrics.csv``; sparse rows with ``step``, ``epoch`` and metric columns),
  concatenated in natural path order (``version_2`` before ``version_10``) with the later value winning
  where steps repeat.
- the recipe's ``config.json`` (the resolved configuration), for the attacked views of a run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from lightning_vrob._jsonio import NOT_OBJECT, read_jsonl
from lightning_vrob.metrics import EpisodeRecord

__all__ = ["ROLLOUT_FIELDS", "RunData", "load_run", "load_runs", "read_rollouts_jsonl"]

ROLLOUT_FIELDS: tuple[str, ...] = (
    "suite",
    "task_id",
    "init_state",
    "condition",
    "seed",
    "severity",
    "success",
    "steps",
    "wall_s",
    "error",
    "global_step",
    "variant",
    "start",
)
"""Episode fields kept from the JSONL records (missing ones are null)."""

EPISODE_KEY: tuple[str, ...] = ("suite", "task_id", "init_state", "seed", "severity", "variant", "start")
"""Fields that identify one episode of the plan across conditions (and across runs evaluated on one plan); the
``variant`` is None except for LIBERO-Plus's official variants, where it names the task; ``start`` is None or
``"fixed"`` for a benchmark init state, ``"fresh"`` for a sampled placement."""

_DEDUPE_KEY = (*EPISODE_KEY, "condition", "global_step")
_PATH_STEP = re.compile(r"(?:^|[-_])step=(\d+)(?:$|[-_.])")


@dataclasses.dataclass
class RunData:
    """Everything :func:`load_run` found in one run directory.

    Attributes:
        name: run name (the directory name unless given).
        path: the run directory.
        rollouts: one row per episode, columns :data:`ROLLOUT_FIELDS` plus ``crashed`` (bool) and ``file``;
            ``success`` is False for crashed episodes; ``global_step`` is a nullable integer.
        metrics: the CSV log rows (``step`` plus metric columns), ``step``-sorted, file order kept within a step.
        files: the rollout and metrics files read.
        notes: what was skipped or assumed (torn lines, non-episode JSONL files, duplicates).
        config: the run's ``config.json`` (the recipe's resolved configuration), ``{}`` when there is none.
    """

    name: str
    path: Path
    rollouts: pd.DataFrame
    metrics: pd.DataFrame
    files: list[Path] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)
    config: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def at_views(self) -> str | None:
        """The views Fast-AT attacked (``both``, ``third``, ``wrist``), ``none`` without AT, None when unknown.

        Read from the recipe's ``config.json`` (``at.enabled``, ``at.views``).
        """
        at = self.config.get("at")
        if not isinstance(at, Mapping) or "enabled" not in at:
            return None
        return str(at.get("views", "both")) if at["enabled"] else "none"

    @property
    def steps(self) -> list[int]:
        """Sorted checkpoints (``global_step``) that have rollouts."""
        if self.rollouts.empty:
            return []
        return sorted(int(s) for s in self.rollouts["global_step"].dropna().unique())

    def select(self, step: int | None = None) -> tuple[pd.DataFrame, int | None]:
        """Rollouts of one evaluation: ``step`` (None: the latest) and the step actually used.

        A run whose rollouts carry no ``global_step`` is a single evaluation, used whatever ``step`` is.

        Raises:
            ValueError: ``step`` was given and the run has no rollouts at it (the message lists its steps).
        """
        steps = self.steps
        if not steps:
            return self.rollouts, None
        if step is None:
            step = steps[-1]
        elif step not in steps:
            raise ValueError(f"step: run {self.name!r} has no rollouts at global_step {step}; its steps are {steps}")
        return self.rollouts[(self.rollouts["global_step"] == step).fillna(False).astype(bool)], step

    def metric_at(self, metric: str, step: int) -> float:
        """The CSV-logged value of ``metric`` for the validation that evaluated checkpoint ``step``; nan if none.

        Lightning's ``CSVLogger`` writes what a validation after optimiser step ``S`` logs under ``step = S - 1``
        (measured with Lightning 2.6: a validation at ``trainer.global_step == 2`` is logged at step 1) while
        the closed-loop folders are named after ``trainer.global_step``; so the row at ``step`` is read, else the
        row at ``step - 1`` (the last value where a step repeats).
        """
        m = self.metrics
        if metric not in m.columns:
            return math.nan
        for s in (step, step - 1):
            vals = pd.to_numeric(m.loc[m["step"] == s, metric], errors="coerce").dropna()
            if not vals.empty:
                return float(vals.iloc[-1])
        return math.nan

    def filter_suites(self, suites: Sequence[str]) -> RunData:
        """A copy keeping only the rollouts of ``suites``."""
        return dataclasses.replace(self, rollouts=self.rollouts[self.rollouts["suite"].isin(list(suites))])


def _natural_key(path: Path) -> tuple[Any, ...]:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(path)))


def _step_from_path(rel: Path) -> int | None:
    """``S`` of the deepest ``...step=S`` folder (Lightning's ``epoch=E-step=S`` naming) in ``rel``, else None."""
    for part in reversed(rel.parent.parts):
        m = _PATH_STEP.search(part)
        if m:
            return int(m.group(1))
    return None


def _as_bool(value: Any) -> bool:
    if isinstance(value, str):
        return value.strip().lower() in ("true", "1", "yes", "y", "t")
    if value is None:
        return False
    try:
        return bool(value) and not (isinstance(value, float) and math.isnan(value))
    except (TypeError, ValueError):
        return False


def _as_step(value: Any) -> int | None:
    if value is None or isinstance(value, bool):
        return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    return int(f) if math.isfinite(f) else None


def read_rollouts_jsonl(path: str | Path) -> tuple[list[dict[str, Any]], list[str]]:
    """Episode records of one JSONL file and notes on the lines skipped.

    A line that does not parse is skipped: silently noted as a torn last line when it is the final line
    and the file does not end with a newline, otherwise noted as invalid. JSON lines that are not
    objects with ``condition`` and ``success`` are skipped and counted.

    Returns:
        ``(records, notes)``; records are flat dicts (a nested ``spec`` is merged in, outer fields win).

    Raises:
        FileNotFoundError: ``path`` does not exist.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"path: expected an existing JSONL file, got {str(path)!r}")
    read = read_jsonl(path)
    records: list[dict[str, Any]] = []
    notes = [f"{path}: line {i}: {why} skipped" for i, why in read.skipped if why != NOT_OBJECT]
    other = len(read.skipped) - len(notes)
    for i, obj in zip(read.line_numbers, read.rows, strict=True):
        if isinstance(obj.get("spec"), Mapping):
            obj = {**obj["spec"], **{k: v for k, v in obj.items() if k != "spec"}}
        if "condition" not in obj or "success" not in obj:
            other += 1
            continue
        obj["_line"] = i
        records.append(obj)
    if other and records:
        notes.append(f"{path}: {other} line(s) without 'condition'/'success' skipped")
    elif other:
        notes.append(f"{path}: not a rollout file (no line has 'condition' and 'success'), ignored")
    return records, notes


def _rollout_frame(records: list[dict[str, Any]]) -> pd.DataFrame:
    rows = []
    for r in records:
        # read once as the metrics' record (crashed and success as they count them); a record without a suite is
        # read as suite "", success and the step leniently
        suite = "" if r.get("suite") is None else str(r["suite"])
        where = f"{r.get('_file')}: line {r.get('_line')}"
        lenient = {"suite": suite, "success": _as_bool(r.get("success")), "global_step": _as_step(r.get("global_step"))}
        rec = EpisodeRecord.from_dict({**r, **lenient}, where=where)
        row = {k: r.get(k) for k in ROLLOUT_FIELDS}
        row.update(crashed=rec.crashed, success=rec.success, condition=rec.condition, suite=rec.suite)
        row["global_step"], row["file"] = rec.global_step, r.get("_file")
        rows.append(row)
    df = pd.DataFrame(rows, columns=[*ROLLOUT_FIELDS, "crashed", "file"])
    df["global_step"] = pd.array(df["global_step"].tolist(), dtype="Int64")
    df["success"] = df["success"].astype(bool)
    df["crashed"] = df["crashed"].astype(bool)
    return df


def _dedupe(df: pd.DataFrame) -> tuple[pd.DataFrame, int]:
    required = ["suite", "task_id", "init_state", "condition", "seed"]
    if df.empty:
        return df, 0
    keyed = df[required].notna().all(axis=1)
    keys = pd.Series(
        ["\x1f".join(map(repr, row)) for row in df[list(_DEDUPE_KEY)].itertuples(index=False)], index=df.index
    )
    dup = keyed & keys.duplicated(keep="last")
    return df[~dup], int(dup.sum())


def _read_metrics_csv(path: Path) -> tuple[pd.DataFrame | None, str | None]:
    try:
        df = pd.read_csv(path)
    except pd.errors.EmptyDataError:
        return None, f"{path}: empty, ignored"
    except pd.errors.ParserError:
        df = pd.read_csv(path, engine="python", on_bad_lines="skip")
    if "step" not in df.columns:
        return None, f"{path}: no 'step' column (columns {list(df.columns)[:8]}), ignored"
    df["step"] = pd.to_numeric(df["step"], errors="coerce")
    return df[df["step"].notna()], None


def load_run(run_dir: str | Path, name: str | None = None, *, dedupe: bool = True) -> RunData:
    """Read the rollout JSONL files and CSV logs under ``run_dir`` (recursively).

    Args:
        run_dir: the run directory (e.g. a Lightning ``version_N`` folder or the folder above it).
        name: run name (default: the directory's name).
        dedupe: count an episode recorded twice (same spec fields and ``global_step``) once, keeping the last.

    Returns:
        The :class:`RunData`.

    Raises:
        FileNotFoundError: ``run_dir`` does not exist or is not a directory.
        ValueError: ``run_dir`` holds neither an episode JSONL file nor a ``metrics.csv``.
    """
    path = Path(run_dir)
    if not path.is_dir():
        raise FileNotFoundError(f"run_dir: {str(run_dir)!r} is not an existing directory")
    name = name or path.resolve().name
    notes: list[str] = []
    files: list[Path] = []
    records: list[dict[str, Any]] = []
    for f in sorted(path.rglob("*.jsonl"), key=_natural_key):
        if f.is_file():
            recs, file_notes = _read_episode_file(f, path)
            notes += file_notes
            if recs:
                files.append(f)
                records += recs
    rollouts = _rollout_frame(records)
    if dedupe:
        rollouts, n_dup = _dedupe(rollouts)
        if n_dup:
            notes.append(f"{path}: {n_dup} duplicate episode record(s) counted once")
    n_nostep = int(rollouts["global_step"].isna().sum()) if not rollouts.empty else 0
    if n_nostep and n_nostep < len(rollouts):
        notes.append(f"{path}: {n_nostep} episode(s) without global_step are left out of per-step tables")
    frames = []
    for f in sorted(path.rglob("metrics.csv"), key=_natural_key):
        df, note = _read_metrics_csv(f)
        if note:
            notes.append(note)
        if df is not None:
            files.append(f)
            frames.append(df)
    metrics = pd.concat(frames, ignore_index=True, sort=False) if frames else pd.DataFrame({"step": []})
    metrics = metrics.sort_values("step", kind="stable").reset_index(drop=True)
    if not records and not frames:
        raise ValueError(f"run_dir: no rollout *.jsonl file and no metrics.csv found under {str(path)!r}")
    config = _read_config(path, notes)
    return RunData(name, path, rollouts, metrics, files=files, notes=notes, config=config)


def _read_json(path: Path, notes: list[str]) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        notes.append(f"{path}: unreadable ({type(err).__name__}), ignored")
        return None


def _read_episode_file(f: Path, root: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """Records of one JSONL file with ``global_step`` filled in from ``summary.json`` or the folder name."""
    recs, notes = read_rollouts_jsonl(f)
    if not recs:
        return recs, notes
    rel = f.relative_to(root)
    summary_path = f.parent / "summary.json"
    summary = _read_json(summary_path, notes) if summary_path.is_file() else None
    summary = summary if isinstance(summary, Mapping) else {}
    step, source = _as_step(summary.get("step")), "summary.json"
    if step is None:
        step, source = _step_from_path(rel), "the folder name"
    n_inferred = 0
    for r in recs:
        r["_file"] = str(rel)
        if _as_step(r.get("global_step")) is None and step is not None:
            r["global_step"] = step
            n_inferred += 1
    if n_inferred and source != "summary.json":  # the callback's own record of the step needs no note
        notes.append(f"{f}: global_step {step} of {n_inferred} episode(s) read from {source}")
    counts = summary.get("counts")
    if isinstance(counts, Mapping):
        expected = sum(float(c.get("episodes", 0)) for c in counts.values() if isinstance(c, Mapping))
        if expected != len(recs):
            notes.append(f"{f}: {len(recs)} episode record(s), but {summary_path.name} counts {expected:g}")
    return recs, notes


def _read_config(path: Path, notes: list[str]) -> dict[str, Any]:
    """The recipe's ``config.json`` in ``path`` (else the shallowest one below it), ``{}`` when none."""
    found = sorted(path.rglob("config.json"), key=lambda p: (len(p.parts), _natural_key(p)))
    for f in found:
        cfg = _read_json(f, notes)
        if isinstance(cfg, dict):
            return cfg
    return {}


def _unique_names(paths: Sequence[Path]) -> list[str]:
    """Directory names, lengthened with parent folders where two runs would share a name."""
    parts = [p.resolve().parts for p in paths]
    depth = [1] * len(paths)
    for _ in range(max((len(p) for p in parts), default=1)):
        names = ["/".join(p[-d:]) for p, d in zip(parts, depth, strict=True)]
        clash = {n for n in names if names.count(n) > 1}
        if not clash:
            return names
        depth = [d + 1 if n in clash else d for n, d in zip(names, depth, strict=True)]
    return [str(p) for p in paths]


def load_runs(
    run_dirs: Sequence[str | Path], names: Sequence[str] | None = None, *, dedupe: bool = True
) -> list[RunData]:
    """:func:`load_run` for several directories; default names are the directory names, made unique.

    Raises:
        ValueError: ``names`` has a different length than ``run_dirs`` or repeats a name.
    """
    if names is not None:
        if len(names) != len(run_dirs):
            raise ValueError(
                f"names: expected {len(run_dirs)} names (one per run dir), got {len(names)}: {list(names)}"
            )
        if len(set(names)) != len(names):
            raise ValueError(f"names: expected distinct names, got {list(names)}")
    else:
        names = _unique_names([Path(d) for d in run_dirs])
    return [load_run(d, n, dedupe=dedupe) for d, n in zip(run_dirs, names, strict=True)]
