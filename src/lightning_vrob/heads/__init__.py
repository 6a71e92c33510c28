"""Action heads: map the backbone's action-query hidden states to an action chunk.

``"oft"`` (L1 regression, :class:`OFTHead`) and ``"flow"`` (flow matching, :class:`FlowMatchingHead`) are built in;
a new head is one module with a ``@register_head("<name>")`` class and one import line below.
"""

from lightning_vrob.heads.flow import FlowMatchingHead
from lightning_vrob.heads.oft import OFTHead
from lightning_vrob.heads.registry import HeadFactory, build_head, get_head, register_head, registered_heads

__all__ = [
    "FlowMatchingHead",
    "HeadFactory",
    "OFTHead",
    "build_head",
    "get_head",
    "register_head",
    "registered_heads",
]
