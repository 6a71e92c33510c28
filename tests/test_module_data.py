"""The module with the real data pipeline: statistics travel from the datamodule into checkpoints."""

import lightning as L
import numpy as np
import torch

from lightning_vrob.data import MultiViewDataModule
from lightning_vrob.data.stats import ActionStats
from lightning_vrob.data.synthetic import write_synthetic_libero_hdf5
from lightning_vrob.module import MultiViewVLAModule


def test_action_stats_saved_in_checkpoint_and_used_for_prediction(tmp_path):
    path = write_synthetic_libero_hdf5(tmp_path / "toy_demo.hdf5", num_demos=4, length=20, image_size=32, seed=0)
    dm = MultiViewDataModule(paths=[path], batch_size=4, chunk_len=8, val_fraction=0.25, seed=0)
    torch.manual_seed(0)
    m = MultiViewVLAModule(backbone="cnn", image_size=32, hidden_size=32, head_mlp_dim=64, warmup_steps=0)
    trainer = L.Trainer(
        max_steps=3,
        accelerator="cpu",
        logger=False,
        enable_progress_bar=False,
        default_root_dir=tmp_path,
        enable_model_summary=False,
        limit_val_batches=1,
    )
    trainer.fit(m, datamodule=dm)
    assert m.action_stats is not None
    ckpt = tmp_path / "m.ckpt"
    trainer.save_checkpoint(ckpt)

    loaded = MultiViewVLAModule.load_from_checkpoint(ckpt)
    assert ActionStats.from_dict(loaded.action_stats) == dm.action_stats
    batch = next(iter(dm.val_dataloader()))
    raw = loaded.predict_action_chunk(batch["views"], batch["instruction"], batch["proprio"])
    normalised = loaded.head.predict(loaded.eval().encode(batch["views"], batch["instruction"]), batch["proprio"])
    expected = dm.action_stats.unnormalize(normalised.detach())
    np.testing.assert_allclose(raw.numpy(), expected.numpy(), rtol=1e-5, atol=1e-6)
