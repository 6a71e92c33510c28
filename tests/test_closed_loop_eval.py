"""Tests of ClosedLoopEvalCallback with a fake simulator, and one real-simulator episode (marked ``sim``)."""

from __future__ import annotations

import csv
import json
import math
import signal
import sys
import warnings
from collections import Counter
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, Logger, TensorBoardLogger
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).parent))
from _toy import NoProtocolModule, PooledLinearPolicy, PooledViewData, pooled_true_weight  # noqa: E402
from lightning_vrob.callbacks.closed_loop_eval import ClosedLoopEvalCallback, build_episode_plan  # noqa: E402
from lightning_vrob.callbacks.view_reliance import PROBE_METRICS, ViewRelianceProbe  # noqa: E402
from lightning_vrob.conditions import SHIFT_AXES, intervention_names  # noqa: E402
from lightning_vrob.metrics import EpisodeRecord, EvalPoint, EvalSummary  # noqa: E402
from lightning_vrob.views import apply_intervention  # noqa: E402

ALL_CONDITIONS = ("clean", *SHIFT_AXES, *intervention_names((0, 6, 8)))


def _episode(spec: Any) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """The fake env's observation of an episode (both cameras see the state) and the action that solves it."""
    g = torch.Generator().manual_seed(int(spec.seed))
    state = torch.rand(1, 3, 1, 1, generator=g) * 0.6 + 0.2
    views = {v: (state + 0.05 * torch.randn(1, 3, 8, 8, generator=g)).clamp(0, 1) for v in ("third", "wrist")}
    return views, (state.flatten(1) @ pooled_true_weight().T).view(1, 2, 3)


def fake_runner(
    policy: Any,
    specs: list[Any],
    *,
    num_workers: int = 1,
    results_path: Path | None = None,
    video_dir: Path | None = None,
    video_episodes: int = 0,
    on_result: Any = None,
    crash_task: int | None = None,
) -> list[dict[str, Any]]:
    """A one-step 'simulator': success iff the policy's action is within 20% of the solving action.

    Env shifts change the third-person image only (like LIBERO-Plus camera/noise); view interventions go
    through :func:`lightning_vrob.views.apply_intervention` on the policy's observation only.
    """
    results, videos = [], Counter()
    for spec in specs:
        rec: dict[str, Any] = {
            "suite": spec.suite,
            "task_id": spec.task_id,
            "init_state": spec.init_state,
            "condition": spec.condition,
            "seed": spec.seed,
        }
        if spec.task_id == crash_task:
            rec.update(success=False, error="MuJoCo: simulation unstable")
        else:
            clean, target = _episode(spec)
            if spec.condition in SHIFT_AXES:
                g = torch.Generator().manual_seed(int(spec.seed) + 1)
                obs = {"third": torch.rand(1, 3, 8, 8, generator=g), "wrist": clean["wrist"]}
            else:
                obs = apply_intervention(clean, spec.condition)
                assert torch.equal(
                    obs["third" if "wrist" in spec.condition else "wrist"],
                    clean["third" if "wrist" in spec.condition else "wrist"],
                )  # the other view is untouched
            action = policy.predict_action_chunk(obs, ["move"])
            err = float((action - target).norm() / target.norm())
            rec.update(success=err < 0.2, error=None, steps=1)
        if video_dir is not None and videos[spec.condition] < video_episodes:
            videos[spec.condition] += 1
            p = Path(video_dir) / f"{spec.condition}-{spec.suite}-{spec.task_id}-{spec.init_state}.mp4"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(b"\x00\x00\x00\x18ftypmp42")
            rec["video_path"] = str(p)
        results.append(rec)
        if on_result is not None:
            on_result(rec)
    if results_path is not None:
        with Path(results_path).open("w") as f:
            for r in results:
                f.write(json.dumps(r) + "\n")
    return results


class VideoLogger(Logger):
    """A logger with W&B's ``log_video`` signature that records the calls."""

    def __init__(self) -> None:
        super().__init__()
        self.videos: list[tuple[str, list[str], int | None, dict[str, Any]]] = []

    @property
    def name(self) -> str:
        return "video"

    @property
    def version(self) -> int:
        return 0

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        pass

    def log_hyperparams(self, params: Any, *args: Any, **kwargs: Any) -> None:
        pass

    def log_video(self, key: str, videos: list[Any], step: int | None = None, **kwargs: Any) -> None:
        self.videos.append((key, list(videos), step, kwargs))


def _trainer(tmp_path: Path, callbacks: list, epochs: int = 1, **kw: Any) -> L.Trainer:
    args: dict[str, Any] = dict(
        callbacks=callbacks,
        max_epochs=epochs,
        limit_train_batches=2,
        limit_val_batches=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        default_root_dir=tmp_path,
    )
    args.update(kw)
    return L.Trainer(**args)


def _fit(trainer: L.Trainer, policy: L.LightningModule) -> None:
    data = PooledViewData()
    trainer.fit(policy, DataLoader(data, batch_size=8), DataLoader(data, batch_size=16))


def _cb(tmp_path: Path, conditions=("clean", "blackout_third", "blackout_wrist"), **kw: Any) -> ClosedLoopEvalCallback:
    kw.setdefault("runner", fake_runner)
    kw.setdefault("progress_bar", False)
    return ClosedLoopEvalCallback(
        ["libero_object", "libero_goal"], [0, 1], 3, conditions, dirpath=tmp_path / "cl", **kw
    )


@pytest.mark.parametrize(
    ("use_views", "index", "name"),
    [
        (("wrist",), 1.0, "wrist_dominant"),
        (("third",), -1.0, "third_dominant"),
        (("third", "wrist"), 0.0, "both_needed"),
    ],
)
def test_one_view_policy_collapse_index(tmp_path, use_views, index, name):
    cb = _cb(tmp_path, plots=False)
    trainer = _trainer(tmp_path, [cb])
    _fit(trainer, PooledLinearPolicy(use_views, lr=0.0))
    m = trainer.callback_metrics
    assert float(m["val/rollout/clean/success"]) == 1.0
    assert float(m["val/view/collapse_index"]) == pytest.approx(index, abs=0.1)
    assert cb.last.regime == name and float(m["val/view/regime"]) == {"wrist_dominant": 1, "third_dominant": 2}.get(
        name, 0
    )
    assert float(m["val/rollout/blackout_third/libero_goal/success"]) == (1.0 if use_views == ("wrist",) else 0.0)


def test_all_design_metric_names_logged_to_csv(tmp_path):
    """A short Trainer run with the probe and the closed-loop callback logs every public metric (README glossary) to CSV."""
    data = PooledViewData()
    probe = ViewRelianceProbe(data, draws=1, per_draw=8, batch_size=8)
    cb = _cb(tmp_path, conditions=ALL_CONDITIONS, video_episodes=1)
    video = VideoLogger()
    trainer = _trainer(tmp_path, [probe, cb], epochs=2, logger=[CSVLogger(tmp_path, name="csv"), video])
    _fit(trainer, PooledLinearPolicy(("wrist",), lr=0.0))
    rows = list(csv.DictReader((Path(trainer.log_dir) / "metrics.csv").open()))
    logged = {k for r in rows for k, v in r.items() if v not in ("", None)}
    expected = {f"val/rollout/{c}/success" for c in ALL_CONDITIONS} | set(PROBE_METRICS)
    expected |= {"val/view/collapse_index", "val/view/regime", "val/rollout/shift_total/success"}
    # every success rate with its interval and episode count, pooled and per suite; the collapse-index interval
    for c in (*ALL_CONDITIONS, "shift_total"):
        expected |= {f"val/rollout/{c}/{w}" for w in ("success_lo", "success_hi", "n")}
    for c in ALL_CONDITIONS:
        expected |= {f"val/rollout/{c}/libero_goal/{w}" for w in ("success", "success_lo", "success_hi", "n")}
    expected |= {"val/view/collapse_index_lo", "val/view/collapse_index_hi"}
    assert expected <= logged, sorted(expected - logged)
    # the wrist-only policy survives every third-only shift: shift_total = 1, and blur keeps channel means
    last = [r for r in rows if r.get("val/rollout/shift_total/success")][-1]
    assert float(last["val/rollout/shift_total/success"]) == 1.0
    assert float(last["val/rollout/blackout_wrist/success"]) == 0.0
    # files: default dirpath under the run's log dir, one folder per evaluation
    evals = sorted((tmp_path / "cl").glob("epoch=*"))
    assert [p.name for p in evals] == ["epoch=0-step=2", "epoch=1-step=4"]
    lines = (evals[-1] / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == len(cb.plan) == len(ALL_CONDITIONS) * 2 * 2 * 3
    text = (evals[-1] / "summary.json").read_text()
    summary = json.loads(text)  # the file's layout (the report and recorded results read it)
    assert summary["regime"] == "wrist_dominant" and summary["rates"]["clean"] == 1.0
    assert cb.last is not None and text == cb.last.to_json() and EvalSummary.from_json(text).to_json() == text
    # 12 clean episodes, all successful: the Wilson interval of 12/12 (scipy's binomtest)
    assert summary["n"]["clean"] == 12 and summary["intervals"]["clean"] == pytest.approx([0.7575, 1.0], abs=1e-4)
    assert float(last["val/rollout/clean/success_lo"]) == pytest.approx(0.7575, abs=1e-4)
    assert float(last["val/rollout/clean/libero_goal/n"]) == 6.0
    # paired bootstrap over the 12 episodes: every one succeeds without the third view and fails without the wrist
    assert summary["collapse_index_interval"] == [1.0, 1.0] and summary["collapse_index_n"] == 12
    assert not list(evals[-1].glob("episodes.partial.*"))  # the progress logs were merged into episodes.jsonl
    for png in (evals[-1] / "reliance_map.png", tmp_path / "cl" / "curves.png"):
        assert png.read_bytes()[:4] == b"\x89PNG"
    # one video per condition per evaluation, sent to the logger with log_video
    keys = Counter(k for k, *_ in video.videos)
    assert keys == Counter({f"val/rollout/{c}/video": 2 for c in ALL_CONDITIONS})
    assert all(len(v) == 1 and Path(v[0]).is_file() and kw == {"format": ["mp4"]} for _, v, _, kw in video.videos)
    assert [h.step for h in cb.history] == [2, 4]


def test_crashed_episodes_are_left_out_of_rates_and_never_abort(tmp_path):
    cb = _cb(tmp_path, runner_kwargs={"crash_task": 1}, plots=False)
    trainer = _trainer(tmp_path, [cb], epochs=2)
    with pytest.warns(UserWarning, match=r"18 episode\(s\) crashed and are left out of the success rates"):
        _fit(trainer, PooledLinearPolicy(("third", "wrist"), lr=0.0))
    assert trainer.current_epoch == 2  # training went on
    m = trainer.callback_metrics
    assert float(m["val/rollout/crashed"]) == 18.0  # task 1 of 2 suites x 3 init states x 3 conditions
    # measured on the 6 completed clean episodes (task 0), all successful; the crashed ones are not failures
    assert float(m["val/rollout/clean/success"]) == 1.0 and float(m["val/rollout/clean/n"]) == 6.0
    recs = [json.loads(x) for x in (tmp_path / "cl" / "epoch=1-step=4" / "episodes.jsonl").read_text().splitlines()]
    assert sum(bool(r["error"]) for r in recs) == 18 and sum(r["crashed"] for r in recs) == 18


def test_runner_that_raises_logs_nan_never_zero(tmp_path):
    def broken(policy, specs, **kw):
        raise RuntimeError("EGL context lost")

    cb = _cb(tmp_path, runner=broken, plots=False)
    trainer = _trainer(tmp_path, [cb])
    with pytest.warns(UserWarning, match=r"the runner raised RuntimeError: EGL context lost; the 36 episodes"):
        with pytest.warns(
            UserWarning, match=r"no completed episode for \['clean', 'blackout_third', 'blackout_wrist'\]"
        ):
            _fit(trainer, PooledLinearPolicy(lr=0.0))
    m = trainer.callback_metrics
    assert math.isnan(float(m["val/rollout/clean/success"])) and float(m["val/rollout/clean/n"]) == 0.0
    assert math.isnan(float(m["val/rollout/clean/success_lo"]))
    assert "val/view/collapse_index" not in m  # nothing was measured
    assert float(m["val/rollout/crashed"]) == 36.0


def test_schedule_steps_sanity_and_checkpoint_monitor(tmp_path):
    cb = _cb(tmp_path, every_n_epochs=None, every_n_steps=3)
    ckpt = ModelCheckpoint(dirpath=tmp_path / "ckpt", monitor="val/rollout/clean/success", mode="max")
    trainer = _trainer(
        tmp_path,
        [cb, ckpt],
        epochs=5,
        num_sanity_val_steps=1,
        enable_checkpointing=True,
        logger=CSVLogger(tmp_path, name="csv"),
    )
    _fit(trainer, PooledLinearPolicy(lr=0.0))
    # validations at steps 2, 4, 6, 8, 10: the first one, then the first after each multiple of 3 (3 -> 4, 6 -> 6,
    # 9 -> 10); not the sanity check
    assert [h.step for h in cb.history] == [2, 4, 6, 10]
    assert sorted(p.name for p in (tmp_path / "cl").glob("epoch=*")) == [
        "epoch=0-step=2",
        "epoch=1-step=4",
        "epoch=2-step=6",
        "epoch=4-step=10",
    ]
    # at step 8 the values were carried forward for the checkpoint monitor (it raises on a missing key), but
    # not logged as a new point
    assert ckpt.best_model_score is not None and float(ckpt.best_model_score) == 1.0
    rows = list(csv.DictReader((Path(trainer.log_dir) / "metrics.csv").open()))
    steps = [int(r["step"]) for r in rows if r.get("val/rollout/clean/success")]
    assert steps == [1, 3, 5, 9]  # CSVLogger's step is global_step - 1 at validation end: the 4 evaluations only
    # resume state: history, schedule position and the carried values
    fresh = _cb(tmp_path, every_n_epochs=None, every_n_steps=3)
    fresh.load_state_dict(cb.state_dict())
    assert fresh.history == cb.history and fresh._last_bucket == 3
    assert fresh._last_logged["val/rollout/clean/success"] == 1.0
    old = _cb(tmp_path)
    old.load_state_dict({})
    assert old.history == []


def test_episode_plan_and_validation_errors(tmp_path):
    plan = build_episode_plan(["a", "b"], {"a": [0], "b": [3, 4]}, [7, 9], ["clean", "camera"], seed=1, severity=2)
    assert len(plan) == 2 * (1 + 2) * 2
    assert {(p.suite, p.task_id) for p in plan} == {("a", 0), ("b", 3), ("b", 4)}
    assert {p.init_state for p in plan} == {7, 9} and {p.severity for p in plan} == {2}
    by_cond = {c: [p.seed for p in plan if p.condition == c] for c in ("clean", "camera")}
    assert by_cond["clean"] == by_cond["camera"] and len(set(by_cond["clean"])) == 6  # paired, distinct
    with pytest.raises(ValueError, match=r"condition: expected 'clean'.*got 'fog'"):
        build_episode_plan(["a"], [0], 1, ["fog"])
    with pytest.raises(ValueError, match=r"conditions: duplicate names in \['clean', 'clean'\]"):
        build_episode_plan(["a"], [0], 1, ["clean", "clean"])
    with pytest.raises(ValueError, match=r"task_ids: no task ids for suite\(s\) \['b'\]"):
        build_episode_plan(["a", "b"], {"a": [0]}, 1)
    with pytest.raises(ValueError, match=r"init_states: expected an int >= 1 or a sequence of ints >= 0, got 0"):
        build_episode_plan(["a"], [0], 0)
    with pytest.raises(ValueError, match=r"suites: expected a non-empty sequence of suite names, got 'a'"):
        build_episode_plan("a", [0], 1)
    with pytest.raises(ValueError, match=r"every_n_steps: give either every_n_epochs or every_n_steps"):
        ClosedLoopEvalCallback(every_n_steps=10)
    with pytest.raises(ValueError, match=r"every_n_epochs: expected an int >= 1 when every_n_steps is None"):
        ClosedLoopEvalCallback(every_n_epochs=None)
    with pytest.raises(ValueError, match=r"every_n_steps: expected None or an int >= 1, got 0"):
        ClosedLoopEvalCallback(every_n_epochs=None, every_n_steps=0)
    with pytest.raises(ValueError, match=r"num_workers: expected an int >= 1, got 0"):
        ClosedLoopEvalCallback(num_workers=0)
    with pytest.raises(ValueError, match=r"video_episodes: expected an int >= 0, got -1"):
        ClosedLoopEvalCallback(video_episodes=-1)
    with pytest.raises(ValueError, match=r"sufficient_ratio: expected a number in \(0, 1\], got 2"):
        ClosedLoopEvalCallback(sufficient_ratio=2)
    with pytest.raises(ValueError, match=r"runner: expected a callable runner"):
        ClosedLoopEvalCallback(runner="run_episodes")
    with pytest.raises(ValueError, match=r"specs: expected a non-empty sequence of EpisodeSpec"):
        ClosedLoopEvalCallback(specs=[])
    with pytest.raises(ValueError, match=r"train_overlap: expected 'raise' or 'warn', got 'ignore'"):
        ClosedLoopEvalCallback(train_overlap="ignore")
    trainer = _trainer(tmp_path, [_cb(tmp_path)])
    with pytest.raises(AttributeError, match=r"has no predict_action_chunk"):
        trainer.validate(NoProtocolModule(), DataLoader(PooledViewData(4), batch_size=4), verbose=False)


@pytest.mark.slow
def test_ddp_shards_reduce_and_gather(tmp_path):
    """2-process CPU DDP: episodes sharded, counts reduced, the JSONL merged on rank zero; probe sums reduced."""
    data = PooledViewData()
    results = {}
    for world in (1, 2):
        out = tmp_path / f"w{world}"
        probe = ViewRelianceProbe(data, draws=1, per_draw=12, batch_size=4)
        cb = ClosedLoopEvalCallback(
            ["libero_object", "libero_goal"],
            [0, 1, 2],
            1,
            ("clean", "blackout_third", "blackout_wrist"),
            runner=fake_runner,
            runner_kwargs={"crash_task": 2},
            dirpath=out / "cl",
            progress_bar=False,
            plots=False,
        )
        trainer = _trainer(
            out,
            [probe, cb],
            accelerator="cpu",
            devices=world,
            strategy="ddp_spawn" if world > 1 else "auto",
            logger=CSVLogger(out, name="csv", version=0),
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # crashed episodes, DDP on CPU
            _fit(trainer, PooledLinearPolicy(("wrist",), lr=0.0))
        rows = list(csv.DictReader((out / "csv" / "version_0" / "metrics.csv").open()))
        row = next(r for r in rows if r.get("val/rollout/clean/success"))
        recs = [json.loads(x) for x in (out / "cl" / "epoch=0-step=2" / "episodes.jsonl").read_text().splitlines()]
        results[world] = (row, recs)
    (row1, recs1), (row2, recs2) = results[1], results[2]
    assert [r["plan_index"] for r in recs2] == list(range(18))  # every episode once, merged in plan order
    assert sorted((r["condition"], r["suite"], r["task_id"]) for r in recs1) == sorted(
        (r["condition"], r["suite"], r["task_id"]) for r in recs2
    )
    for key in ("val/rollout/clean/success", "val/rollout/blackout_wrist/success", "val/view/collapse_index"):
        assert float(row2[key]) == pytest.approx(float(row1[key])), key
    assert float(row2["val/rollout/crashed"]) == 6.0  # task 2: 2 suites x 3 conditions, summed over ranks
    assert float(row2["val/rollout/clean/success"]) == 1.0  # the 4 completed clean episodes
    assert float(row2["val/rollout/clean/n"]) == 4.0
    for key in ("val/view/collapse_index_lo", "val/view/collapse_index_hi", "val/rollout/clean/success_lo"):
        assert float(row2[key]) == pytest.approx(float(row1[key])), key
    # deterministic probe quantities are the same however the probe set is sharded
    for key in ("val/probe/grad_share_third", "val/probe/blackout_dloss_wrist", "val/probe/clean_loss"):
        assert float(row2[key]) == pytest.approx(float(row1[key]), rel=1e-5), key


def test_repeated_evaluation_at_one_step_gets_a_fresh_folder(tmp_path):
    cb = _cb(tmp_path, plots=False, progress_bar=True)
    trainer = _trainer(tmp_path, [cb])
    policy = PooledLinearPolicy(("wrist",), lr=0.0)
    for _ in range(2):  # validate() always evaluates; same epoch and step both times
        trainer.validate(policy, DataLoader(PooledViewData(4), batch_size=4), verbose=False)
    dirs = sorted(p.name for p in (tmp_path / "cl").iterdir())
    assert dirs == ["epoch=0-step=0", "epoch=0-step=0-v1"]
    for d in dirs:  # each holds its own complete run, none was skipped as "already done"
        assert len((tmp_path / "cl" / d / "episodes.jsonl").read_text().splitlines()) == len(cb.plan)


class ZeroPolicy(L.LightningModule):
    """Outputs the zero action chunk (B, 8, 7): fails every LIBERO task, which is all this test needs."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))
        self.views_seen: list[tuple[float, float]] = []

    def predict_action_chunk(self, views: dict[str, torch.Tensor], instruction: list[str], proprio: Any = None):
        self.views_seen.append((float(views["third"].mean()), float(views["wrist"].mean())))
        return torch.zeros(len(instruction), 8, 7)

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        pass


@pytest.mark.sim
@pytest.mark.slow
def test_real_simulator_episodes(tmp_path):
    """Two real LIBERO episodes (16 steps, 64 px) through the callback with the default runner."""
    pytest.importorskip("libero.libero")
    cb = ClosedLoopEvalCallback(
        ["libero_object"],
        [0],
        1,
        ("clean", "blackout_wrist"),
        num_workers=1,
        video_episodes=1,
        runner_kwargs={"image_size": 64, "max_steps": 16},
        dirpath=tmp_path / "cl",
        progress_bar=False,
    )
    trainer = _trainer(tmp_path, [cb])
    policy = ZeroPolicy()
    trainer.validate(policy, DataLoader(PooledViewData(2), batch_size=2), verbose=False)
    m = trainer.callback_metrics
    assert float(m["val/rollout/crashed"]) == 0.0, cb.last
    assert float(m["val/rollout/clean/success"]) == 0.0
    recs = [json.loads(x) for x in (tmp_path / "cl" / "epoch=0-step=0" / "episodes.jsonl").read_text().splitlines()]
    assert [r["condition"] for r in recs] == [
        "clean",
        "blackout_wrist",
    ]  # plan order (the runner's is completion order)
    assert all(r["steps"] == 16 and r["instruction"] and r["error"] == "" for r in recs)
    assert all(Path(r["video_path"]).stat().st_size > 0 for r in recs)
    # the black-out reached the policy's wrist view only
    assert any(w == 0.0 and t > 0.0 for t, w in policy.views_seen)
    assert all(t > 0.0 for t, _ in policy.views_seen)


# ------------------------------------------------------------------------------------------ the real runner
LINE = "vrob_cl_line"


class _LineEnv:
    """A MuJoCo-free :class:`~lightning_vrob.sim.envs.SimEnv` stand-in: the episode succeeds once the summed x
    actions reach 2 (``max_steps`` 20)."""

    max_steps, hard_reset = 20, False

    def __init__(self, task_id: int, image_size: int) -> None:
        from lightning_vrob.sim import TaskInfo

        self.task_id, self.image_size, self.instruction = task_id, image_size, f"line {task_id}"
        self.info = TaskInfo(LINE, task_id, f"line{task_id}", self.instruction, "", 0, 20)  # SimEnv.info
        self.x, self.steps, self.succeeded = 0.0, 0, False

    def reset(self, init_state: int, seed: int | None = None, shift: Any = None) -> None:
        self.x, self.steps, self.succeeded = 0.0, 0, False

    def step(self, action: np.ndarray) -> tuple[dict, bool]:
        self.x, self.steps = self.x + float(action[0]), self.steps + 1
        self.succeeded = self.succeeded or self.x >= 2.0
        return {}, self.succeeded

    def render(self, views: Any = ("third", "wrist")) -> dict[str, np.ndarray]:
        return {v: np.full((self.image_size, self.image_size, 3), 100, np.uint8) for v in views}

    def proprio(self) -> np.ndarray:
        return np.zeros(8, np.float32)

    def close(self) -> None:
        pass


def register_line_suite() -> None:
    """The runner's ``worker_init``: every worker registers the suite (workers do not see the parent's)."""
    from lightning_vrob.sim import TaskInfo, register_suite

    register_suite(
        LINE,
        lambda task_id, **kw: _LineEnv(task_id, kw["image_size"]),
        num_tasks=4,
        describe=lambda t: TaskInfo(LINE, t, f"line{t}", f"line {t}", "", 0, 20),
    )


class NaNOncePolicy(L.LightningModule):
    """Moves right; its ``bad_call``-th policy call returns NaN for every row of the batch."""

    def __init__(self, bad_call: int = 2) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(()))
        self.bad_call, self.calls, self.rows = bad_call, 0, []

    def set_rollout_context(self, contexts: list[Any]) -> None:
        self._contexts = contexts

    def predict_action_chunk(self, views: dict[str, torch.Tensor], instruction: list[str], proprio: Any = None):
        self.calls += 1
        self.rows.append([(c.spec.suite, c.spec.task_id, c.spec.init_state, c.spec.condition) for c in self._contexts])
        out = torch.zeros(len(instruction), 8, 7)
        out[..., 0] = self.w
        return out * float("nan") if self.calls == self.bad_call else out

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        pass


def test_nan_policy_call_fails_only_its_episodes(tmp_path):
    """Acceptance (issue 13): one NaN policy call fails only its episodes, recorded with the reason; every other
    record is intact; the logged success is computed from the completed episodes only."""
    pytest.importorskip("gymnasium")
    cb = ClosedLoopEvalCallback(
        [LINE], [0, 1, 2], [0, 1], ("clean", "blackout_wrist"), runner=None, num_workers=2, video_episodes=0,
        runner_kwargs={"worker_init": register_line_suite, "image_size": 16}, dirpath=tmp_path / "cl",
        progress_bar=False, plots=False,
    )  # fmt: skip
    policy = NaNOncePolicy(bad_call=2)
    trainer = _trainer(tmp_path, [cb])
    with pytest.warns(UserWarning, match=r"episode\(s\) crashed and are left out of the success rates"):
        trainer.validate(policy, DataLoader(PooledViewData(2), batch_size=2), verbose=False)
    bad = {(*row, "NaN") for row in policy.rows[1]}
    recs = [json.loads(x) for x in (tmp_path / "cl" / "epoch=0-step=0" / "episodes.jsonl").read_text().splitlines()]
    assert [r["plan_index"] for r in recs] == list(range(12))
    failed = {(r["suite"], r["task_id"], r["init_state"], r["condition"], "NaN") for r in recs if r["crashed"]}
    assert failed == bad and 1 <= len(bad) <= 2  # the rows of the NaN call, nothing else
    assert all("policy error" in r["error"] and "NaN" in r["error"] for r in recs if r["crashed"])
    ok = [r for r in recs if not r["crashed"]]
    assert all(r["success"] and r["steps"] == 2 and r["error"] == "" for r in ok)  # intact, with real outcomes
    m = trainer.callback_metrics
    for cond in ("clean", "blackout_wrist"):
        n = sum(1 for r in ok if r["condition"] == cond)
        assert float(m[f"val/rollout/{cond}/n"]) == n and float(m[f"val/rollout/{cond}/success"]) == 1.0
    assert float(m["val/rollout/crashed"]) == len(bad)


def test_missing_sim_stack_fails_in_setup(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "libero", None)  # as if the sim extra were not installed
    cb = ClosedLoopEvalCallback(["libero_object"], [0], 1, dirpath=tmp_path / "cl", progress_bar=False)
    trainer = _trainer(tmp_path, [cb])
    with pytest.raises(ModuleNotFoundError, match=r"not installed: \['libero'\].*pip install -e \"\.\[sim\]\""):
        trainer.validate(PooledLinearPolicy(), DataLoader(PooledViewData(4), batch_size=4), verbose=False)
    assert not (tmp_path / "cl").exists()  # nothing ran, nothing was logged


class _DataWithInits(L.LightningDataModule):
    def __init__(self, train_init_states: Any) -> None:
        super().__init__()
        self._inits = train_init_states

    @property
    def train_init_states(self) -> Any:
        return self._inits

    def val_dataloader(self) -> DataLoader:
        return DataLoader(PooledViewData(4), batch_size=4)


def test_train_overlap_raises_or_warns(tmp_path):
    train = frozenset({("libero_goal", 1, 2), ("libero_goal", 1, 7), ("libero_object", 5, 0)})
    with pytest.raises(ValueError, match=r"ClosedLoopEvalCallback: 1 evaluated \(suite, task_id, init_state\) are "
                       r"training episodes: \('libero_goal', 1, 2\).*train_overlap='warn'"):  # fmt: skip
        _trainer(tmp_path, [_cb(tmp_path)]).validate(PooledLinearPolicy(), datamodule=_DataWithInits(train))
    cb = _cb(tmp_path, train_overlap="warn", plots=False)
    with pytest.warns(UserWarning, match=r"training episodes: \('libero_goal', 1, 2\)"):
        _trainer(tmp_path, [cb]).validate(PooledLinearPolicy(), datamodule=_DataWithInits(train), verbose=False)
    assert cb.last.stats["clean"].completed == 12  # evaluated anyway
    held_out = _cb(tmp_path, plots=False)  # the data says nothing (None) or does not overlap: no check fails
    for inits in (None, frozenset({("libero_goal", 1, 3)})):
        _trainer(tmp_path, [held_out]).validate(PooledLinearPolicy(), datamodule=_DataWithInits(inits), verbose=False)


def test_two_instances_fit_save_and_resume(tmp_path):
    cheap = _cb(tmp_path, conditions=("clean",), every_n_epochs=1, plots=False)
    full = ClosedLoopEvalCallback(
        ["libero_object"], [0, 1], 2, ("clean", "blackout_third", "blackout_wrist"), every_n_epochs=2,
        runner=fake_runner, dirpath=tmp_path / "full", progress_bar=False, plots=False,
    )  # fmt: skip
    assert cheap.state_key != full.state_key
    ckpt = ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True)
    trainer = _trainer(tmp_path, [cheap, full, ckpt], epochs=2, enable_checkpointing=True)
    _fit(trainer, PooledLinearPolicy(("wrist",), lr=0.0))
    assert [h.step for h in cheap.history] == [2, 4] and [h.step for h in full.history] == [2, 4]
    states = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=True)["callbacks"]
    assert states[cheap.state_key]["history"][0]["rates"] == {"clean": 1.0}
    assert len(states[full.state_key]["history"][0]["rates"]) == 3

    cheap2 = _cb(tmp_path, conditions=("clean",), every_n_epochs=1, plots=False)
    full2 = ClosedLoopEvalCallback(
        ["libero_object"], [0, 1], 2, ("clean", "blackout_third", "blackout_wrist"), every_n_epochs=2,
        runner=fake_runner, dirpath=tmp_path / "full", progress_bar=False, plots=False,
    )  # fmt: skip
    trainer = _trainer(tmp_path, [cheap2, full2], epochs=4)
    data = PooledViewData()
    trainer.fit(
        PooledLinearPolicy(("wrist",), lr=0.0), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16),
        ckpt_path=tmp_path / "ckpt" / "last.ckpt",
    )  # fmt: skip
    assert [h.step for h in cheap2.history] == [2, 4, 6, 8]  # each instance got its own state back
    assert [h.step for h in full2.history] == [2, 4, 8]  # every 2nd epoch: epoch 3 (step 8)


def _interrupting(k: int) -> Any:
    def runner(policy, specs, *, on_result=None, **kw):
        out = []
        for spec in specs:
            if len(out) == k:
                raise KeyboardInterrupt
            (rec,) = fake_runner(policy, [spec])
            on_result(rec)
            out.append(rec)
        return out

    return runner


def test_interrupted_evaluation_resumes_in_the_same_folder(tmp_path):
    handler = signal.getsignal(signal.SIGINT)
    try:  # Lightning handles Ctrl-C as a real run would: SystemExit after a graceful shutdown
        with pytest.raises(SystemExit):
            _trainer(tmp_path, [_cb(tmp_path, runner=_interrupting(7), plots=False)]).validate(
                PooledLinearPolicy(("wrist",)), DataLoader(PooledViewData(4), batch_size=4), verbose=False
            )
    finally:
        signal.signal(signal.SIGINT, handler)
    folder = tmp_path / "cl" / "epoch=0-step=0"
    (partial,) = folder.glob("episodes.partial.rank0.jsonl")
    first = partial.read_text().splitlines()
    assert len(first) == 7 and not (folder / "summary.json").exists()

    seen: list[Any] = []

    def counting(policy, specs, **kw):
        seen.extend(specs)
        return fake_runner(policy, specs, **kw)

    cb = _cb(tmp_path, runner=counting, plots=False)
    _trainer(tmp_path, [cb]).validate(
        PooledLinearPolicy(("wrist",)), DataLoader(PooledViewData(4), batch_size=4), verbose=False
    )
    assert sorted(p.name for p in (tmp_path / "cl").iterdir()) == ["epoch=0-step=0"]  # no -v1 folder
    assert len(seen) == len(cb.plan) - 7  # only the rest ran
    recs = [json.loads(x) for x in (folder / "episodes.jsonl").read_text().splitlines()]
    assert [r["plan_index"] for r in recs] == list(range(len(cb.plan)))  # none lost, none duplicated
    assert [json.dumps(r) for r in recs[:7]] == [json.dumps(json.loads(x)) for x in first]  # kept as written
    assert cb.last.stats["clean"].completed == 12 and cb.last.regime == "wrist_dominant"


class ImageLogger(VideoLogger):
    """A logger with W&B's ``log_image`` signature that records the calls."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[tuple[str, list[Any], int | None]] = []

    def log_image(self, key: str, images: list[Any], step: int | None = None, **kwargs: Any) -> None:
        self.images.append((key, list(images), step))


def test_pictures_go_to_tensorboard_and_image_loggers(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb, img = TensorBoardLogger(tmp_path, name="tb"), ImageLogger()
    trainer = _trainer(tmp_path, [_cb(tmp_path, video_episodes=0)], logger=[tb, img])
    _fit(trainer, PooledLinearPolicy(("wrist",), lr=0.0))
    tb.experiment.flush()
    acc = EventAccumulator(tb.log_dir, size_guidance={"images": 0}).Reload()
    assert set(acc.Tags()["images"]) == {"val/view/reliance_map", "val/rollout/curves"}
    (event,) = acc.Images("val/view/reliance_map")
    assert event.step == 2 and event.encoded_image_string[:4] == b"\x89PNG" and event.width > 100
    assert [(k, s) for k, _, s in img.images] == [("val/view/reliance_map", 2), ("val/rollout/curves", 2)]
    assert all(Path(p[0]).read_bytes()[:4] == b"\x89PNG" for _, p, _ in img.images)


# ------------------------------------------------------------------------------------ names, keys, typed records
def test_two_named_evaluators_log_distinct_keys(tmp_path):
    """Issue 26: two evaluators in one Trainer.fit log under their names, apart (and an unnamed one as before)."""
    cheap = _cb(tmp_path, conditions=("clean",), plots=False, name="cheap")
    full = ClosedLoopEvalCallback(
        ["libero_object"], [0, 1], 2, ("clean", "blackout_third", "blackout_wrist"), runner=fake_runner,
        dirpath=tmp_path / "full", progress_bar=False, plots=False, log_per_suite=False, name="full",
    )  # fmt: skip
    assert cheap.metrics_prefix == "val/rollout/cheap" and full.view_prefix == "val/view/full"
    assert cheap.state_key.endswith("'name': 'cheap'}") and cheap.state_key != full.state_key
    trainer = _trainer(tmp_path, [cheap, full], logger=CSVLogger(tmp_path, name="csv"))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=r".*callbacks log their metrics as")  # names keep them apart
        _fit(trainer, PooledLinearPolicy(("wrist",), lr=0.0))
    m = trainer.callback_metrics
    assert float(m["val/rollout/cheap/clean/n"]) == 12.0 and float(m["val/rollout/full/clean/n"]) == 4.0
    assert float(m["val/view/full/collapse_index"]) == 1.0 and "val/view/cheap/collapse_index" not in m
    assert not any(k.startswith(("val/rollout/clean", "val/view/collapse")) for k in m)  # no unnamed key
    rows = list(csv.DictReader((Path(trainer.log_dir) / "metrics.csv").open()))
    logged = {k for r in rows for k, v in r.items() if v not in ("", None)}
    assert "val/rollout/crashed" not in logged and "val/view/collapse_index" not in logged
    assert {"val/rollout/cheap/clean/success", "val/rollout/full/clean/success", "val/rollout/cheap/crashed",
            "val/rollout/full/crashed", "val/rollout/cheap/clean/libero_goal/success", "val/view/full/regime",
            "val/view/full/collapse_index_lo"} <= logged  # fmt: skip
    assert not any(k.startswith("val/rollout/full/clean/libero") for k in logged)  # full: log_per_suite=False
    with pytest.raises(ValueError, match=r"name: expected None or a non-empty string"):
        ClosedLoopEvalCallback(name="/x")
    with pytest.warns(UserWarning, match=r"2 callbacks log their metrics as 'val/rollout/\.\.\.'.*name="):
        _trainer(tmp_path, [_cb(tmp_path, plots=False), _cb(tmp_path, plots=False, every_n_epochs=2)]).validate(
            PooledLinearPolicy(("wrist",)), DataLoader(PooledViewData(4), batch_size=4), verbose=False
        )


def test_state_key_is_the_evaluation_not_the_folder(tmp_path):
    """A resumed run whose output folder moved keeps its curve points: the key is plan, schedule and name."""
    a = _cb(tmp_path, plots=False)
    b = ClosedLoopEvalCallback(
        ["libero_object", "libero_goal"], [0, 1], 3, dirpath=tmp_path / "moved", runner=fake_runner,
        progress_bar=False, plots=False,
    )  # fmt: skip
    assert a.state_key == b.state_key and "dirpath" not in a.state_key
    ckpt = ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True)
    _fit(_trainer(tmp_path, [a, ckpt], epochs=2, enable_checkpointing=True), PooledLinearPolicy(("wrist",), lr=0.0))
    trainer = _trainer(tmp_path, [b], epochs=3)
    data = PooledViewData()
    trainer.fit(
        PooledLinearPolicy(("wrist",), lr=0.0), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16),
        ckpt_path=tmp_path / "ckpt" / "last.ckpt",
    )  # fmt: skip
    assert [h.step for h in b.history] == [2, 4, 6]  # the two points of dirpath A's run, then the new one
    assert isinstance(b.history[0], EvalPoint) and (tmp_path / "moved" / "epoch=2-step=6" / "summary.json").is_file()


def test_old_history_entries_and_runner_results_are_read_once(tmp_path):
    # history as older checkpoints hold it: dicts, nan written as None
    old = {"step": 4, "epoch": 1, "rates": {"clean": 1.0, "camera": None}, "intervals": {"clean": [0.5, 1.0],
           "camera": [None, None]}, "n": {"clean": 3, "camera": 0}, "collapse_index": None,
           "collapse_index_interval": None, "regime": None}  # fmt: skip
    cb = _cb(tmp_path)
    cb.load_state_dict({"history": [old], "last_epoch": 1})
    (h,) = cb.history
    assert h.step == 4 and h.intervals["clean"] == (0.5, 1.0) and math.isnan(h.rates["camera"])
    assert h.to_dict() == old and cb.state_dict()["history"] == [old]

    # a runner whose dicts lack 'success' (and have no 'error'): recorded as crashed, the reason naming the field
    def no_success(policy, specs, **kw):
        return [{"suite": s.suite, "condition": s.condition, "steps": 3} for s in specs]

    cb = _cb(tmp_path, runner=no_success, plots=False)
    with pytest.warns(UserWarning, match=r"36 episode\(s\) crashed.*runner result of plan\[0\]: expected an episode "
                      r"record with field\(s\) \['success'\]"):  # fmt: skip
        _trainer(tmp_path, [cb]).validate(
            PooledLinearPolicy(), DataLoader(PooledViewData(4), batch_size=4), verbose=False
        )
    recs = [
        EpisodeRecord.from_json(x)
        for x in (tmp_path / "cl" / "epoch=0-step=0" / "episodes.jsonl").read_text().splitlines()
    ]
    assert all(r.crashed and not r.success and "['success']" in r.error for r in recs) and recs[5].plan_index == 5
    assert (recs[5].task_id, recs[5].init_state) == (cb.plan[5].task_id, cb.plan[5].init_state)  # from the plan

    # specs as mappings are read as EpisodeSpec once; anything else is refused
    spec = {"suite": "libero_object", "task_id": 0, "init_state": 3, "condition": "blackout_wrist"}
    assert ClosedLoopEvalCallback(specs=[spec]).plan[0].init_state == 3
    with pytest.raises(ValueError, match=r"specs\[0\]: expected the EpisodeSpec fields \['init_state'\]"):
        ClosedLoopEvalCallback(specs=[{"suite": "libero_object", "task_id": 0}])
    with pytest.raises(ValueError, match=r"specs\[0\]: expected an EpisodeSpec \(or a mapping of its fields\), got 3"):
        ClosedLoopEvalCallback(specs=[3])
