import pytest
import torch
from tests.conftest import make_batch

from lightning_vrob.batch import BatchContractError, replace_views, validate_batch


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
