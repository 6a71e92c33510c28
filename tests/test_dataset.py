"""MultiViewChunkDataset over LIBERO-layout HDF5 files, and ActionStats."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from lightning_vrob.batch import validate_batch
from lightning_vrob.data import (
    ActionStats,
    DataFormatError,
    MissingKeyError,
    MultiViewChunkDataset,
    collate_batch,
    instruction_from_filename,
    task_instruction,
    write_synthetic_libero_hdf5,
    write_synthetic_libero_suite,
)
from lightning_vrob.data.synthetic import simulate_episode


@pytest.fixture(scope="module")
def suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("suite")
    write_synthetic_libero_suite(d, num_tasks=2, num_demos=3, length=14, image_size=32, length_jitter=3)
    return d


@pytest.fixture(scope="module")
def one_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic_libero_hdf5(
        tmp_path_factory.mktemp("one") / "pick_demo.hdf5", num_demos=2, length=10, image_size=16
    )


def test_items_collate_into_a_valid_batch(suite: Path) -> None:
    ds = MultiViewChunkDataset(suite, chunk_len=8)
    assert ds.num_episodes == 6 and len(ds) == sum(e.length for e in ds.episodes)
    item = ds[3]
    for v in ("third", "wrist"):
        x = item["views"][v]
        assert x.dtype == torch.float32 and tuple(x.shape) == (3, 32, 32)
        assert 0.0 <= float(x.min()) and float(x.max()) <= 1.0
    assert item["actions"].dtype == torch.float32 and tuple(item["actions"].shape) == (8, 7)
    assert tuple(item["proprio"].shape) == (8,)
    batch = collate_batch([ds[i] for i in range(0, len(ds), 7)])
    b = validate_batch(batch, chunk_len=8, action_dim=7, proprio_dim=8)
    assert b == len(batch["instruction"]) and batch["action_is_pad"].shape == (b, 8)
    assert set(batch["instruction"]) == {task_instruction(0), task_instruction(1)}


def test_instruction_comes_from_problem_info(one_file: Path) -> None:
    ds = MultiViewChunkDataset(one_file)
    assert ds[0]["instruction"] == task_instruction(0)  # not the file name "pick"


def test_flip_happens_once(one_file: Path) -> None:
    with h5py.File(one_file, "r") as f:
        raw_third = f["data/demo_1/obs/agentview_rgb"][()]
        raw_wrist = f["data/demo_1/obs/eye_in_hand_rgb"][()]
    ds = MultiViewChunkDataset(one_file, use_proprio=False)
    g, t = 1, 4
    idx = ds.episode_ids.index(g)
    i = int(sum(e.length for e in ds.episodes[:idx])) + t
    assert ds.locate(i) == (g, t)
    item = ds[i]
    got = (item["views"]["third"] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    np.testing.assert_array_equal(got, raw_third[t][::-1, ::-1])
    got_w = (item["views"]["wrist"] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    np.testing.assert_array_equal(got_w, raw_wrist[t][::-1, ::-1])
    # the upright render, as the synthetic writer produced it before storing upside down
    rng = np.random.default_rng([0, 0])  # the writer's stream (seed 0, task 0; no length jitter)
    simulate_episode(rng, 10, 16, 0)  # demo_0
    upright = simulate_episode(rng, 10, 16, 0)["third"][t]
    np.testing.assert_array_equal(got, upright)
    # flip=False returns the stored array untouched; the cached path flips exactly once too
    raw = MultiViewChunkDataset(one_file, flip=False, use_proprio=False)[i]["views"]["third"]
    np.testing.assert_array_equal((raw * 255).round().to(torch.uint8).permute(1, 2, 0).numpy(), raw_third[t])
    cached = MultiViewChunkDataset(one_file, use_proprio=False, cache_in_memory=True)
    assert cached.cached
    torch.testing.assert_close(cached[i]["views"]["third"], item["views"]["third"], rtol=0, atol=0)


def test_chunk_is_padded_by_repeating_the_last_action(one_file: Path) -> None:
    ds = MultiViewChunkDataset(one_file, chunk_len=5, normalization="none")
    with h5py.File(one_file, "r") as f:
        actions = f["data/demo_0/actions"][()].astype(np.float32)
    n = actions.shape[0]
    last = ds[n - 1]
    np.testing.assert_allclose(last["actions"].numpy(), np.repeat(actions[-1:], 5, 0))
    assert last["action_is_pad"].tolist() == [False, True, True, True, True]
    near = ds[n - 3]
    np.testing.assert_allclose(near["actions"].numpy(), np.concatenate([actions[-3:], actions[-1:], actions[-1:]]))
    assert near["action_is_pad"].tolist() == [False, False, False, True, True]
    mid = ds[2]
    np.testing.assert_allclose(mid["actions"].numpy(), actions[2:7])
    assert not mid["action_is_pad"].any()


def test_actions_and_proprio_are_normalised_with_dataset_stats(one_file: Path) -> None:
    ds = MultiViewChunkDataset(one_file, chunk_len=4)
    with h5py.File(one_file, "r") as f:
        raw_a = np.concatenate([f[f"data/demo_{i}/actions"][()] for i in range(2)]).astype(np.float32)
        ee = f["data/demo_0/obs/ee_states"][()]
        grip = f["data/demo_0/obs/gripper_states"][()]
    st = ds.action_stats
    assert st.mode == "bounds_q99" and st.unnormalized_dims == (6,)
    np.testing.assert_allclose(st.q01, np.quantile(raw_a.astype(np.float64), 0.01, axis=0), rtol=1e-6)
    a = ds[1]["actions"].numpy()
    assert np.abs(a).max() <= 1.0
    np.testing.assert_allclose(a, st.normalize(raw_a[1:5]), atol=1e-6)
    np.testing.assert_array_equal(a[:, 6], raw_a[1:5, 6])  # gripper passes through
    raw = MultiViewChunkDataset(one_file, normalization="none")
    np.testing.assert_allclose(raw[3]["proprio"].numpy(), np.concatenate([ee[3], grip[3]]).astype(np.float32))
    assert ds.proprio_stats.mode == "none"  # raw proprio by default (env proprio feeds the policy as is)
    ms = MultiViewChunkDataset(one_file, normalization="mean_std", raw_gripper=False, proprio_normalization=None)
    assert ms.action_stats.unnormalized_dims == () and ms.proprio_stats.mode == "mean_std"
    np.testing.assert_allclose(ms.proprio_stats.unnormalize(ms[3]["proprio"].numpy()), raw[3]["proprio"], atol=1e-5)


def test_resize_and_cache_agree(one_file: Path) -> None:
    lazy = MultiViewChunkDataset(one_file, image_size=(8, 12))
    cached = MultiViewChunkDataset(one_file, image_size=(8, 12), cache_in_memory=True)
    for i in (0, 7, len(lazy) - 1):
        a, b = lazy[i]["views"]["wrist"], cached[i]["views"]["wrist"]
        assert tuple(a.shape) == (3, 8, 12)
        assert float((a - b).abs().max()) <= 0.5 / 255 + 1e-6


def test_subset_probe_and_pickle(suite: Path) -> None:
    ds = MultiViewChunkDataset(suite, chunk_len=4)
    sub = ds.subset([1, 4])
    assert sub.episode_ids == [1, 4] and sub.action_stats is ds.action_stats
    assert len(sub) == ds.all_episodes[1].length + ds.all_episodes[4].length
    assert sub.locate(0) == (1, 0) and sub.describe(0)["key"] == ds.all_episodes[1].key
    _ = ds[0]  # opens an HDF5 handle in this process
    clone = pickle.loads(pickle.dumps(ds))  # handles are not pickled (spawned workers reopen)
    torch.testing.assert_close(clone[5]["views"]["third"], ds[5]["views"]["third"])

    draws = ds.probe_indices(8, draws=3, seed=1)
    assert draws == ds.probe_indices(8, draws=3, seed=1)
    assert draws[0] != draws[1] and len(draws) == 3
    for idx in draws:
        assert len(idx) == 8 and len(set(idx)) == 8
        tasks = []
        for i in idx:
            g, t = ds.locate(i)
            length = ds.all_episodes[g].length
            assert int(np.floor(0.25 * length)) <= t < int(np.ceil(0.75 * length))
            tasks.append(ds.all_episodes[g].task)
        counts = [tasks.count(k) for k in set(tasks)]
        assert len(counts) == 2 and max(counts) - min(counts) <= 1
    with pytest.raises(ValueError, match="mid-episode frames"):
        ds.probe_indices(10_000)


def test_data_reexports_the_public_names_of_its_sources() -> None:
    # data.sources owns the list; lightning_vrob.data re-exports each of its names (the same objects)
    import lightning_vrob.data as data
    from lightning_vrob.data import sources

    assert set(sources.__all__) <= set(data.__all__)
    assert all(getattr(data, name) is getattr(sources, name) for name in sources.__all__)
    assert {"index_colour", "task_instruction", "write_synthetic_libero_hdf5"} <= set(data.__all__)  # lazy ones too


def test_instruction_from_filename_follows_libero() -> None:
    assert instruction_from_filename("KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5") == "turn on the stove"
    assert instruction_from_filename("LIVING_ROOM_SCENE10_put_the_bowl_demo.hdf5") == "put the bowl"
    assert instruction_from_filename("pick_up_the_black_bowl_demo.hdf5") == "pick up the black bowl"


def test_instruction_falls_back_to_the_file_name(tmp_path: Path) -> None:
    p = write_synthetic_libero_hdf5(tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5", num_demos=1, length=4)
    with h5py.File(p, "a") as f:
        del f["data"].attrs["problem_info"]
        del f["data"].attrs["bddl_file_content"]
    assert MultiViewChunkDataset(p)[0]["instruction"] == "turn on the stove"


def test_instruction_from_the_bddl_text_when_problem_info_is_missing(tmp_path: Path) -> None:
    p = write_synthetic_libero_hdf5(tmp_path / "x_demo.hdf5", num_demos=1, length=4)
    with h5py.File(p, "a") as f:
        del f["data"].attrs["problem_info"]
        f["data"].attrs["bddl_file_content"] = (
            "(define (problem P)\n  (:language Put the (red) bowl\n    on the plate)\n  (:objects a - b)\n)"
        )
    assert MultiViewChunkDataset(p)[0]["instruction"] == "Put the (red) bowl on the plate"


# ------------------------------------------------------------------------------------------------ errors
def test_missing_paths_and_bad_arguments(tmp_path: Path, one_file: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nope.hdf5"):
        MultiViewChunkDataset(tmp_path / "nope.hdf5")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no \*\.hdf5 files"):
        MultiViewChunkDataset(tmp_path / "empty")
    with pytest.raises(ValueError, match="chunk_len"):
        MultiViewChunkDataset(one_file, chunk_len=0)
    with pytest.raises(ValueError, match="view_keys"):
        MultiViewChunkDataset(one_file, view_keys={"third": "agentview_rgb"})
    with pytest.raises(ValueError, match="normalization"):
        MultiViewChunkDataset(one_file, normalization="minmax")
    with pytest.raises(ValueError, match="image_size"):
        MultiViewChunkDataset(one_file, image_size=(0, 4))
    with pytest.raises(ValueError, match=r"image_size: expected an int or \(height, width\)"):
        MultiViewChunkDataset(one_file, image_size=(True, 4))


def test_missing_key_names_key_file_and_existing_keys(one_file: Path) -> None:
    with pytest.raises(MissingKeyError, match=r"obs/agentview_image.*pick_demo\.hdf5.*eye_in_hand_rgb"):
        MultiViewChunkDataset(one_file, view_keys={"third": "agentview_image", "wrist": "eye_in_hand_rgb"})
    with pytest.raises(MissingKeyError, match="robot0_eef_pos"):
        MultiViewChunkDataset(one_file, proprio_keys=("robot0_eef_pos",))
    with pytest.raises(MissingKeyError, match="'acts'"):
        MultiViewChunkDataset(one_file, action_key="acts")
    assert MultiViewChunkDataset(one_file, proprio_keys=("robot0_eef_pos",), use_proprio=False).proprio_dim is None


def test_inconsistent_lengths_are_reported(tmp_path: Path) -> None:
    p = write_synthetic_libero_hdf5(tmp_path / "bad_demo.hdf5", num_demos=2, length=6, image_size=8)
    with h5py.File(p, "a") as f:
        a = f["data/demo_1/actions"][()]
        del f["data/demo_1/actions"]
        f["data/demo_1"].create_dataset("actions", data=a[:-1])
    with pytest.raises(DataFormatError, match=r"inconsistent lengths in demo 'demo_1'.*'actions': 5"):
        MultiViewChunkDataset(p)


# ------------------------------------------------------------------------------------------------ stats
@pytest.mark.parametrize("mode", ["bounds_q99", "bounds", "mean_std", "none"])
def test_stats_round_trip_numpy_and_torch(mode: str) -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 2.0, (500, 7)).astype(np.float32)
    x[:, 6] = np.sign(x[:, 6])
    st = ActionStats.compute(x, mode=mode, unnormalized_dims=(-1,))
    inside = x[(x >= st.q01.astype(np.float32)).all(1) & (x <= st.q99.astype(np.float32)).all(1)][:50]
    y = st.normalize(inside)
    assert isinstance(y, np.ndarray) and y.dtype == np.float32
    np.testing.assert_allclose(st.unnormalize(y), inside, atol=1e-4)
    np.testing.assert_array_equal(y[:, 6], inside[:, 6])
    t = torch.from_numpy(inside).double()
    yt = st.normalize(t)
    assert isinstance(yt, torch.Tensor) and yt.dtype == torch.float64
    torch.testing.assert_close(st.unnormalize(yt), t, atol=1e-6, rtol=0)
    torch.testing.assert_close(yt.float(), torch.from_numpy(y), atol=1e-5, rtol=0)
    if mode.startswith("bounds"):
        assert np.abs(st.normalize(x)).max() <= 1.0  # clipped
    with pytest.raises(ValueError, match="last dimension 7"):
        st.normalize(np.zeros((2, 6)))


def test_stats_constant_dimension_and_serialisation(tmp_path: Path) -> None:
    x = np.stack([np.linspace(-1, 1, 100), np.full(100, 0.3)], 1)
    st = ActionStats.compute(x, mode="bounds_q99")
    y = st.normalize(x)
    np.testing.assert_array_equal(y[:, 1], 0.0)
    np.testing.assert_allclose(st.unnormalize(y)[:, 1], 0.3)
    d = st.to_dict()
    json.dumps(d)  # plain lists and scalars: checkpoint- and JSON-friendly
    assert isinstance(d["q99"], list) and d["mode"] == "bounds_q99" and d["count"] == 100
    assert ActionStats.from_dict(d) == st
    path = st.save(tmp_path / "stats" / "action_stats.json")
    assert ActionStats.load(path) == st
    ckpt = tmp_path / "c.pt"
    torch.save({"action_stats": d}, ckpt)
    assert ActionStats.from_dict(torch.load(ckpt, weights_only=True)["action_stats"]) == st
    with pytest.raises(ValueError, match="missing key"):
        ActionStats.from_dict({"mean": [0.0]})
    with pytest.raises(FileNotFoundError, match="no statistics file"):
        ActionStats.load(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="mode"):
        ActionStats.compute(x, mode="zscore")
    ds_stats_as_path = st.with_mode("mean_std")
    assert ds_stats_as_path.mode == "mean_std" and np.array_equal(ds_stats_as_path.mean, st.mean)


def test_given_stats_override_computed_ones(one_file: Path, tmp_path: Path) -> None:
    base = MultiViewChunkDataset(one_file)
    custom = base.action_stats.with_mode("mean_std", unnormalized_dims=())
    path = custom.save(tmp_path / "a.json")
    ds = MultiViewChunkDataset(one_file, action_stats=path)
    assert ds.action_stats == custom
    with pytest.raises(ValueError, match="action_stats: dimension 3"):
        MultiViewChunkDataset(one_file, action_stats=ActionStats.compute(np.zeros((4, 3))))


def test_max_episodes_per_file_reads_the_first_demos_only(tmp_path: Path) -> None:
    big = write_synthetic_libero_hdf5(tmp_path / "big" / "pick_demo.hdf5", num_demos=3, length=10, image_size=16)
    small = tmp_path / "small" / "pick_demo.hdf5"
    small.parent.mkdir()
    with h5py.File(big, "r") as src, h5py.File(small, "w") as dst:  # the same file with its first two demos only
        data = dst.create_group("data")
        for k, v in src["data"].attrs.items():
            data.attrs[k] = v
        for demo in ("demo_0", "demo_1"):
            src.copy(src[f"data/{demo}"], data, name=demo)
    capped = MultiViewChunkDataset(big, max_episodes_per_file=2)
    assert [e.key for e in capped.episodes] == ["demo_0", "demo_1"]
    assert MultiViewChunkDataset(big).num_episodes == 3
    # the demos left out are not read at all: statistics are those of the two demos
    assert capped.action_stats.to_dict() == MultiViewChunkDataset(small).action_stats.to_dict()
    assert MultiViewChunkDataset(big, max_episodes_per_file=5).num_episodes == 3
    with pytest.raises(ValueError, match="max_episodes"):
        MultiViewChunkDataset(big, max_episodes_per_file=0)
    with pytest.raises(ValueError, match="max_episodes_per_file: applies to HDF5 files"):
        MultiViewChunkDataset(capped.sources[0], max_episodes_per_file=1)
