"""One cache root for everything lightning_vrob caches: tokenizer, MobileNetV2 weights, generated demos."""

from __future__ import annotations

from pathlib import Path

from lightning_vrob._cache import CACHE_ENV_VAR, cache_root
from lightning_vrob.backbones import mobilenet, tokenizer
from lightning_vrob.recipe import DataConfig
from lightning_vrob.recipe.build import demo_cache_dir


def test_every_cache_follows_the_env_var(monkeypatch, tmp_path):
    monkeypatch.setenv(CACHE_ENV_VAR, str(tmp_path))
    assert cache_root() == tmp_path
    assert tokenizer._cache_dir_for(None) == tmp_path / tokenizer._CACHE_SUBDIR
    assert mobilenet._cache(None) == tmp_path
    assert demo_cache_dir(DataConfig(frame_size=128), "libero_spatial") == tmp_path / "demos" / "libero_spatial_128px"


def test_default_root_and_explicit_demo_folder(monkeypatch, tmp_path):
    monkeypatch.delenv(CACHE_ENV_VAR, raising=False)
    assert cache_root() == Path.home() / ".cache" / "lightning_vrob"
    assert demo_cache_dir(DataConfig(frame_size=64), "libero_object") == cache_root() / "demos" / "libero_object_64px"
    monkeypatch.setenv(CACHE_ENV_VAR, str(tmp_path / "ignored"))  # an explicit cache_dir wins over the env var
    data = DataConfig(frame_size=64, cache_dir=str(tmp_path / "mine"))
    assert demo_cache_dir(data, "libero_object") == tmp_path / "mine" / "libero_object_64px"
