import pytest
import torch
from tests.conftest import make_batch

from lightning_vrob.batch import (
    VIEW_NAMES,
    BatchContractError,
    batch_to_device,
    concat_batches,
    replace_views,
    slice_batch,
    validate_batch,
    validate_instruction,
    validate_views,
)


def test_valid_batch_returns_batch_size():
    assert validate_batch(make_batch(b=3), chunk_len=8, action_dim=7, proprio_dim=8) == 3


def test_missing_view_names_key():
    b = make_batch()
    del b["views"]["wrist"]
    with pytest.raises(BatchContractError, match=r"missing view\(s\) \['wrist'\]"):
        validate_batch(b)


def test_uint8_view_is_rejected_with_dtype():
    b = make_batch()
    b["views"]["third"] = (b["views"]["third"] * 255).to(torch.uint8)
    with pytest.raises(BatchContractError, match=r"views\['third'\].*dtype torch.uint8"):
        validate_batch(b)


def test_out_of_range_values():
    b = make_batch()
    b["views"]["wrist"] = b["views"]["wrist"] * 255
    with pytest.raises(BatchContractError, match=r"views\['wrist'\]: expected values in \[0,1\], got range"):
        validate_batch(b)


def test_wrong_view_shape():
    b = make_batch()
    b["views"]["third"] = torch.rand(4, 32, 32, 3)
    with pytest.raises(BatchContractError, match=r"expected shape \(B,3,H,W\), got \(4, 32, 32, 3\)"):
        validate_batch(b)


def test_view_batch_size_mismatch():
    b = make_batch()
    b["views"]["wrist"] = b["views"]["wrist"][:2]
    with pytest.raises(BatchContractError, match=r"expected batch size 4, got 2"):
        validate_batch(b)


def test_nan_in_actions():
    b = make_batch()
    b["actions"][0, 0, 0] = float("nan")
    with pytest.raises(BatchContractError, match=r"actions: contains 1 NaN/inf"):
        validate_batch(b)


def test_inf_in_actions():
    b = make_batch()
    b["actions"][1, 2, 3] = float("inf")
    with pytest.raises(BatchContractError, match=r"actions: contains 1 NaN/inf"):
        validate_batch(b)


def test_chunk_length_mismatch():
    with pytest.raises(BatchContractError, match=r"chunk length T=10, got shape \(4, 8, 7\)"):
        validate_batch(make_batch(), chunk_len=10)


def test_action_dim_mismatch():
    with pytest.raises(BatchContractError, match=r"action dim A=6"):
        validate_batch(make_batch(), action_dim=6)


def test_instruction_count():
    b = make_batch()
    b["instruction"] = b["instruction"][:3]
    with pytest.raises(BatchContractError, match=r"instruction: expected 4 strings \(one per sample\), got 3"):
        validate_batch(b)


def test_instruction_plain_string():
    b = make_batch()
    b["instruction"] = "pick up"
    with pytest.raises(BatchContractError, match=r"instruction: expected list\[str\]"):
        validate_batch(b)


def test_missing_actions_and_optional_for_inference():
    b = make_batch()
    del b["actions"]
    with pytest.raises(BatchContractError, match=r"missing key 'actions'"):
        validate_batch(b)
    assert validate_batch(b, require_actions=False) == 4


def test_proprio_required_and_shape():
    b = make_batch()
    del b["proprio"]
    with pytest.raises(BatchContractError, match=r"missing key 'proprio'.*dim 8"):
        validate_batch(b, proprio_dim=8)
    b = make_batch(p=5)
    with pytest.raises(BatchContractError, match=r"proprio: expected dim P=8"):
        validate_batch(b, proprio_dim=8)


def test_unexpected_view_key():
    b = make_batch()
    b["views"]["front"] = b["views"]["third"]
    with pytest.raises(BatchContractError, match=r"unexpected view\(s\) \['front'\]"):
        validate_batch(b)


def test_replace_views_is_shallow():
    b = make_batch()
    new = {"third": torch.zeros_like(b["views"]["third"]), "wrist": b["views"]["wrist"]}
    out = replace_views(b, new)
    assert out["actions"] is b["actions"] and out["views"]["third"].sum() == 0
    assert b["views"]["third"].sum() > 0


def test_view_names_have_one_definition():
    from lightning_vrob import conditions

    assert VIEW_NAMES is conditions.VIEW_NAMES == ("third", "wrist")


def test_validate_views_without_the_value_check():
    views = make_batch(b=2)["views"]
    views["third"] = views["third"] * 255  # out of range: only the value check sees it
    assert validate_views(views, check_values=False) == 2
    with pytest.raises(BatchContractError, match=r"views\['third'\]: expected values in \[0,1\]"):
        validate_views(views)
    views["wrist"] = views["wrist"][:1]
    with pytest.raises(BatchContractError, match=r"views\['wrist'\]: expected batch size 2, got 1"):
        validate_views(views, check_values=False)


def test_validate_instruction():
    validate_instruction(("a", "b"), 2)
    with pytest.raises(BatchContractError, match=r"instruction: expected 2 strings \(one per sample\), got 1"):
        validate_instruction(["a"], 2)
    with pytest.raises(BatchContractError, match="instruction: expected str entries, entry 1 is int"):
        validate_instruction(["a", 3], 2)


def test_slice_and_concat_batches_round_trip():
    b = make_batch(b=5)
    b["meta"] = "kept"
    parts = [slice_batch(b, 0, 2), slice_batch(b, 2, 5)]
    assert parts[1]["instruction"] == b["instruction"][2:] and parts[1]["views"]["wrist"].shape[0] == 3
    whole = concat_batches(parts)
    assert whole["instruction"] == b["instruction"] and whole["meta"] == "kept"
    for v in VIEW_NAMES:
        assert torch.equal(whole["views"][v], b["views"][v])
    assert torch.equal(whole["actions"], b["actions"]) and torch.equal(whole["proprio"], b["proprio"])


def test_batch_to_device_copies_and_scales_uint8_views():
    b = make_batch(b=2)
    b["views"]["third"] = (b["views"]["third"] * 255).to(torch.uint8)
    b["actions"] = b["actions"].half()
    out = batch_to_device(b, torch.device("cpu"), float32=True)
    assert out["views"]["third"].dtype == torch.float32 and float(out["views"]["third"].max()) <= 1.0
    assert out["views"]["wrist"] is not b["views"]["wrist"] and torch.equal(out["views"]["wrist"], b["views"]["wrist"])
    assert out["actions"].dtype == torch.float32 and out["instruction"] == b["instruction"]
    assert batch_to_device(b, torch.device("cpu"))["actions"].dtype == torch.float16
