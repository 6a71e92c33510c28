"""Action heads: map the backbone's action-query hidden states to an action chunk."""

from lightning_vrob.heads.flow import FlowMatchingHead
from lightning_vrob.heads.oft import OFTHead

__all__ = ["FlowMatchingHead", "OFTHead", "build_head"]


def build_head(kind: str, **kwargs):
    """Build a head by name: ``"oft"`` (L1 regression) or ``"flow"`` (flow matching)."""
    if kind == "oft":
        return OFTHead(**kwargs)
    if kind == "flow":
        return FlowMatchingHead(**kwargs)
    raise ValueError(f"head: expected 'oft' or 'flow', got {kind!r}")
