"""Tests of lightning_vrob.metrics: collapse index, regimes, success rates, paired statistics, plots."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass

import pytest
import torch

from lightning_vrob import metrics as M
from lightning_vrob.plots import plot_curves, plot_reliance_map, plot_success_profile


# ------------------------------------------------------------------------------------ collapse index / regime
@pytest.mark.parametrize(
    ("clean", "bt", "bw", "expected"),
    [
        (0.9, 0.9, 0.0, 1.0),  # ignores the third view: wrist-dominant collapse
        (0.9, 0.0, 0.9, -1.0),  # ignores the wrist view
        (0.9, 0.0, 0.0, 0.0),  # both needed
        (0.9, 0.9, 0.9, 0.0),  # either sufficient
        (0.5, 0.4, 0.1, 0.6),
    ],
)
def test_collapse_index_values(clean, bt, bw, expected):
    assert M.collapse_index(clean, bt, bw) == pytest.approx(expected)


def test_collapse_index_eps_floor_and_validation():
    assert M.collapse_index(0.0, 0.0, 0.0) == 0.0
    assert M.collapse_index(0.0, 0.01, 0.0, eps=0.01) == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"eps: expected a positive number, got 0"):
        M.collapse_index(0.5, 0.5, 0.5, eps=0)
    with pytest.raises(ValueError, match=r"s_blackout_wrist: expected a success rate in \[0, 1\], got 1.5"):
        M.collapse_index(0.5, 0.5, 1.5)
    with pytest.raises(ValueError, match=r"s_clean: expected a success rate"):
        M.collapse_index(float("nan"), 0.5, 0.5)


@pytest.mark.parametrize(
    ("clean", "bt", "bw", "name"),
    [
        # paper numbers (view_collapse_paper.tex); bt = success with the third view blacked out, bw = wrist
        (0.934, 0.880, 0.0, "wrist_dominant"),  # paper Table 7, 3rd-only-AT at 3k steps
        (0.492, 0.0, 0.500, "third_dominant"),  # paper Table 7, wrist-only-AT at 3k steps
        (0.929, 0.988, 0.0, "wrist_dominant"),  # paper Direct AT: 98.8 / 0.0 (Sec. 3), four-suite clean 92.9
        (0.978, 0.084, 0.0, "both_needed"),  # paper SFT->AT: 8.4 / 0.0 (Sec. 5.2), four-suite clean 97.8
        # illustrative numbers
        (0.956, 0.02, 0.03, "both_needed"),  # SFT-like: fails with either view removed
        (0.963, 0.9, 0.85, "either_sufficient"),  # SFT->Swap-like: succeeds with either view removed
        (0.8, 0.4, 0.399, "wrist_dominant"),  # the boundary is inclusive: 0.4 >= 0.5 * 0.8
        (0.8, 0.399, 0.0, "both_needed"),  # just below it
        (0.0, 0.0, 0.0, "both_needed"),  # nothing succeeds: no view is sufficient
    ],
)
def test_regime_quadrants(clean, bt, bw, name):
    assert M.regime(clean, bt, bw) == name
    code = M.regime_code(name)
    assert M.REGIMES[code] == name and M.regime_name(float(code)) == name


def test_regime_ratio_and_codes():
    assert M.REGIME_CODES == {"both_needed": 0, "wrist_dominant": 1, "third_dominant": 2, "either_sufficient": 3}
    assert M.regime(0.9, 0.5, 0.0, sufficient_ratio=0.6) == "both_needed"
    assert M.regime(0.9, 0.5, 0.0, sufficient_ratio=0.5) == "wrist_dominant"
    with pytest.raises(ValueError, match=r"sufficient_ratio: expected a number in \(0, 1\], got 0"):
        M.regime(0.9, 0.5, 0.0, sufficient_ratio=0)
    with pytest.raises(ValueError, match=r"name: expected one of .*got 'collapsed'"):
        M.regime_code("collapsed")
    with pytest.raises(ValueError, match=r"code: expected one of 0..3, got 4"):
        M.regime_name(4)
    with pytest.raises(ValueError, match=r"code: expected one of 0..3, got 1.5"):
        M.regime_name(1.5)


def test_condition_names():
    assert M.intervention_conditions() == (
        "blackout_third",
        "blackout_wrist",
        "blur_third_0",
        "blur_wrist_0",
        "blur_third_6",
        "blur_wrist_6",
        "blur_third_8",
        "blur_wrist_8",
    )
    assert M.parse_condition("clean") == ("clean", None, None)
    assert M.parse_condition("noise") == ("shift", None, None)
    assert M.parse_condition("blackout_wrist") == ("blackout", "wrist", None)
    assert M.parse_condition("blur_third_8") == ("blur", "third", 8.0)
    with pytest.raises(ValueError, match=r"condition: expected 'clean'.*got 'blur_left_6'"):
        M.parse_condition("blur_left_6")
    with pytest.raises(ValueError, match=r"blur_strengths: expected finite numbers >= 0, got -1"):
        M.intervention_conditions((-1,))
    assert M.rollout_metric_name("clean") == "val/rollout/clean/success"
    assert M.rollout_metric_name("camera", "libero_object") == "val/rollout/camera/libero_object/success"


def test_reliance_map_points():
    rates = {"clean": 0.9, "blackout_third": 0.8, "blackout_wrist": 0.1, "blur_third_8": 0.7, "blur_wrist_8": 0.2}
    rates |= {"blur_third_0": 0.9, "blur_wrist_0": 0.88, "blur_third_6": 0.75}  # blur 6 lacks its pair
    assert M.reliance_map(rates) == [("blackout", 0.8, 0.1), ("blur 0", 0.9, 0.88), ("blur 8", 0.7, 0.2)]


# ------------------------------------------------------------------------------------ success rates
@dataclass
class _Spec:
    suite: str
    condition: str


@dataclass
class _Result:
    spec: _Spec
    success: bool
    error: str | None = None


def test_success_rates_pooled_not_averaged_and_crash_is_failure():
    results = [{"suite": "a", "condition": "clean", "success": True}] * 3 + [
        {"suite": "a", "condition": "clean", "success": False}
    ]
    results += [{"suite": "b", "condition": "clean", "success": True, "error": "MuJoCo crashed"}]  # counts as failure
    results += [_Result(_Spec("b", "camera"), True), _Result(_Spec("b", "camera"), False, error="")]
    counts = M.success_counts(results)
    assert counts == {("clean", "a"): (3, 4, 0), ("clean", "b"): (0, 1, 1), ("camera", "b"): (1, 2, 0)}
    rates = M.success_rates(results)
    # pooled over the 5 clean episodes (3/5), not the mean of the suite rates ((0.75 + 0) / 2)
    assert rates["clean"] == {"all": pytest.approx(0.6), "a": 0.75, "b": 0.0}
    assert rates["camera"] == {"all": 0.5, "b": 0.5}
    assert M.success_rates(counts) == rates


def test_pooled_total():
    counts = {("camera", "a"): (1, 10, 0), ("noise", "b"): (29, 30, 0), ("clean", "a"): (0, 100, 0)}
    # pooled: 30 / 40 = 0.75; the mean of the axis rates would be (0.1 + 0.967) / 2 = 0.53
    assert M.pooled_total(counts) == pytest.approx(0.75)
    assert M.pooled_total(counts, conditions=None) == pytest.approx(30 / 140)
    assert math.isnan(M.pooled_total(counts, conditions=["light"]))


def test_success_stats_count_completed_episodes_with_wilson_intervals():
    results = [{"suite": "a", "condition": "clean", "success": s} for s in (1, 1, 1, 0)]
    results += [{"suite": "b", "condition": "clean", "success": True, "error": "policy error: NaN"}]
    results += [{"suite": "b", "condition": "camera", "success": s} for s in (1, 0)]
    results += [{"suite": "a", "condition": "noise", "success": 0, "error": "worker 0 died"}]
    st = M.success_stats(results)
    assert list(st["clean"]) == ["all", "a", "b"]  # pooled first, then suites
    clean = st["clean"]["all"]
    assert (clean.successes, clean.completed, clean.crashed, clean.episodes) == (3, 4, 1, 5)
    assert clean.rate == 0.75  # the crashed episode has no outcome: not a failure
    assert clean.interval == M.wilson_interval(3, 4) and clean.lo < 0.75 < clean.hi
    assert math.isnan(st["clean"]["b"].rate) and math.isnan(st["clean"]["b"].lo)  # nothing measured
    assert M.success_stats(M.success_counts(results)) == st
    total = M.pooled_stat(results)  # camera + noise: 1 success of 2 completed, 1 crashed
    assert (total.successes, total.completed, total.crashed) == (1, 2, 1)
    # the older helpers keep their convention (a crash counts as a failure) unless asked
    assert M.success_rates(results)["clean"]["all"] == pytest.approx(0.6)
    assert M.success_rates(results, completed_only=True)["clean"]["all"] == 0.75
    assert M.pooled_total(results) == pytest.approx(1 / 3)
    assert M.pooled_total(results, completed_only=True) == 0.5


def test_summarize_evaluation_pairs_episodes_for_the_collapse_interval():
    def ep(cond, task, seed, success, error=""):
        return {"suite": "s", "task_id": task, "init_state": 0, "seed": seed, "condition": cond,
                "success": success, "error": error}  # fmt: skip

    results = []
    for k in range(10):  # wrist-reliant on 8 of 10 episodes, seeds paired across conditions
        results += [ep("clean", k, k, True), ep("blackout_third", k, k, k < 8), ep("blackout_wrist", k, k, False)]
    results.append(ep("blackout_wrist", 10, 10, False, error="worker 1 died"))  # unpaired and crashed
    out = M.summarize_evaluation(results, conditions=["clean", "blackout_third", "blackout_wrist", "camera"])
    assert isinstance(out, M.EvalSummary) and out.conditions == ["clean", "blackout_third", "blackout_wrist", "camera"]
    assert out.rates == {"clean": 1.0, "blackout_third": 0.8, "blackout_wrist": 0.0, "camera": pytest.approx(
        float("nan"), nan_ok=True)}  # fmt: skip
    assert {c: st.completed for c, st in out.stats.items()} == {
        "clean": 10, "blackout_third": 10, "blackout_wrist": 10, "camera": 0}  # fmt: skip
    assert out.no_completed == ["camera"] and out.crashed == 1 and out.suite_stats["blackout_wrist"]["s"].crashed == 1
    assert out.collapse_index == pytest.approx(0.8) and out.regime == "wrist_dominant" and out.regime_code == 1
    assert out.collapse_index_interval is not None
    lo, hi = out.collapse_index_interval
    assert out.collapse_index_n == 10 and 0.4 <= lo < 0.8 < hi <= 1.0
    assert (lo, hi) == M.collapse_index_interval(*M.paired_blackout_successes(results))
    assert out.intervals["blackout_third"] == M.wilson_interval(8, 10)
    assert out.shift_total is not None and out.shift_total.completed == 0 and math.isnan(out.shift_total.rate)
    c, t, w = M.paired_blackout_successes(list(reversed(results)))
    assert (sum(c), sum(t), sum(w), len(c)) == (10, 8, 0, 10)  # order-independent pairing
    # counts alone: the same stats, no interval (nothing to pair)
    alone = M.summarize_evaluation(M.success_counts(results), conditions=out.conditions)
    assert alone.stats == out.stats and alone.collapse_index == out.collapse_index
    assert alone.collapse_index_interval is None and "collapse_index_interval" not in alone.to_dict()


def test_eval_summary_json_layout_round_trip():
    """summary.json keeps its keys (recorded results and the report read them); the summary reads back from it."""
    results = [
        {"suite": s, "condition": c, "task_id": t, "init_state": 0, "seed": t, "success": (t + len(c)) % 3 > 0}
        for s in ("a", "b")
        for c in ("clean", "camera", "blackout_third", "blackout_wrist")
        for t in range(4)
    ]
    results.append({"suite": "a", "condition": "noise", "success": False, "error": "worker died"})  # fmt: skip
    out = M.summarize_evaluation(results, conditions=["clean", "camera", "noise", "blackout_third", "blackout_wrist"])
    out = dataclasses.replace(out, step=8, epoch=1, mesh_detail="full", seconds=2.5)
    d = out.to_dict()
    assert list(d) == ["step", "epoch", "rates", "intervals", "n", "suite_rates", "suite_intervals", "suite_n",
                       "counts", "crashed", "no_completed", "shift_total", "shift_total_interval", "shift_total_n",
                       "collapse_index", "collapse_index_interval", "collapse_index_n", "regime", "regime_code",
                       "mesh_detail", "seconds"]  # fmt: skip
    assert d["rates"]["noise"] is None and d["intervals"]["noise"] == [None, None] and d["no_completed"] == ["noise"]
    assert d["counts"]["camera/b"] == {"successes": 2, "episodes": 4, "crashed": 0, "completed": 4}
    assert d["shift_total_n"] == 8 and d["shift_total"] == 0.5 and d["regime_code"] == M.REGIME_CODES[d["regime"]]
    text = out.to_json()
    assert json.loads(text) == d
    back = M.EvalSummary.from_json(text)
    assert back.to_json() == text and back.stats == out.stats and back.suite_stats == out.suite_stats
    assert back.point() == out.point() and back.step == 8 and back.regime == out.regime
    point = M.EvalPoint.from_dict(out.point().to_dict())
    assert point.n == {"clean": 8, "camera": 8, "noise": 0, "blackout_third": 8, "blackout_wrist": 8}
    with pytest.raises(ValueError, match=r"expected the keys \['rates', 'suite_n', 'counts'\] of summary.json, missing "
                       r"\['suite_n', 'counts'\]"):  # fmt: skip
        M.EvalSummary.from_dict({"step": 3, "rates": {}})
    with pytest.raises(ValueError, match=r"step, epoch: expected the evaluated step and epoch, got None, None"):
        M.summarize_evaluation(results).point()


def test_episode_record_is_read_once_with_clear_errors():
    from lightning_vrob.sim.rollout import EpisodeResult, EpisodeSpec, episode_key

    spec = EpisodeSpec("s", 2, 7, "camera", seed=11, severity=3)
    res = EpisodeResult.failed(spec, "policy error: NaN", steps=4, worker=1)
    rec = M.EpisodeRecord.coerce(res)
    assert (rec.suite, rec.task_id, rec.init_state, rec.condition, rec.seed, rec.severity) == (
        "s",
        2,
        7,
        "camera",
        11,
        3,
    )
    assert rec.crashed and not rec.success and rec.steps == 4 and rec.worker == 1 and rec.plan_index is None
    assert episode_key(rec) == episode_key(spec) == episode_key(res) == ("s", 2, 7, "camera", 11, 3)
    assert M.episode_crashed(res) and not M.episode_success(res) and M.EpisodeRecord.coerce(rec) is rec
    # a runner's dict: numpy-free JSON types, the plan's fields first, the evaluation's context after
    out = M.EpisodeRecord.from_result({"success": True, "error": None, "score": 0.9, "suite": "other"}, spec,
                                      plan_index=3, global_step=100, epoch=2)  # fmt: skip
    assert out.suite == "s" and out.success and not out.crashed and out.error == "" and out.extra == {"score": 0.9}
    assert (out.plan_index, out.global_step, out.epoch, out.task_id) == (3, 100, 2, 2)
    line = json.loads(out.to_json())
    assert list(line)[:6] == ["suite", "task_id", "init_state", "condition", "seed", "severity"]
    assert line["score"] == 0.9 and line["crashed"] is False and M.EpisodeRecord.from_json(out.to_json()) == out
    # a crashed record is never a success; nan written as null
    crashed = M.EpisodeRecord.from_dict({"suite": "s", "success": True, "crashed": True, "wall_s": float("nan")})
    assert crashed.crashed and not crashed.success and json.loads(crashed.to_json())["wall_s"] is None
    with pytest.raises(ValueError, match=r"results\[1\]: expected an episode record with field\(s\) \['success'\]"):
        M.success_counts([{"suite": "s", "success": 1}, {"suite": "s", "condition": "clean"}])
    with pytest.raises(ValueError, match=r"record: expected 'task_id' to be an int or None, got 'two'"):
        M.EpisodeRecord.from_dict({"suite": "s", "task_id": "two", "success": True})
    with pytest.raises(
        TypeError, match=r"results\[0\]: expected an episode result \(EpisodeResult, EpisodeRecord or a "
    ):
        M.success_counts([3])


def test_success_counts_requires_fields():
    with pytest.raises(ValueError, match=r"results\[0\]: expected an episode record with field\(s\) \['suite'\]"):
        M.success_counts([{"condition": "clean", "success": True}])


def test_success_rate_metric_sums():
    m = M.SuccessRate()
    with pytest.warns(UserWarning, match="called before the ``update`` method"):
        assert math.isnan(float(m.compute()))
    m.update(torch.tensor([True, True, False]))
    m.update(torch.tensor([True]), crashed=torch.tensor([True]))
    assert float(m.compute()) == pytest.approx(0.5)
    assert int(m.episodes) == 4 and int(m.crashed) == 1
    with pytest.raises(ValueError, match=r"crashed: expected shape \(2,\) like success"):
        m.update(torch.tensor([True, False]), crashed=torch.tensor([True]))


# ------------------------------------------------------------------------------------ paired statistics
def test_paired_stats_hand_computed():
    # d = a - b = [0.3, -0.1, 0.4, 0.2]: mean 0.2, sample sd = sqrt(((0.1)^2 + 0.3^2 + 0.2^2 + 0) / 3) = sqrt(0.14/3)
    a = [0.5, 0.1, 0.6, 0.4]
    b = [0.2, 0.2, 0.2, 0.2]
    s = M.paired_stats(a, b)
    sd = math.sqrt(0.14 / 3)
    assert s.n == 4
    assert s.mean_a == pytest.approx(0.4) and s.mean_b == pytest.approx(0.2)
    assert s.d_mean == pytest.approx(0.2)
    assert s.d_std == pytest.approx(sd)
    assert s.t_stat == pytest.approx(0.2 / (sd / 2.0))  # = 1.8516
    assert s.t_stat == pytest.approx(1.851640, abs=1e-5)
    assert s.frac_a_gt_b == 0.75
    assert M.paired_t_statistic(a, b) == pytest.approx(s.t_stat)
    # the reducible sums give the same statistics when split into shards and added
    sums = M.paired_sums(a[:1], b[:1]) + M.paired_sums(a[1:], b[1:])
    split = M.paired_stats_from_sums(*sums.tolist())
    for field in ("n", "mean_a", "mean_b", "d_mean", "d_std", "t_stat", "frac_a_gt_b"):
        assert getattr(split, field) == pytest.approx(getattr(s, field), rel=1e-12)


def test_paired_stats_degenerate_cases():
    assert M.paired_stats([1.0, 1.0], [0.5, 0.5]).t_stat == math.inf
    assert M.paired_stats([0.5, 0.5], [1.0, 1.0]).t_stat == -math.inf
    assert M.paired_stats([0.5, 0.5], [0.5, 0.5]).t_stat == 0.0
    one = M.paired_stats([1.0], [0.0])
    assert one.d_mean == 1.0 and math.isnan(one.t_stat) and math.isnan(one.d_std)
    with pytest.raises(ValueError, match=r"a, b: expected 1-D sequences of equal length"):
        M.paired_stats([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match=r"a, b: expected at least one pair"):
        M.paired_stats([], [])


# ------------------------------------------------------------------------------------ plots
def test_plots_write_png(tmp_path):
    rates = {"clean": 0.9, "blackout_third": 0.85, "blackout_wrist": 0.05, "blur_third_6": 0.8, "blur_wrist_6": 0.3}
    p = plot_reliance_map(rates, tmp_path / "sub" / "map.png", title="step 100", regime="wrist_dominant")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    hist = [
        {"step": 200, "rates": {"clean": 0.5, "blackout_third": 0.4}, "collapse_index": 0.7},
        {"step": 100, "rates": {"clean": 0.2}, "collapse_index": float("nan")},
    ]
    q = plot_curves(hist, tmp_path / "curves.png")
    assert q.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match=r"rates: expected at least one pair"):
        plot_reliance_map({"clean": 0.9}, tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"regime: expected one of"):
        plot_reliance_map(rates, tmp_path / "x.png", regime="collapsed")
    with pytest.raises(ValueError, match=r"history: expected at least one evaluation"):
        plot_curves([], tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"history\[0\]: expected keys 'step' and 'rates'"):
        plot_curves([{"step": 1}], tmp_path / "x.png")


def test_success_profile_plot(tmp_path):
    rates = {"sft": {"Original": 0.9, "Camera": 0.6, "Total": 0.48}, "swap": {"Camera": 0.72, "Total": float("nan")}}
    ivs = {"sft": {"Camera": (0.45, 0.74)}, "swap": {"Camera": (0.57, 0.84), "Total": (0.5, 0.6)}}
    p = plot_success_profile(rates, tmp_path / "sub" / "t.png", intervals=ivs, title="Table 1")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match=r"rates: expected a non-empty mapping"):
        plot_success_profile({}, tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"rates\['sft'\]: expected a mapping column -> rate, got 0.5"):
        plot_success_profile({"sft": 0.5}, tmp_path / "x.png")  # type: ignore[dict-item]
    with pytest.raises(ValueError, match=r"rates: expected at least one finite rate in the columns \['Layout'\]"):
        plot_success_profile(rates, tmp_path / "x.png", columns=["Layout"])
    assert not (tmp_path / "x.png").exists()


def test_clustered_paired_test_is_mcnemar_with_one_episode_per_cluster():
    for a, b in [([1] * 10 + [0] * 2 + [1] * 5, [0] * 10 + [1] * 2 + [1] * 5), ([1, 0, 1, 1, 0], [0, 1, 0, 1, 0])]:
        r = M.clustered_paired_test(a, b, list(range(len(a))))
        assert r["p_value"] == pytest.approx(M.mcnemar_exact(a, b)["p_value"])
        assert r["diff"] == pytest.approx((sum(a) - sum(b)) / len(a)) and r["clusters"] == len(a)


def test_clustered_paired_test_counts_clusters_not_episodes():
    # d per cluster = (2, 0, 1): of the 4 sign patterns of (2, 1), +-3 are as extreme as the observed +3
    r = M.clustered_paired_test([1, 1, 1, 0, 1, 1], [0, 0, 1, 0, 0, 1], ["s1", "s1", "s2", "s2", "s3", "s3"])
    assert (r["n"], r["clusters"], r["diff"], r["p_value"]) == (6.0, 3.0, 0.5, 0.5)
    assert 0.0 <= r["lo"] <= 0.5 <= r["hi"] <= 1.0
    # the same 18 discordant episodes, three per start state: McNemar counts 18, the start states only 6
    a, b, c = [True] * 18, [False] * 18, [i // 3 for i in range(18)]
    assert M.clustered_paired_test(a, b, c)["p_value"] == pytest.approx(2 * 0.5**6)
    assert M.mcnemar_exact(a, b)["p_value"] == pytest.approx(2 * 0.5**18)
    same = M.clustered_paired_test([1, 0, 1], [1, 0, 1], [0, 0, 1])
    assert (same["diff"], same["lo"], same["hi"], same["p_value"]) == (0.0, 0.0, 0.0, 1.0)
    one = M.clustered_paired_test([1, 1, 0], [0, 0, 0], ["x", "x", "y"])  # +d and -d: nothing to tell apart
    assert one["p_value"] == 1.0 and one["diff"] == pytest.approx(2 / 3)


def test_across_seeds_test_is_a_t_test_over_seeds():
    # by hand: mean 0.06, sd 0.04, se 0.04 / sqrt(3), t(2, 0.975) = 4.3027: [0.06 -+ 0.0994]
    r = M.across_seeds_test([0.10, 0.02, 0.06])
    assert (r["seeds"], r["up"], r["down"]) == (3.0, 3.0, 0.0) and r["mean"] == pytest.approx(0.06)
    half = 4.302653 * 0.04 / math.sqrt(3)
    assert (r["lo"], r["hi"]) == (pytest.approx(0.06 - half), pytest.approx(0.06 + half))
    # t = 0.06 / (0.04 / sqrt 3) = 2.598 on 2 degrees of freedom: two-sided p = 0.1217
    assert r["p_value"] == pytest.approx(0.1217, abs=1e-4)
    assert M.across_seeds_test([0.1, 0.2], confidence=0.5)["hi"] < M.across_seeds_test([0.1, 0.2])["hi"]
    mixed = M.across_seeds_test([0.2, -0.1, 0.0])
    assert (mixed["up"], mixed["down"]) == (1.0, 1.0)
    one = M.across_seeds_test([0.3])
    assert one["mean"] == 0.3 and all(math.isnan(one[k]) for k in ("lo", "hi", "p_value"))
    flat = M.across_seeds_test([0.1, 0.1])  # no spread: an interval of width 0, no test
    assert (flat["lo"], flat["hi"]) == (0.1, 0.1) and math.isnan(flat["p_value"])


def test_across_seeds_test_rejects_bad_input():
    with pytest.raises(ValueError, match=r"diffs: expected one difference per seed, got none"):
        M.across_seeds_test([])
    with pytest.raises(ValueError, match=r"diffs: expected finite numbers, got \[0.1, nan\]"):
        M.across_seeds_test([0.1, float("nan")])
    with pytest.raises(ValueError, match=r"confidence: expected a value in \(0, 1\), got 0"):
        M.across_seeds_test([0.1, 0.2], confidence=0)


def test_clustered_paired_test_rejects_bad_input():
    with pytest.raises(ValueError, match=r"a, b, clusters: .* got 2, 2 and 1"):
        M.clustered_paired_test([1, 0], [0, 0], [0])
    with pytest.raises(ValueError, match=r"a, b, clusters: .* got 0, 0 and 0"):
        M.clustered_paired_test([], [], [])
    with pytest.raises(ValueError, match=r"confidence: expected a value in \(0, 1\), got 1.0"):
        M.clustered_paired_test([1], [0], [0], confidence=1.0)
    with pytest.raises(ValueError, match=r"resamples: expected an int >= 1, got 0"):
        M.clustered_paired_test([1], [0], [0], resamples=0)
