"""Several trainings of one preset side by side, then one report over all of them.

The paper's picture is a comparison (SFT against Direct AT, against SFT->Swap): the same data, model and held-out
episodes, one change per run, curves over checkpoints side by side. :func:`run_side_by_side` starts one process of
a recipe script (``recipes/qwen_oft.py``) per *arm*: the base preset, then the arm's own overrides (a YAML
mapping of the recipe's option groups, e.g. ``{at: {enabled: true, eps: 0.00784}}``), in its own run folder
``out/<arm>``. On a CPU a small-CNN training and its rollouts use about one core, so the arms share the machine's
cores instead of waiting for each other: each process gets ``cores // parallel`` torch threads and as many
rollout workers (the preset's own ``rollout.num_workers`` was chosen for a run alone). The demonstrations are
generated (or found in the cache) first, once per distinct data configuration, by the recipe's
``--prepare_data``, so two processes never write one cache folder.

Each arm's console goes to ``out/<arm>/console.log``; an interrupted comparison resumes from each arm's
``last.ckpt`` when the same command runs again, and an arm that finished (its ``summary.json`` newer than its
checkpoints) is not trained again. The report (``python -m lightning_vrob.report`` over the arms, the first arm
as the baseline of the paired tests) goes to ``out/report``; ``out/side_by_side.json`` records the commands, each
phase's wall time and each arm's exit code.

Why a process per arm and not one Trainer that trains several models: a Lightning ``Trainer`` fits one module,
and the recipe's runs must stay exactly the runs a user starts alone (same folders, checkpoints, logs, resume).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lightning_vrob._jsonio import to_json_value, write_text_atomic
from lightning_vrob.recipe._common import _fail
from lightning_vrob.recipe.config import RecipeConfig

__all__ = ["Arm", "arm_command", "plan_arms", "run_side_by_side"]

_GROUPS = tuple(f.name for f in dataclasses.fields(RecipeConfig))
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_SET_BY_LAUNCHER = {"train": ("output_dir", "run_name", "ckpt_path", "overwrite")}


@dataclasses.dataclass(frozen=True)
class Arm:
    """One training of the comparison: its name (= run folder) and its overrides of the preset."""

    name: str
    overrides: Mapping[str, Mapping[str, Any]]

    def run_dir(self, out: Path) -> Path:
        return out / self.name

    def state(self, out: Path) -> str:
        """``done`` (trained: ``summary.json`` newer than every checkpoint), ``resume`` (has ``last.ckpt``) or
        ``fresh``."""
        d = self.run_dir(out)
        last = d / "checkpoints" / "last.ckpt"
        summary = d / "summary.json"
        if summary.is_file():
            ckpts = list((d / "checkpoints").glob("*.ckpt"))
            if all(c.stat().st_mtime <= summary.stat().st_mtime for c in ckpts):
                return "done"
        return "resume" if last.is_file() else "fresh"


def plan_arms(arms: Mapping[str, Mapping[str, Any] | None]) -> list[Arm]:
    """The arms in the given order, checked: folder-safe names, overrides only of the recipe's option groups and
    never of the options the launcher sets (``train.output_dir``, ``run_name``, ``ckpt_path``, ``overwrite``).

    Raises:
        RecipeConfigError: naming ``arms`` or ``arms.<name>`` and what is wrong.

    Example:
        >>> [a.name for a in plan_arms({"sft": None, "direct_at": {"at": {"enabled": True}}})]
        ['sft', 'direct_at']
    """
    if not isinstance(arms, Mapping) or not arms:
        raise _fail("arms", f"expected a mapping of at least one arm name to its overrides, got {arms!r}")
    out = []
    for name, overrides in arms.items():
        if not isinstance(name, str) or not _NAME.match(name):
            raise _fail("arms", f"arm name {name!r} is not a folder name (letters, digits, '_', '.', '-')")
        overrides = {} if overrides is None else overrides
        if not isinstance(overrides, Mapping):
            raise _fail(f"arms.{name}", f"expected a mapping of option groups, got {overrides!r}")
        for group, values in overrides.items():
            if group not in _GROUPS:
                raise _fail(f"arms.{name}", f"unknown option group {group!r}; expected one of {list(_GROUPS)}")
            if not isinstance(values, Mapping):
                raise _fail(f"arms.{name}.{group}", f"expected a mapping of options, got {values!r}")
            taken = sorted(set(values) & set(_SET_BY_LAUNCHER.get(group, ())))
            if taken:
                raise _fail(f"arms.{name}.{group}", f"{taken} are set by the launcher (out, arm name, resume)")
        out.append(Arm(name, {g: dict(v) for g, v in overrides.items()}))
    return out


def arm_command(
    recipe: Path,
    preset: Path,
    arm: Arm,
    out: Path,
    *,
    threads: int,
    extra: Sequence[str] = (),
    resume: bool = False,
    prepare: bool = False,
) -> list[str]:
    """The recipe command of ``arm`` (its overrides written to ``out/<arm>/arm.yaml`` first): ``resume`` adds
    ``--train.ckpt_path last``, ``prepare`` ``--prepare_data true``."""
    import yaml

    d = arm.run_dir(out)
    d.mkdir(parents=True, exist_ok=True)
    overlay = d / "arm.yaml"
    overlay.write_text(yaml.safe_dump(json.loads(json.dumps(dict(arm.overrides))), sort_keys=False))
    cmd = [sys.executable, str(recipe), "--config", str(preset), "--config", str(overlay)]
    cmd += ["--train.output_dir", str(out), "--train.run_name", arm.name, "--rollout.num_workers", str(threads)]
    cmd += ["--train.ckpt_path", "last"] if resume else []
    return [*cmd, *extra, *(["--prepare_data", "true"] if prepare else [])]


def _env(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    return env


def _prepare(recipe: Path, preset: Path, arms: Sequence[Arm], out: Path, extra: Sequence[str], threads: int) -> None:
    """Generate (or find) each distinct data configuration's demos once, one arm after another."""
    seen: set[str] = set()
    for arm in arms:
        key = json.dumps(arm.overrides.get("data", {}), sort_keys=True)
        if key in seen:
            continue
        seen.add(key)
        resume = arm.state(out) == "resume"
        cmd = arm_command(recipe, preset, arm, out, threads=threads, extra=extra, resume=resume, prepare=True)
        print(f"[{arm.name}] demonstrations: {' '.join(cmd[1:])}", flush=True)
        rc = subprocess.run(cmd, env=_env(threads)).returncode
        if rc != 0:
            raise RuntimeError(f"arm {arm.name!r}: preparing its demonstrations exited with code {rc}")


def _last_step(run_dir: Path) -> int | None:
    steps = [int(m.group(1)) for p in (run_dir / "checkpoints").glob("*.ckpt") if (m := re.search(r"(\d+)", p.stem))]
    return max(steps) if steps else None


def run_side_by_side(
    preset: str | os.PathLike,
    arms: Mapping[str, Mapping[str, Any] | None],
    *,
    recipe: str | os.PathLike | None = None,
    out: str | os.PathLike | None = None,
    parallel: int | None = None,
    overwrite: bool = False,
    extra: Sequence[str] = (),
    report: bool = True,
    status_every_s: float = 120.0,
) -> dict[str, Any]:
    """Train every arm of ``preset`` side by side (resuming what an earlier call left), then report over them.

    Args:
        preset: the base preset (YAML) every arm starts from.
        arms: ``{name: overrides}`` in order; the first arm is the report's baseline. ``overrides`` is a mapping
            of option groups (``{at: {enabled: true}}``) or None for the preset as it is.
        recipe: the recipe script (default: ``recipes/qwen_oft.py`` beside this checkout's ``src``).
        out: the comparison's folder (default ``runs/<preset name>``): arm ``a`` trains in ``out/a``.
        parallel: arms trained at the same time (default: as many as there are arms, at most the cores).
        overwrite: delete every arm's folder first and train it afresh, finished arms included.
        extra: more recipe options for every arm (``["--train.max_steps", "300"]``).
        report: write ``out/report`` (tables, ``curves.png``, reliance maps) when the arms are done.
        status_every_s: seconds between the one-line progress reports.

    Returns:
        This call's record, the last entry of ``calls`` in ``out/side_by_side.json``: each arm's state when the
        call began (``fresh``, ``resume``, ``done``), command, exit code and wall time, the demo preparation's and
        the report's wall time, the report's files and every evaluated checkpoint's ``k/n`` per condition.

    Raises:
        RecipeConfigError: a bad arm (see :func:`plan_arms`), ``parallel`` < 1 or a missing preset or recipe.
        RuntimeError: preparing the demonstrations failed (no arm was started).
    """
    t0 = time.perf_counter()
    planned = plan_arms(arms)
    preset = Path(preset)
    if not preset.is_file():
        raise _fail("preset", f"no such file: {str(preset)!r}")
    recipe = Path(recipe) if recipe is not None else Path(__file__).resolve().parents[3] / "recipes" / "qwen_oft.py"
    if not recipe.is_file():
        raise _fail("recipe", f"no such file: {str(recipe)!r}")
    cores = os.cpu_count() or 1
    parallel = min(len(planned), cores) if parallel is None else parallel
    if not isinstance(parallel, int) or parallel < 1:
        raise _fail("parallel", f"expected an int >= 1, got {parallel!r}")
    threads = max(1, cores // parallel)
    out = Path(out) if out is not None else Path("runs") / preset.stem
    out.mkdir(parents=True, exist_ok=True)
    if overwrite:  # the launcher empties the arms' folders itself: the recipe's own overwrite would delete the
        for arm in planned:  # console log and arm.yaml the launcher has just written there
            if arm.run_dir(out).is_dir():
                print(f"[{arm.name}] overwrite: deleting {arm.run_dir(out)}", flush=True)
                shutil.rmtree(arm.run_dir(out))
    record: dict[str, Any] = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "out": str(out), "parallel": parallel,
                              "threads_per_arm": threads, "arms": {}}  # fmt: skip

    t = time.perf_counter()
    todo = [a for a in planned if a.state(out) != "done"]
    if todo:
        _prepare(recipe, preset, todo, out, extra, threads)
    record["prepare_s"] = round(time.perf_counter() - t, 1)

    queue = list(todo)
    for arm in planned:
        if arm not in todo:
            print(f"[{arm.name}] done earlier ({arm.run_dir(out) / 'summary.json'}): not trained again", flush=True)
            record["arms"][arm.name] = {"state": "done", "returncode": 0, "wall_s": 0.0}
    running: dict[str, tuple[subprocess.Popen, float, Any]] = {}
    last_status = time.perf_counter()
    try:
        while queue or running:
            while queue and len(running) < parallel:
                arm = queue.pop(0)
                state = arm.state(out)
                cmd = arm_command(recipe, preset, arm, out, threads=threads, extra=extra, resume=state == "resume")
                log = (arm.run_dir(out) / "console.log").open("a")
                print(f"[{arm.name}] {state}: {' '.join(cmd[1:])}  (console: {log.name})", flush=True)
                proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=_env(threads))
                running[arm.name] = (proc, time.perf_counter(), log)
                record["arms"][arm.name] = {"state": state, "command": cmd[1:]}
            time.sleep(1.0)
            for name, (proc, start, log) in list(running.items()):
                if proc.poll() is None:
                    continue
                log.close()
                del running[name]
                wall = round(time.perf_counter() - start, 1)
                record["arms"][name].update(returncode=proc.returncode, wall_s=wall)
                verdict = "finished" if proc.returncode == 0 else f"FAILED (exit code {proc.returncode})"
                print(f"[{name}] {verdict} in {wall:.0f} s", flush=True)
            if running and time.perf_counter() - last_status >= status_every_s:
                last_status = time.perf_counter()
                shown = ", ".join(f"{n} at step {_last_step(out / n) or 0}" for n in running)
                print(f"[side by side] {time.perf_counter() - t0:.0f} s: {shown}", flush=True)
    except BaseException:  # Ctrl-C or a kill: stop the arms; each resumes from its last.ckpt on the next call
        for proc, _, _log in running.values():
            proc.send_signal(signal.SIGTERM)
        for proc, _, log in running.values():
            proc.wait()
            log.close()
        print("[side by side] stopped: run the same command again to resume every arm", flush=True)
        raise

    if report:
        t = time.perf_counter()
        record["report"] = _report(planned, out)
        record["report_s"] = round(time.perf_counter() - t, 1)
    record["wall_s"] = round(time.perf_counter() - t0, 1)
    _append_call(out / "side_by_side.json", preset, recipe, record)
    return record


def _append_call(path: Path, preset: Path, recipe: Path, record: dict[str, Any]) -> None:
    """Add this call to ``side_by_side.json`` (``calls``: one entry per call, so a resumed comparison keeps the
    wall times of the calls before it), written atomically."""
    calls: list[Any] = []
    if path.is_file():
        try:
            calls = list(json.loads(path.read_text()).get("calls", []))
        except (ValueError, AttributeError):
            calls = []  # a torn or foreign file: start the history again rather than fail after the training
    doc = {"preset": str(preset), "recipe": str(recipe), "calls": [*calls, record]}
    write_text_atomic(path, json.dumps(to_json_value(doc), indent=2) + "\n")


def _report(arms: Sequence[Arm], out: Path) -> dict[str, Any]:
    """Tables and plots over the arms that have a run folder (the first arm as the paired tests' baseline)."""
    from lightning_vrob.report.build import write_report
    from lightning_vrob.report.loading import load_runs

    present = [a for a in arms if (a.run_dir(out) / "config.json").is_file()]
    if not present:
        return {"files": {}, "note": "no arm has a run folder"}
    runs = load_runs([a.run_dir(out) for a in present], names=[a.name for a in present])
    baseline = present[0].name if len(present) > 1 and not runs[0].rollouts.empty else None
    files = write_report(runs, out / "report", baseline=baseline)
    return {"files": {k: str(v) for k, v in files.items()}, "baseline": baseline, "success": _success(runs)}


def _success(runs: Sequence[Any]) -> dict[str, dict[str, dict[str, str]]]:
    """``{arm: {step: {condition: "k/n"}}}`` of every evaluated checkpoint."""
    table: dict[str, dict[str, dict[str, str]]] = {}
    for run in runs:
        df = run.rollouts
        if df.empty:
            continue
        df = df[df["global_step"].notna()]
        for (step, cond), g in df.groupby(["global_step", "condition"], sort=True):
            table.setdefault(run.name, {}).setdefault(str(int(step)), {})[str(cond)] = (
                f"{int(g['success'].sum())}/{len(g)}"
            )
    return table
