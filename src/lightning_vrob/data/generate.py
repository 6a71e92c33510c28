"""Generate LIBERO-layout demonstrations with the scripted expert, cheaply and resumably.

Cost model: the expert simulates *without* rendering and stores the flattened MuJoCo state before every action;
only a successful episode is rendered afterwards, by replaying its stored states
(``sim.set_state_from_flattened`` + ``forward`` + render, no physics), two 128 px frames per kept step.

Output: one file per task, named like LIBERO, ``<task_name>_demo.hdf5``, in ``out``::

    data                      attrs: problem_info (JSON, with language_instruction), env_args (JSON), env_name,
                                     bddl_file_name, bddl_file_content, macros_image_convention, num_demos, total
    data/demo_i               attrs: num_samples, init_state, init_state_index
    data/demo_i/obs/agentview_rgb     (N, H, W, 3) uint8, upside down as robosuite renders (LIBERO's convention)
    data/demo_i/obs/eye_in_hand_rgb   (N, H, W, 3) uint8, upside down
    data/demo_i/obs/ee_states         (N, 6) ee pos + axis-angle;  obs/ee_pos (N, 3), obs/ee_ori (N, 3)
    data/demo_i/obs/gripper_states    (N, 2);  obs/joint_states (N, 7)
    data/demo_i/actions (N, 7), states (N, D), robot_states (N, 9), rewards (N,), dones (N,)

Render detail: ``mesh_detail`` (``"full"`` or a face budget per visual mesh, see
:class:`lightning_vrob.sim.envs.SimEnv`) is recorded in the generator attribute (``mesh_detail``: ``"full"`` or
``"faces<=N"``) and on every demo; a task file or part file made at another detail is never mixed in (the run
refuses, naming the file). Physics, and therefore every action and state, is the same at any detail; only the
frames differ.

Resumable: every successful episode is first written to its own part file
(``out/.parts/<task_name>/init_XXX.hdf5``, written to a temporary name, fsynced, then renamed), and every
attempt is appended to ``attempts.jsonl`` there; a rerun skips finished and failed init states and merges the
parts into the task file (again via a temporary file and an atomic rename). A killed run loses at most the
episode in flight. Only successful episodes are kept.

CLI::

    python -m lightning_vrob.data.generate --suite libero_object --tasks 0-9 --episodes-per-task 5 \\
        --image-size 128 --out data/libero_object
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import queue
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lightning_vrob._checks import is_int, is_real
from lightning_vrob._jsonio import read_jsonl

_PARTS = ".parts"
_ATTEMPTS = "attempts.jsonl"
GENERATOR_VERSION = "lightning_vrob.sim.expert/1"


@dataclass
class TaskReport:
    """What happened for one task.

    Attributes:
        suite: suite name.
        task_id: task index.
        name: task name (file stem without ``_demo``).
        path: the task's HDF5 file ("" when no demo was kept).
        kept: demos in the task file.
        attempted: expert episodes run (this call and earlier ones).
        succeeded: successful expert episodes (this call and earlier ones).
        new: demos added by this call.
        failures: ``{init_state_index: reason}`` of failed attempts.
        wall_s: seconds spent on this task in this call.
        init_states: benchmark init states the kept demos start from (ascending).
    """

    suite: str
    task_id: int
    name: str
    path: str = ""
    kept: int = 0
    attempted: int = 0
    succeeded: int = 0
    new: int = 0
    failures: dict[int, str] = field(default_factory=dict)
    wall_s: float = 0.0
    init_states: list[int] = field(default_factory=list)


def parse_tasks(spec: str | Sequence[int], name: str = "tasks") -> list[int]:
    """``"0-9"``, ``"0,3,5"``, ``"2"`` or ``"0-2,7"`` -> sorted unique ids (task ids, init states; ``name`` is the
    argument named in errors).

    Raises:
        ValueError: malformed ``spec``.
    """
    if not isinstance(spec, str):
        ids = [int(t) for t in spec]
    else:
        ids = []
        for part in spec.replace(" ", "").split(","):
            if not part:
                continue
            try:
                if "-" in part:
                    lo, hi = part.split("-", 1)
                    if int(hi) < int(lo):
                        raise ValueError
                    ids.extend(range(int(lo), int(hi) + 1))
                else:
                    ids.append(int(part))
            except ValueError:
                raise ValueError(f"{name}: expected ids like '0-9' or '0,3,5', got {spec!r}") from None
    if not ids or min(ids) < 0:
        raise ValueError(f"{name}: expected non-negative ids, got {spec!r}")
    return sorted(set(ids))


# ------------------------------------------------------------------------------------------------ file helpers
def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _atomic_h5(path: Path, write: Callable[[Any], None]) -> None:
    import h5py

    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            write(f)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


def _append_jsonl(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(record) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def _compression(name: str | None) -> dict[str, Any]:
    if name in (None, "", "none"):
        return {}
    if name == "lzf":
        return {"compression": "lzf"}
    if name == "gzip":
        return {"compression": "gzip", "compression_opts": 4}
    raise ValueError(f"compression: expected 'lzf', 'gzip' or 'none', got {name!r}")


def _write_episode(g: Any, ep: dict[str, np.ndarray], attrs: dict[str, Any], comp: dict[str, Any]) -> None:
    obs = g.create_group("obs")
    n = ep["actions"].shape[0]
    for key in ("agentview_rgb", "eye_in_hand_rgb"):
        img = ep[key]
        obs.create_dataset(key, data=img, chunks=(1, *img.shape[1:]) if n else None, **comp)
    for key in ("ee_states", "ee_pos", "ee_ori", "gripper_states", "joint_states"):
        obs.create_dataset(key, data=ep[key])
    for key in ("actions", "states", "robot_states", "rewards", "dones"):
        g.create_dataset(key, data=ep[key])
    for k, v in attrs.items():
        g.attrs[k] = v


# ------------------------------------------------------------------------------------------------ per task
def _task_attrs(
    info: Any, image_size: int, wait_steps: int, fast_render: bool, mesh_detail: str = "full"
) -> dict[str, Any]:
    from libero.libero.envs.bddl_utils import get_problem_info

    problem = get_problem_info(info.bddl_file)
    problem["language_instruction"] = info.instruction
    env_kwargs = {
        "bddl_file_name": info.bddl_file,
        "robots": ["Panda"],
        "controller": "OSC_POSE",
        "control_freq": 20,
        "camera_names": ["agentview", "robot0_eye_in_hand"],
        "camera_heights": image_size,
        "camera_widths": image_size,
        "hard_reset": False,
        "ignore_done": True,
    }
    env_args = {
        "type": 1,
        "env_name": problem["problem_name"],
        "problem_name": problem["problem_name"],
        "bddl_file": info.bddl_file,
        "env_kwargs": env_kwargs,
    }
    generator = {
        "generator": GENERATOR_VERSION,
        "suite": info.suite,
        "task_id": info.task_id,
        "task_name": info.name,
        "image_size": image_size,
        "wait_steps": wait_steps,
        "fast_render": fast_render,
        "mesh_detail": mesh_detail,
    }
    return {
        "env_name": problem["problem_name"],
        "problem_info": json.dumps(problem),
        "env_args": json.dumps(env_args),
        "bddl_file_name": info.bddl_file,
        "bddl_file_content": Path(info.bddl_file).read_text(encoding="utf-8"),
        "macros_image_convention": "opengl",
        "lightning_vrob_generator": json.dumps(generator),
    }


def render_episode_frames(env: Any, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Render both cameras for stored states (no physics): (N,H,W,3) uint8 each, upside down like LIBERO."""
    n, size = len(states), env.image_size
    third = np.empty((n, size, size, 3), dtype=np.uint8)
    wrist = np.empty((n, size, size, 3), dtype=np.uint8)
    for i, state in enumerate(states):
        env.set_state(state)
        frames = env.render_raw(("third", "wrist"))
        third[i], wrist[i] = frames["third"], frames["wrist"]
    return third, wrist


def _episode_arrays(env: Any, ep: Any) -> dict[str, np.ndarray]:
    third, wrist = render_episode_frames(env, ep.states)
    n = ep.steps
    rewards = np.zeros(n, dtype=np.uint8)
    dones = np.zeros(n, dtype=np.uint8)
    if n:
        rewards[-1] = 1
        dones[-1] = 1
    return {
        "agentview_rgb": third,
        "eye_in_hand_rgb": wrist,
        "ee_states": ep.ee_states,
        "ee_pos": ep.ee_states[:, :3],
        "ee_ori": ep.ee_states[:, 3:],
        "gripper_states": ep.gripper_states,
        "joint_states": ep.joint_states,
        "actions": ep.actions,
        "states": ep.states,
        "robot_states": ep.robot_states,
        "rewards": rewards,
        "dones": dones,
    }


def _recorded_detail(path: Path) -> str | None:
    """The mesh detail a task file (generator attribute) or part file (demo attribute) was rendered at; None when
    the file is absent or unreadable. Files written before the detail was recorded are ``"full"``."""
    import h5py

    if not path.exists():
        return None
    try:
        with h5py.File(path, "r") as f:
            data = f["data"]
            gen = data.attrs.get("lightning_vrob_generator")
            if gen is not None:
                return str(json.loads(gen).get("mesh_detail", "full"))
            demo = data.get("demo_0")
            return "full" if demo is None else str(demo.attrs.get("mesh_detail", "full"))
    except (OSError, KeyError, ValueError):
        return None


def _check_detail(files: Sequence[Path], detail: str) -> None:
    for path in files:
        got = _recorded_detail(path)
        if got is not None and got != detail:
            raise ValueError(
                f"mesh_detail: {str(path)!r} holds demos rendered at mesh detail {got!r}, this run renders at "
                f"{detail!r}; demos of two details are never mixed: use another output folder (the recipe's demo "
                "cache is keyed by the detail) or the detail that file was made at"
            )


def _existing_indices(task_file: Path) -> dict[int, str]:
    """init_state_index -> demo key in an existing task file (empty when absent or unreadable)."""
    import h5py

    if not task_file.exists():
        return {}
    try:
        with h5py.File(task_file, "r") as f:
            out = {}
            for key in f["data"]:
                idx = f["data"][key].attrs.get("init_state_index")
                if idx is not None:
                    out[int(idx)] = key
            return out
    except (OSError, KeyError):
        return {}


def _assemble(task_file: Path, parts_dir: Path, attrs: dict[str, Any]) -> int:
    """Merge the existing task file and the part files into a new task file (atomic). Returns the demo count."""
    import h5py

    parts = sorted(parts_dir.glob("init_*.hdf5")) if parts_dir.exists() else []
    existing = _existing_indices(task_file)
    if not parts:
        return len(existing)
    sources: dict[int, tuple[Path, str]] = {i: (task_file, f"data/{k}") for i, k in existing.items()}
    for p in parts:
        sources[int(p.stem.split("_")[1])] = (p, "data/demo_0")
    tmp_src = None
    if task_file.exists():  # read from a copy: the new file replaces the old one
        tmp_src = task_file.with_name(f".{task_file.name}.src{os.getpid()}")
        shutil.copyfile(task_file, tmp_src)
        sources = {i: ((tmp_src if p == task_file else p), k) for i, (p, k) in sources.items()}

    def write(f: Any) -> None:
        data = f.create_group("data")
        total = 0
        handles: dict[Path, Any] = {}
        try:
            for j, idx in enumerate(sorted(sources)):
                path, key = sources[idx]
                if path not in handles:
                    handles[path] = h5py.File(path, "r")
                src = handles[path][key]
                f.copy(src, data, name=f"demo_{j}")
                data[f"demo_{j}"].attrs["init_state_index"] = idx
                total += int(src["actions"].shape[0])
        finally:
            for h in handles.values():
                h.close()
        for k, v in attrs.items():
            data.attrs[k] = v
        data.attrs["num_demos"] = len(sources)
        data.attrs["total"] = total

    try:
        _atomic_h5(task_file, write)
    finally:
        if tmp_src is not None and tmp_src.exists():
            tmp_src.unlink()
    for p in parts:
        p.unlink()
    return len(sources)


def generate_task(
    suite: str,
    task_id: int,
    episodes: int,
    out_dir: str | os.PathLike,
    *,
    image_size: int = 128,
    max_attempts: int | None = None,
    seed: int = 0,
    compression: str | None = "lzf",
    retry_failed: bool = False,
    progress: Callable[[str, bool], None] | None = None,
    init_states: Sequence[int] | None = None,
    exclude_init_states: Sequence[int] = (),
    action_noise: float = 0.0,
    mesh_detail: int | str | None = None,
) -> TaskReport:
    """Generate up to ``episodes`` successful demos of one task (resumable; see the module docstring).

    Init states are tried in the order of ``init_states`` (default 0, 1, 2, ... up to the task's count), skipping
    ``exclude_init_states`` (the evaluation's held-out states); a failed expert episode moves on to the next one.
    Each demo records its benchmark init state (``init_state_index``), so a closed-loop evaluation can refuse to
    evaluate a training episode.

    Args:
        suite: LIBERO suite.
        task_id: task index.
        episodes: successful demos wanted in the task file.
        out_dir: output directory.
        image_size: frame size.
        max_attempts: most init states to try (default: all of the task's init states).
        seed: reset seed passed to the env.
        compression: ``"lzf"`` (default), ``"gzip"`` or ``"none"`` for the image datasets.
        retry_failed: run the expert again on init states that failed in an earlier run.
        progress: called as ``progress(task_name, success)`` after each expert episode.
        init_states: candidate benchmark init states, in the order tried (default all of the task's, ascending).
        exclude_init_states: init states never used for demos (kept for held-out evaluation).
        action_noise: DART-style noise injection: the executed action is the expert's plus Gaussian noise of
            this std on the arm dimensions, the stored label the clean expert action (0: plain demos).
        mesh_detail: ``"full"`` (default) or a face budget per visual mesh for the rendered frames; recorded in
            the files (see the module docstring).

    Returns:
        The :class:`TaskReport`.

    Raises:
        ValueError: ``episodes`` < 1 or another argument out of range (the message names it); the task file or a
            part file holds demos of another ``mesh_detail``.
    """
    from lightning_vrob.sim._lod import mesh_detail_tag
    from lightning_vrob.sim.envs import NUM_WAIT_STEPS, libero_task_info, make_env
    from lightning_vrob.sim.expert import UnsupportedTaskError, run_expert

    if not is_int(episodes, 1):
        raise ValueError(f"episodes: expected an int >= 1, got {episodes!r}")
    comp = _compression(compression)
    _check_noise(action_noise)
    detail = mesh_detail_tag(mesh_detail)
    info = libero_task_info(suite, task_id)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    task_file = out / f"{info.name}_demo.hdf5"
    parts_dir = out / _PARTS / info.name
    report = TaskReport(suite, info.task_id, info.name)
    t0 = time.perf_counter()
    existing = _existing_indices(task_file)
    part_files = sorted(parts_dir.glob("init_*.hdf5")) if parts_dir.exists() else []
    _check_detail([task_file, *part_files], detail)
    parts = {int(p.stem.split("_")[1]) for p in part_files}
    attempts = {int(r["init_state"]): r for r in read_jsonl(parts_dir / _ATTEMPTS).rows}
    if retry_failed:
        attempts = {i: r for i, r in attempts.items() if r.get("success")}
    done = set(existing) | parts
    candidates = _candidate_init_states(init_states, exclude_init_states, info.num_init_states)
    if max_attempts is not None:
        candidates = candidates[: int(max_attempts)]
    todo = [i for i in candidates if i not in done and i not in attempts]
    need = episodes - len(done)
    env = None
    attrs = _task_attrs(info, image_size, NUM_WAIT_STEPS, True, detail)
    try:
        for idx in todo:
            if need <= 0:
                break
            if env is None:
                env = make_env(suite, task_id, image_size=image_size, mesh_detail=mesh_detail)
                parts_dir.mkdir(parents=True, exist_ok=True)
            try:
                noise = {"action_noise": action_noise, "noise_seed": seed * 1000 + idx} if action_noise else {}
                ep = run_expert(env, idx, seed=seed, **noise)
            except UnsupportedTaskError as err:
                report.failures[idx] = str(err)
                _append_jsonl(parts_dir / _ATTEMPTS, {"init_state": idx, "success": False, "error": str(err)})
                break  # the task itself is unsupported: no init state will do
            record = {"init_state": idx, "success": ep.success, "steps": ep.steps, "error": ep.error}
            if ep.success:
                arrays = _episode_arrays(env, ep)
                ep_attrs = {
                    "num_samples": ep.steps,
                    "init_state": ep.init_state,
                    "init_state_index": idx,
                    "action_noise": float(action_noise),
                    "mesh_detail": detail,
                }

                def write(f: Any, arrays: dict[str, np.ndarray] = arrays, ep_attrs: dict[str, Any] = ep_attrs) -> None:
                    data = f.create_group("data")
                    _write_episode(data.create_group("demo_0"), arrays, ep_attrs, comp)

                _atomic_h5(parts_dir / f"init_{idx:03d}.hdf5", write)
                need -= 1
                report.new += 1
            _append_jsonl(parts_dir / _ATTEMPTS, record)
            if progress is not None:
                progress(info.name, ep.success)
        report.kept = _assemble(task_file, parts_dir, attrs)
    finally:
        if env is not None:
            env.close()
    attempts = {int(r["init_state"]): r for r in read_jsonl(parts_dir / _ATTEMPTS).rows}
    report.attempted = len(attempts)
    report.succeeded = sum(1 for r in attempts.values() if r.get("success"))
    report.failures = {i: r.get("error", "") for i, r in sorted(attempts.items()) if not r.get("success")}
    report.path = str(task_file) if task_file.exists() else ""
    report.init_states = sorted(_existing_indices(task_file))
    report.wall_s = time.perf_counter() - t0
    return report


def _check_noise(action_noise: float) -> None:
    if not is_real(action_noise, 0, 1, hi_open=True):
        raise ValueError(f"action_noise: expected a std in [0, 1) (env action units), got {action_noise!r}")


def _candidate_init_states(init_states: Sequence[int] | None, exclude: Sequence[int], available: int) -> list[int]:
    """The init states a task's demos may start from, in the order tried."""
    if init_states is None:
        order = list(range(available))
    else:
        order = list(dict.fromkeys(int(i) for i in init_states))
        bad = [i for i in order if not 0 <= i < available]
        if bad:
            raise ValueError(f"init_states: {bad} out of range (the task has {available} init states)")
    banned = {int(i) for i in exclude}
    return [i for i in order if i not in banned]


def _worker_init(q: Any) -> None:
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = q
    os.environ.setdefault("OMP_NUM_THREADS", "1")


_PROGRESS_QUEUE: Any = None


def _worker_task(args: tuple[Any, ...]) -> TaskReport:
    suite, task_id, episodes, out_dir, kwargs = args

    def progress(name: str, ok: bool) -> None:
        if _PROGRESS_QUEUE is not None:
            _PROGRESS_QUEUE.put((name, ok))

    return generate_task(suite, task_id, episodes, out_dir, progress=progress, **kwargs)


def generate_demos(
    suite: str,
    tasks: str | Sequence[int],
    episodes_per_task: int,
    out_dir: str | os.PathLike,
    *,
    image_size: int = 128,
    max_attempts: int | None = None,
    workers: int = 1,
    seed: int = 0,
    compression: str | None = "lzf",
    retry_failed: bool = False,
    show_progress: bool = True,
    init_states: Sequence[int] | None = None,
    exclude_init_states: Sequence[int] = (),
    action_noise: float = 0.0,
    mesh_detail: int | str | None = None,
) -> list[TaskReport]:
    """Generate demos for several tasks (optionally in parallel processes) with a progress bar.

    Args:
        suite: LIBERO suite.
        tasks: task ids or a spec like ``"0-9"``.
        episodes_per_task: successful demos wanted per task.
        out_dir: output directory (one ``<task_name>_demo.hdf5`` per task).
        image_size: frame size.
        max_attempts: most init states tried per task (default all).
        workers: processes (each builds its own envs; one per task at a time).
        seed: reset seed.
        compression: image compression (``lzf``, ``gzip``, ``none``).
        retry_failed: retry init states whose expert episode failed in an earlier run.
        show_progress: show a tqdm bar over expert episodes.
        init_states: candidate init states per task, in order (default all, ascending).
        exclude_init_states: init states kept out of the demos (the evaluation's held-out states).
        action_noise: DART noise std on executed arm actions (labels stay the clean expert actions).
        mesh_detail: ``"full"`` (default) or a face budget per visual mesh for the frames (recorded in the files).

    Returns:
        One :class:`TaskReport` per task, in task order; also written to ``out_dir/generation_report.json``.

    Raises:
        ValueError: an argument out of range.
    """
    from tqdm.auto import tqdm

    ids = parse_tasks(tasks)
    if not is_int(workers, 1):
        raise ValueError(f"workers: expected an int >= 1, got {workers!r}")
    if not is_int(episodes_per_task, 1):
        raise ValueError(f"episodes_per_task: expected an int >= 1, got {episodes_per_task!r}")
    _compression(compression)
    _check_noise(action_noise)
    from lightning_vrob.sim._lod import parse_mesh_detail
    from lightning_vrob.sim.envs import num_tasks

    parse_mesh_detail(mesh_detail)

    n = num_tasks(suite)
    bad = [t for t in ids if t >= n]
    if bad:
        raise ValueError(f"tasks: {bad} out of range for {suite!r} ({n} tasks)")
    kwargs = dict(
        image_size=image_size,
        max_attempts=max_attempts,
        seed=seed,
        compression=compression,
        retry_failed=retry_failed,
        init_states=None if init_states is None else [int(i) for i in init_states],
        exclude_init_states=[int(i) for i in exclude_init_states],
        action_noise=float(action_noise),
        mesh_detail=mesh_detail,
    )
    bar = tqdm(total=len(ids) * episodes_per_task, desc=f"{suite} demos", unit="demo", disable=not show_progress)
    reports: dict[int, TaskReport] = {}

    def on_episode(name: str, ok: bool) -> None:
        if ok:
            bar.update(1)
        bar.set_postfix_str(f"{name[:40]} {'ok' if ok else 'fail'}")

    try:
        if workers == 1:
            for t in ids:
                rep = generate_task(suite, t, episodes_per_task, out_dir, progress=on_episode, **kwargs)
                reports[t] = rep
                bar.update(max(0, min(rep.kept, episodes_per_task) - rep.new))  # demos that already existed
        else:
            ctx = mp.get_context("spawn")  # never fork a process that holds GL contexts
            q = ctx.Queue()
            with ctx.Pool(min(workers, len(ids)), initializer=_worker_init, initargs=(q,)) as pool:
                pending = pool.map_async(
                    _worker_task, [(suite, t, episodes_per_task, str(out_dir), kwargs) for t in ids]
                )
                while True:
                    try:
                        on_episode(*q.get(timeout=0.5))
                    except queue.Empty:
                        if pending.ready():
                            break
                for rep in pending.get():
                    reports[rep.task_id] = rep
                    bar.update(max(0, min(rep.kept, episodes_per_task) - rep.new))
    finally:
        bar.close()
    ordered = [reports[t] for t in ids]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "generation_report.json").write_text(json.dumps([asdict(r) for r in ordered], indent=2), encoding="utf-8")
    return ordered


def format_report(reports: Sequence[TaskReport], episodes_per_task: int | None = None) -> str:
    """A plain-text table of per-task results."""
    lines = [f"{'task':>4}  {'kept':>4}  {'ok/tried':>8}  {'time':>7}  name"]
    for r in reports:
        lines.append(f"{r.task_id:>4}  {r.kept:>4}  {r.succeeded:>3}/{r.attempted:<4}  {r.wall_s:>6.1f}s  {r.name}")
        for idx, why in list(r.failures.items())[:3]:
            lines.append(f"{'':>24}init {idx}: {why}")
    kept = sum(r.kept for r in reports)
    tried = sum(r.attempted for r in reports)
    ok = sum(r.succeeded for r in reports)
    want = "" if episodes_per_task is None else f" of {episodes_per_task * len(reports)} wanted"
    if episodes_per_task is not None and any(r.kept > episodes_per_task for r in reports):
        want += f" (the cache holds more from earlier runs; training reads the first {episodes_per_task} per task)"
    lines.append(f"kept {kept} demos{want}; expert success {ok}/{tried} episodes")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point (see the module docstring)."""
    p = argparse.ArgumentParser(
        prog="python -m lightning_vrob.data.generate",
        description="Generate LIBERO-layout demos with the scripted expert (resumable).",
    )
    # each option's dest is the generate_demos argument it sets, so the parsed namespace is the call
    p.add_argument("--suite", default="libero_object", help="LIBERO suite (default libero_object)")
    p.add_argument("--tasks", default="0-9", help="task ids: '0-9', '0,3,5' (default 0-9)")
    p.add_argument("--episodes-per-task", type=int, default=5, help="successful demos wanted per task (default 5)")
    p.add_argument("--image-size", type=int, default=128, help="frame height and width (default 128)")
    p.add_argument("--out", dest="out_dir", metavar="OUT", required=True, help="output directory")
    p.add_argument("--max-attempts", type=int, default=None, help="most init states tried per task (default all)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--seed", type=int, default=0, help="reset seed (default 0)")
    p.add_argument("--compression", default="lzf", choices=["lzf", "gzip", "none"], help="image compression")
    p.add_argument("--retry-failed", action="store_true", help="retry init states that failed in an earlier run")
    p.add_argument("--no-progress", dest="show_progress", action="store_false", help="hide the progress bar")
    p.add_argument("--init-states", default=None, help="candidate init states per task, e.g. '0-19' (default all)")
    p.add_argument("--exclude-init-states", default="", help="init states kept out of the demos, e.g. '30-49'")
    p.add_argument("--action-noise", type=float, default=0.0, help="DART noise std on executed arm actions")
    p.add_argument("--mesh-detail", default="full", help="'full' (default) or a face budget per visual mesh, e.g. 1000")
    options = vars(p.parse_args(argv))
    if options["init_states"] is not None:
        options["init_states"] = parse_tasks(options["init_states"], "--init-states")
    exclude = options["exclude_init_states"]
    options["exclude_init_states"] = parse_tasks(exclude, "--exclude-init-states") if exclude else ()
    detail = options["mesh_detail"]
    options["mesh_detail"] = int(detail) if detail.isdigit() else detail
    reports = generate_demos(**options)
    print(format_report(reports, options["episodes_per_task"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
