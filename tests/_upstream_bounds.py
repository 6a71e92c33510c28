"""The bounds a variant built by the library must keep against LIBERO-Plus's own env code (one place for
tests/test_liberoplus_upstream.py and tests/test_liberoplus_assets.py).

Measured (benchmarks/liberoplus_agreement.py, MSAA on as upstream renders): camera pose, controller target and the
state after set_init_state equal; the frames of that state within 16/255 (mean <= 0.21/255: two MuJoCo versions'
rasterizers). During the wait steps the two MuJoCo versions' trajectories differ slightly (2.4e-5 in the state after
10 steps on libero_spatial/object/goal), most while the gripper moves (frames after step 1: up to 180/255 at edges,
mean <= 1.6/255; after step 10: up to 52, mean <= 0.22). The step-frame bound only has to catch a wrong variant (a
wrong view or noise level moves the mean by several /255).
"""

from __future__ import annotations

from typing import Any

INIT_MAX, INIT_MEAN, STEP_MEAN, STATE_STEP10 = 16, 0.25, 2.0, 1e-4


def assert_agrees_with_upstream(res: dict[str, Any], *, frame_max: bool = True) -> None:
    """``res`` (``compare_task``'s result) within the bounds; ``frame_max=False`` leaves the first frames' largest
    pixel difference to a test of its own (one that may be an expected failure)."""
    assert res["cam_pos"] == 0 and res["cam_quat"] < 1e-12, res
    assert res["initial_joint"] == 0 and res["state_init"] == 0, res
    for key in ("agentview_init", "wrist_init"):
        assert res[key]["mean"] <= INIT_MEAN, (key, res[key])
        if frame_max:
            assert res[key]["max"] <= INIT_MAX, (key, res[key])
    for key in ("agentview_step10", "wrist_step10"):
        assert res[key]["mean"] <= STEP_MEAN, (key, res[key])
    assert res["state_step10"] <= STATE_STEP10, res
