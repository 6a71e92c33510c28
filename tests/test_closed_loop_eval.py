"""Tests of ClosedLoopEvalCallback with a fake simulator, and one real-simulator episode (marked ``sim``)."""

from __future__ import annotations

import csv
import json
import warnings
from collections import Counter
from pathlib import Path
from typing import Any

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, Logger
from torch.utils.data import DataLoader

from lightning_vrob.callbacks.closed_loop_eval import ClosedLoopEvalCallback, build_episode_plan
from lightning_vrob.callbacks.view_reliance import PROBE_METRICS, ViewRelianceProbe
from lightning_vrob.metrics import SHIFT_AXES, intervention_conditions
from lightning_vrob.views import apply_intervention
from test_collapse_alarm import PooledLinearPolicy, PooledViewData, _true_weight

ALL_CONDITIONS = ("clean", *SHIFT_AXES, *intervention_conditions((0, 6, 8)))


def _episode(spec: Any) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """The fake env's observation of an episode (both cameras see the state) and the action that solves it."""
    g = torch.Generator().manual_seed(int(spec.seed))
    state = torch.rand(1, 3, 1, 1, generator=g) * 0.6 + 0.2
    views = {v: (state + 0.05 * torch.randn(1, 3, 8, 8, generator=g)).clamp(0, 1) for v in ("third", "wrist")}
    return views, (state.flatten(1) @ _true_weight().T).view(1, 2, 3)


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
    assert cb.last["regime"] == name and float(m["val/view/regime"]) == {"wrist_dominant": 1, "third_dominant": 2}.get(
        name, 0
    )
    assert float(m["val/rollout/blackout_third/libero_goal/success"]) == (1.0 if use_views == ("wrist",) else 0.0)


def test_all_design_metric_names_logged_to_csv(tmp_path):
    """A short Trainer run with the probe and the closed-loop callback logs every DESIGN.md metric to CSV."""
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
    summary = json.loads((evals[-1] / "summary.json").read_text())
    assert summary["regime"] == "wrist_dominant" and summary["rates"]["clean"] == 1.0
    for png in (evals[-1] / "reliance_map.png", tmp_path / "cl" / "curves.png"):
        assert png.read_bytes()[:4] == b"\x89PNG"
    # one video per condition per evaluation, sent to the logger with log_video
    keys = Counter(k for k, *_ in video.videos)
    assert keys == Counter({f"val/rollout/{c}/video": 2 for c in ALL_CONDITIONS})
    assert all(len(v) == 1 and Path(v[0]).is_file() and kw == {"format": ["mp4"]} for _, v, _, kw in video.videos)
    assert [h["step"] for h in cb.history] == [2, 4]


def test_crashed_episodes_count_as_failures_and_never_abort(tmp_path):
    cb = _cb(tmp_path, runner_kwargs={"crash_task": 1}, plots=False)
    trainer = _trainer(tmp_path, [cb], epochs=2)
    with pytest.warns(UserWarning, match=r"ClosedLoopEvalCallback: 18 episode\(s\) crashed and count as failures"):
        _fit(trainer, PooledLinearPolicy(("third", "wrist"), lr=0.0))
    assert trainer.current_epoch == 2  # training went on
    m = trainer.callback_metrics
    assert float(m["val/rollout/crashed"]) == 18.0  # task 1 of 2 suites x 3 init states x 3 conditions
    assert float(m["val/rollout/clean/success"]) == 0.5
    recs = [json.loads(x) for x in (tmp_path / "cl" / "epoch=1-step=4" / "episodes.jsonl").read_text().splitlines()]
    assert sum(r["error"] is not None for r in recs) == 18


def test_runner_that_raises_is_reported(tmp_path):
    def broken(policy, specs, **kw):
        raise RuntimeError("EGL context lost")

    cb = _cb(tmp_path, runner=broken, plots=False)
    trainer = _trainer(tmp_path, [cb])
    with pytest.warns(UserWarning, match=r"the runner raised RuntimeError: EGL context lost; the 36 episodes"):
        _fit(trainer, PooledLinearPolicy(lr=0.0))
    assert float(trainer.callback_metrics["val/rollout/clean/success"]) == 0.0
    assert float(trainer.callback_metrics["val/rollout/crashed"]) == 36.0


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
    assert [h["step"] for h in cb.history] == [2, 4, 6, 10]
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
    trainer = _trainer(tmp_path, [_cb(tmp_path)])
    from test_view_reliance import _NoProtocol

    with pytest.raises(AttributeError, match=r"has no predict_action_chunk"):
        trainer.validate(_NoProtocol(), DataLoader(PooledViewData(4), batch_size=4), verbose=False)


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
    assert float(row2["val/rollout/clean/success"]) == pytest.approx(4 / 6)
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
