"""Lightning callbacks: training interventions (Fast-AT, View Swap) and view-collapse diagnostics."""

from lightning_vrob.callbacks.closed_loop_eval import ClosedLoopEvalCallback
from lightning_vrob.callbacks.collapse_alarm import CollapseAlarm, reference_bands
from lightning_vrob.callbacks.fast_at import FastATCallback
from lightning_vrob.callbacks.view_reliance import ViewRelianceProbe, probe_history
from lightning_vrob.callbacks.view_swap import ViewSwapCallback, at_plus_swap

__all__ = [
    "ClosedLoopEvalCallback",
    "CollapseAlarm",
    "FastATCallback",
    "ViewRelianceProbe",
    "ViewSwapCallback",
    "at_plus_swap",
    "probe_history",
    "reference_bands",
]
