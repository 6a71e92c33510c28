import lightning as L
import pytest
import torch
from tests.conftest import make_batch
from torch.utils.data import DataLoader

from lightning_vrob.batch import BatchContractError
from lightning_vrob.module import MultiViewVLAModule, cosine_with_warmup


def _cnn(**kw) -> MultiViewVLAModule:
    torch.manual_seed(0)
    args = dict(
        backbone="cnn", image_size=32, hidden_size=32, head_mlp_dim=64, warmup_steps=2, lr_backbone=3e-3, lr_head=3e-3
    )
    args.update(kw)
    return MultiViewVLAModule(**args)


class _FixedBatches(torch.utils.data.Dataset):
    def __init__(self, batch, n):
        self.batch, self.n = batch, n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return self.batch


def _loader(batch, n):
    return DataLoader(_FixedBatches(batch, n), batch_size=None)


def test_loss_gradient_reaches_both_views():
    m = _cnn()
    b = make_batch()
    for v in b["views"].values():
        v.requires_grad_(True)
    m.action_loss(b).backward()
    assert b["views"]["third"].grad.abs().sum() > 0
    assert b["views"]["wrist"].grad.abs().sum() > 0


def test_per_sample_loss_mean_equals_scalar():
    m = _cnn().eval()
    b = make_batch()
    assert torch.allclose(m.action_loss(b, reduction="none").mean(), m.action_loss(b), atol=1e-6)
    with pytest.raises(ValueError, match="reduction: expected 'mean' or 'none', got 'sum'"):
        m.action_loss(b, reduction="sum")


@pytest.mark.parametrize("head", ["oft", "flow"])
def test_overfits_fixed_batch_in_20_steps(tmp_path, head):
    m = _cnn(head=head)
    b = make_batch(b=8)
    first = float(m.action_loss(b))
    trainer = L.Trainer(
        max_steps=20,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        default_root_dir=tmp_path,
        enable_model_summary=False,
    )
    trainer.fit(m, _loader(b, 20))
    with torch.no_grad():
        last = float(m.action_loss(b))
    assert last < 0.7 * first, (first, last)


def test_training_step_validates_batch(tmp_path):
    m = _cnn()
    b = make_batch()
    b["views"]["third"] = (b["views"]["third"] * 255).to(torch.uint8)
    trainer = L.Trainer(
        max_steps=1,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        default_root_dir=tmp_path,
        enable_model_summary=False,
    )
    with pytest.raises(BatchContractError, match="uint8"):
        trainer.fit(m, _loader(b, 1))


class _MeanColourBackbone(torch.nn.Module):
    """A backbone registered by a test: each query token is a linear map of the two views' mean colours."""

    def __init__(self, hidden_size: int = 128, num_queries: int = 8, image_size: int = 128) -> None:
        super().__init__()
        self.hidden_size, self.num_queries = hidden_size, num_queries
        self.proj = torch.nn.Linear(6, hidden_size * num_queries)

    def forward(self, views, instruction):
        colours = torch.cat([views["third"].mean(dim=(2, 3)), views["wrist"].mean(dim=(2, 3))], dim=1)
        return self.proj(colours).view(-1, self.num_queries, self.hidden_size)


def test_backbone_is_chosen_by_its_registered_name():
    """A new backbone is one class plus one ``register_backbone`` line; the module builds it by name."""
    from lightning_vrob.backbones import register_backbone, registered_backbones

    register_backbone("test_mean_colour")(_MeanColourBackbone)
    register_backbone("test_mean_colour")(_MeanColourBackbone)  # the same class again: a no-op
    assert {"cnn", "mobilenet", "test_mean_colour"} <= set(registered_backbones())
    m = _cnn(backbone="test_mean_colour", lora=False)
    assert isinstance(m.backbone, _MeanColourBackbone) and m.backbone.hidden_size == 32
    b = make_batch()
    b["views"]["wrist"].requires_grad_(True)
    m.action_loss(b).backward()
    assert float(b["views"]["wrist"].grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="register_backbone: 'cnn' is already registered by SmallCNNBackbone"):
        register_backbone("cnn")(_MeanColourBackbone)
    with pytest.raises(ValueError, match="register_backbone: expected a non-empty name, got ' '"):
        register_backbone(" ")
    with pytest.raises(TypeError, match="register_backbone: expected a class or function, got 'x'"):
        register_backbone("test_str")("x")  # type: ignore[arg-type]


def test_constructor_validation():
    with pytest.raises(ValueError, match=r"head: expected one of \['flow', 'oft'\] \(see register_head\), got 'mlp'"):
        MultiViewVLAModule(backbone="cnn", head="mlp")
    with pytest.raises(ValueError, match="chunk_len: expected a positive int, got 0"):
        MultiViewVLAModule(backbone="cnn", chunk_len=0)
    with pytest.raises(ValueError, match="warmup_steps"):
        MultiViewVLAModule(backbone="cnn", warmup_steps=-1)


def test_predict_action_chunk_shape_and_proprio_check():
    m = _cnn()
    b = make_batch(b=3)
    out = m.predict_action_chunk(b["views"], b["instruction"], b["proprio"])
    assert out.shape == (3, 8, 7) and out.dtype == torch.float32
    assert m.training  # mode restored
    with pytest.raises(ValueError, match="proprio: this policy was trained with proprio of dim 8"):
        m.predict_action_chunk(b["views"], b["instruction"])
    with pytest.raises(ValueError, match="instruction: expected 3 strings, got 2"):
        m.predict_action_chunk(b["views"], b["instruction"][:2], b["proprio"])


def test_optimizer_groups_use_paper_learning_rates(tmp_path):
    m = _cnn(lr_backbone=1e-4, lr_head=2e-5, warmup_steps=300)
    trainer = L.Trainer(
        max_steps=1000,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        default_root_dir=tmp_path,
    )
    m.trainer = trainer
    cfg = m.configure_optimizers()
    lrs = {g["name"]: g["initial_lr"] for g in cfg["optimizer"].param_groups}
    assert lrs == {"backbone": 1e-4, "head": 2e-5}


def test_cosine_with_warmup_shape():
    assert cosine_with_warmup(0, 300, 1000) == pytest.approx(1 / 300)
    assert cosine_with_warmup(299, 300, 1000) == pytest.approx(1.0)
    assert cosine_with_warmup(300, 300, 1000) == pytest.approx(1.0)
    assert cosine_with_warmup(650, 300, 1000) == pytest.approx(0.5)
    assert cosine_with_warmup(1000, 300, 1000) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.slow
def test_tiny_qwen_trains_20_steps_and_loss_falls(tmp_path):
    """Acceptance of the foundation issue: the tiny Qwen3.5 + LoRA + OFT module overfits a fixed batch."""
    torch.manual_seed(0)
    m = MultiViewVLAModule(
        backbone="tiny-qwen3.5", image_size=64, lr_backbone=1e-3, lr_head=1e-3, warmup_steps=0, head_mlp_dim=128
    )
    assert m.lora_modules and not any("patch_embed" in n for n in m.lora_modules)
    b = make_batch(b=4, size=64)
    with torch.no_grad():
        first = float(m.eval().action_loss(b))
    m.train()
    trainer = L.Trainer(
        max_steps=20,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        default_root_dir=tmp_path,
        enable_model_summary=False,
    )
    trainer.fit(m, _loader(b, 20))
    with torch.no_grad():
        last = float(m.eval().action_loss(b))
    assert last < 0.8 * first, (first, last)
    for v in b["views"].values():
        v.requires_grad_(True)
    m.train().action_loss(b).backward()
    assert b["views"]["third"].grad.abs().sum() > 0 and b["views"]["wrist"].grad.abs().sum() > 0
