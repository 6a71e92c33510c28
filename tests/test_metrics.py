"""Tests of lightning_vrob.metrics: collapse index, regimes, success rates, paired statistics, plots."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch

from lightning_vrob import metrics as M
from lightning_vrob.plots import plot_curves, plot_reliance_map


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
        (0.988, 0.988, 0.0, "wrist_dominant"),  # paper Direct AT
        (0.978, 0.084, 0.0, "both_needed"),  # paper SFT->AT: asymmetric, but no view suffices
        (0.956, 0.02, 0.03, "both_needed"),  # SFT
        (0.963, 0.9, 0.85, "either_sufficient"),  # SFT->Swap
        (0.492, 0.50, 0.0, "wrist_dominant"),  # Table 7 3rd-only-AT ... mirrored below
        (0.492, 0.0, 0.50, "third_dominant"),
        (0.8, 0.4, 0.399, "wrist_dominant"),  # the boundary is inclusive: 0.4 >= 0.5 * 0.8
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


def test_success_counts_requires_fields():
    with pytest.raises(ValueError, match=r"results\[0\]: expected fields 'suite' and 'condition'"):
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
