"""lightning_vrob: Lightning plugins for training and diagnosing multi-view VLA robot policies.

Public API: the batch contract, the policy module, and the callbacks. Heavy optional parts (simulator,
W&B) are imported lazily by the modules that need them.
"""

from lightning_vrob.batch import VIEW_NAMES, BatchContractError, validate_batch, validate_views

__version__ = "0.1.0"

__all__ = [
    "VIEW_NAMES",
    "BatchContractError",
    "MultiViewVLAModule",
    "validate_batch",
    "validate_views",
    "__version__",
]


def __getattr__(name: str):
    # Lazy so that `import lightning_vrob` stays cheap (no transformers import) for the batch contract.
    if name == "MultiViewVLAModule":
        from lightning_vrob.module import MultiViewVLAModule

        return MultiViewVLAModule
    raise AttributeError(f"module 'lightning_vrob' has no attribute {name!r}")
