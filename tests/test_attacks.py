"""Tests of the pure attack functions in lightning_vrob.attacks."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from lightning_vrob.attacks import (
    fgsm_rs,
    perturbation_norms,
    pgd,
    project,
    random_start,
    resolve_eps,
    resolve_target_views,
)

EPS = 4 / 255


def _views(b: int = 4, size: int = 8, seed: int = 0, interior: bool = False) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    lo, hi = (0.1, 0.9) if interior else (0.0, 1.0)
    out = {v: lo + (hi - lo) * torch.rand(b, 3, size, size, generator=g) for v in ("third", "wrist")}
    if not interior:  # saturated pixels exercise the [0, 1] clamp
        out["third"][0] = 0.0
        out["wrist"][1] = 1.0
    return out


class _Net(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.a = nn.Conv2d(3, 4, 3, padding=1)
        self.b = nn.Conv2d(3, 4, 3, padding=1)
        self.head = nn.Linear(8, 1)

    def forward(self, v: dict[str, torch.Tensor]) -> torch.Tensor:
        f = torch.cat([torch.tanh(self.a(v["third"])).mean((2, 3)), torch.tanh(self.b(v["wrist"])).mean((2, 3))], 1)
        return (self.head(f) ** 2).mean()


def _linear_loss(w: dict[str, torch.Tensor]):
    return lambda v: sum((v[k] * w[k]).sum() for k in w)


@pytest.mark.parametrize("norm", ["linf", "l2"])
@pytest.mark.parametrize("steps", [1, 3])
def test_perturbation_inside_ball_and_image_in_unit_range(norm: str, steps: int) -> None:
    net, views = _Net(), _views()
    gen = torch.Generator().manual_seed(1)
    eps = {"third": EPS, "wrist": 2 * EPS} if norm == "linf" else {"third": 0.5, "wrist": 1.0}
    adv = pgd(net, views, eps, steps, alpha=eps if steps == 1 else None, norm=norm, generator=gen)
    for v in ("third", "wrist"):
        d = adv[v] - views[v]
        assert adv[v].min() >= 0 and adv[v].max() <= 1
        if norm == "linf":
            assert d.abs().max() <= eps[v] + 1e-6
            assert d.abs().max() > 0.5 * eps[v]  # it did move
        else:
            n = d.flatten(1).norm(dim=1)
            assert (n <= eps[v] * (1 + 1e-5)).all()
            assert n.max() > 0.5 * eps[v]


def test_linf_large_step_equals_eps_sign_grad() -> None:
    views = _views(interior=True)
    w = {v: torch.randn(1, 3, 8, 8, generator=torch.Generator().manual_seed(i)) for i, v in enumerate(views)}
    w["third"][0, 0, 0, :3] = 0.0  # zero gradient: stays at the random start
    for seed in range(3):  # whatever the random start
        adv = fgsm_rs(_linear_loss(w), views, EPS, alpha=2 * EPS, generator=torch.Generator().manual_seed(seed))
        for v in views:
            expected = (views[v] + EPS * w[v].sign()).clamp(0, 1)
            nz = (w[v] != 0).expand_as(expected)
            assert torch.equal(adv[v][nz], expected[nz])
        zero = adv["third"][:, 0, 0, :3] - views["third"][:, 0, 0, :3]
        assert zero.abs().max() <= EPS + 1e-7 and zero.abs().max() > 0


def test_linf_step_is_sign_of_gradient_from_random_start() -> None:
    views = _views(interior=True)
    w = {v: torch.randn(1, 3, 8, 8) for v in views}
    g0, g1 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    adv = fgsm_rs(_linear_loss(w), views, EPS, alpha=EPS / 2, generator=g0)
    start = {v: random_start(views[v], EPS, "linf", g1) for v in ("third", "wrist")}
    for v in views:
        expected = views[v] + (start[v] + EPS / 2 * w[v].sign()).clamp(-EPS, EPS)
        torch.testing.assert_close(adv[v], expected, atol=1e-6, rtol=0)


def test_l2_step_is_normalised_per_sample_and_view() -> None:
    views = _views(interior=True)
    scale = torch.tensor([1.0, 10.0, 100.0, 1000.0]).view(4, 1, 1, 1)
    w = {"third": torch.randn(4, 3, 8, 8) * scale, "wrist": torch.randn(4, 3, 8, 8) * 1e-3}
    eps = {"third": 0.3, "wrist": 0.2}
    adv = pgd(_linear_loss(w), views, eps, 1, alpha=eps, norm="l2", random_init=False)
    for v in views:
        d = adv[v] - views[v]
        torch.testing.assert_close(d.flatten(1).norm(dim=1), torch.full((4,), eps[v]), rtol=1e-4, atol=0)
        cos = torch.nn.functional.cosine_similarity(d.flatten(1), w[v].flatten(1), dim=1)
        assert (cos > 0.9999).all()


@pytest.mark.parametrize("target,other", [("third", "wrist"), ("wrist", "third")])
def test_single_view_attack_leaves_other_view_bit_identical(target: str, other: str) -> None:
    net, views = _Net(), _views()
    before = {k: v.clone() for k, v in views.items()}
    adv = fgsm_rs(net, views, EPS, target_views=target, generator=torch.Generator().manual_seed(0))
    assert torch.equal(adv[other], before[other])
    assert adv[other].data_ptr() == views[other].data_ptr()  # passed through, not recomputed
    assert not torch.equal(adv[target], before[target])
    for k in views:  # inputs are never modified in place
        assert torch.equal(views[k], before[k])


def test_parameter_grads_untouched() -> None:
    net, views = _Net(), _views()
    net.head.weight.grad = torch.ones_like(net.head.weight)
    fgsm_rs(net, views, EPS)
    pgd(net, views, EPS, 3, norm="l2")
    assert torch.equal(net.head.weight.grad, torch.ones_like(net.head.weight))
    assert all(p.grad is None for n, p in net.named_parameters() if n != "head.weight")


def test_deterministic_given_generator() -> None:
    net, views = _Net(), _views()
    a = fgsm_rs(net, views, EPS, alpha=EPS / 2, generator=torch.Generator().manual_seed(3))
    b = fgsm_rs(net, views, EPS, alpha=EPS / 2, generator=torch.Generator().manual_seed(3))
    c = fgsm_rs(net, views, EPS, alpha=EPS / 2, generator=torch.Generator().manual_seed(4))
    assert all(torch.equal(a[v], b[v]) for v in views)
    assert not torch.equal(a["third"], c["third"])


def test_pgd_reaches_the_corner_of_a_linear_loss() -> None:
    views = _views(interior=True)
    w = {v: torch.randn(1, 3, 8, 8) for v in views}
    adv = pgd(_linear_loss(w), views, EPS, 10, random_init=False)
    for v in views:
        torch.testing.assert_close(adv[v] - views[v], (EPS * w[v].sign()).expand_as(adv[v]), atol=1e-6, rtol=0)


def test_unused_view_and_zero_budget() -> None:
    views = _views()
    loss = lambda v: (v["third"] ** 2).sum()  # noqa: E731 - ignores the wrist view (gradient None)
    adv = fgsm_rs(loss, views, {"third": EPS, "wrist": EPS}, generator=torch.Generator().manual_seed(0))
    dw = (adv["wrist"] - views["wrist"]).abs().max()
    assert 0 < dw <= EPS + 1e-7  # random start only
    adv0 = fgsm_rs(loss, views, {"third": EPS, "wrist": 0.0})
    assert torch.equal(adv0["wrist"], views["wrist"])


def test_works_under_no_grad_and_inference_callers() -> None:
    net, views = _Net(), _views()
    ref = fgsm_rs(net, views, EPS, alpha=2 * EPS, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        adv = fgsm_rs(net, views, EPS, alpha=2 * EPS, generator=torch.Generator().manual_seed(0))
    assert all(torch.equal(ref[v], adv[v]) for v in views)
    with pytest.raises(RuntimeError, match="does not depend on any attacked view"):
        fgsm_rs(lambda v: net(views), views, EPS)  # ignores its argument


def test_runs_under_bf16_autocast() -> None:
    net, views = _Net(), _views()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        adv = fgsm_rs(net, views, EPS)
    assert adv["third"].dtype == torch.float32
    assert (adv["third"] - views["third"]).abs().max() <= EPS + 1e-6


def test_project_and_norms() -> None:
    d = torch.tensor([[[[3.0, 4.0]]], [[[0.3, 0.4]]]])
    p = project(d, 1.0, "l2")
    torch.testing.assert_close(p.flatten(1).norm(dim=1), torch.tensor([1.0, 0.5]))
    assert torch.equal(project(d, 0.35, "linf"), d.clamp(-0.35, 0.35))
    linf, l2 = perturbation_norms(torch.zeros(2, 1, 1, 2), d)
    assert float(linf) == 4.0 and abs(float(l2) - 2.75) < 1e-6


def test_validation_errors() -> None:
    net, views = _Net(), _views()
    with pytest.raises(ValueError, match="norm: expected one of"):
        fgsm_rs(net, views, EPS, norm="l1")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="eps: expected a finite number >= 0 for view 'third', got -0.1"):
        fgsm_rs(net, views, -0.1)
    with pytest.raises(ValueError, match=r"eps: no budget for target view\(s\) \['wrist'\]"):
        fgsm_rs(net, views, {"third": EPS})
    with pytest.raises(ValueError, match="alpha: expected a finite number"):
        fgsm_rs(net, views, EPS, alpha=float("nan"))
    with pytest.raises(ValueError, match="steps: expected an int >= 1, got 0"):
        pgd(net, views, EPS, 0)
    with pytest.raises(ValueError, match="target_views: expected one of"):
        fgsm_rs(net, views, EPS, target_views="left")
    with pytest.raises(ValueError, match=r"target_views: unknown view\(s\) \['side'\]"):
        fgsm_rs(net, views, EPS, target_views=["side"])
    with pytest.raises(ValueError, match="loss_fn: expected a scalar Tensor, got \\(4,\\)"):
        fgsm_rs(lambda v: v["third"].sum((1, 2, 3)), views, EPS)
    with pytest.raises(RuntimeError, match="does not require grad"):
        fgsm_rs(lambda v: v["third"].detach().sum(), views, EPS)
    for bad in (0.0, True, float("inf")):  # a bool is not a scale (True would pass as 1)
        with pytest.raises(ValueError, match="loss_scale: expected a finite number > 0"):
            fgsm_rs(net, views, EPS, loss_scale=bad)
    assert resolve_target_views("both") == ("third", "wrist")
    assert resolve_eps({"third": 1, "wrist": 2, "x": 3}, ("wrist",)) == {"wrist": 2.0}


@pytest.mark.parametrize(
    "module",
    [
        "lightning_vrob.attacks",
        "lightning_vrob.views",
        "lightning_vrob.callbacks._schedule",
        "lightning_vrob.metrics.success",
        "lightning_vrob.report.cli",
        "lightning_vrob.report.markdown",
    ],
)
def test_docstring_examples_run(module: str) -> None:
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
