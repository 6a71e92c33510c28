import pytest
import torch

from lightning_vrob.heads import FlowMatchingHead, OFTHead, build_head, get_head, register_head, registered_heads


def test_oft_l1_loss_matches_definition():
    torch.manual_seed(0)
    head = OFTHead(hidden_size=16, chunk_len=8, action_dim=7, proprio_dim=3, mlp_dim=32)
    h, a, p = torch.randn(4, 8, 16), torch.randn(4, 8, 7), torch.randn(4, 3)
    pred = head(h, p)
    assert torch.allclose(head.loss(h, a, p), (pred - a).abs().mean())
    assert head.loss(h, a, p, reduction="none").shape == (4,)


def test_oft_rejects_wrong_query_shape_and_missing_proprio():
    head = OFTHead(hidden_size=16, chunk_len=8, action_dim=7, proprio_dim=3)
    with pytest.raises(ValueError, match=r"hidden: expected query hidden states \(B, 8, 16\), got \(2, 4, 16\)"):
        head(torch.randn(2, 4, 16), torch.randn(2, 3))
    with pytest.raises(ValueError, match="proprio: this head expects proprio of dim 3"):
        head(torch.randn(2, 8, 16))


def test_flow_head_learns_a_constant_chunk():
    torch.manual_seed(0)
    head = FlowMatchingHead(hidden_size=8, chunk_len=4, action_dim=2, mlp_dim=64, num_inference_steps=10)
    target = torch.tensor([[0.5, -0.5]]).repeat(4, 1)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    h = torch.zeros(16, 4, 8)
    g = torch.Generator().manual_seed(1)
    for _ in range(400):
        loss = head.loss(h, target.expand(16, 4, 2), generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = head.predict(h[:4], generator=torch.Generator().manual_seed(2))
    assert (pred - target).abs().mean() < 0.1


def test_flow_times_follow_beta_and_stay_in_range():
    head = FlowMatchingHead(hidden_size=8, chunk_len=4, action_dim=2)
    t = head.sample_times(20000, torch.device("cpu"), torch.Generator().manual_seed(0))
    assert float(t.min()) >= head.time_eps and float(t.max()) <= 1.0
    # Beta(1.5, 1) has mean 0.6
    assert abs(float(t.mean()) - (head.time_eps + (1 - head.time_eps) * 0.6)) < 0.01


def test_build_head_validates_kind():
    with pytest.raises(
        ValueError, match=r"head: expected one of \['flow', 'oft'\] \(see register_head\), got 'diffusion'"
    ):
        build_head("diffusion", hidden_size=8)
    with pytest.raises(ValueError, match="num_inference_steps"):
        FlowMatchingHead(hidden_size=8, num_inference_steps=0)


def test_register_head_adds_a_named_head():
    class ScaledOFTHead(OFTHead):
        pass

    try:
        assert register_head("test_scaled_oft")(ScaledOFTHead) is ScaledOFTHead
        assert register_head("test_scaled_oft")(ScaledOFTHead) is ScaledOFTHead  # the same object again: a no-op
        assert get_head("test_scaled_oft") is ScaledOFTHead and "test_scaled_oft" in registered_heads()
        assert isinstance(build_head("test_scaled_oft", hidden_size=8, chunk_len=2), ScaledOFTHead)
        with pytest.raises(ValueError, match="register_head: 'oft' is already registered by OFTHead"):
            register_head("oft")(ScaledOFTHead)
        with pytest.raises(ValueError, match="register_head: expected a non-empty name, got ''"):
            register_head("")
        with pytest.raises(TypeError, match="register_head: expected a class or function, got 3"):
            register_head("three")(3)
    finally:
        from lightning_vrob.heads import registry

        registry._HEADS._items.pop("test_scaled_oft", None)
