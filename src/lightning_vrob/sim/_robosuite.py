"""The :class:`~lightning_vrob.sim.envs.SimEnv` adapter over plain robosuite tasks (``SimEnv.from_robosuite``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from lightning_vrob.sim.envs import NUM_WAIT_STEPS, SimEnv  # imported by SimEnv.from_robosuite, after envs
from lightning_vrob.sim.tasks import TaskInfo, require_libero

_ROBOSUITE_INSTRUCTIONS = {
    "Lift": "lift the red cube",
    "Stack": "stack the red cube on the green cube",
    "PickPlaceCan": "put the can in its bin",
    "PickPlaceMilk": "put the milk carton in its bin",
    "PickPlaceBread": "put the bread in its bin",
    "PickPlaceCereal": "put the cereal box in its bin",
    "NutAssemblySquare": "fit the square nut on its peg",
    "NutAssemblyRound": "fit the round nut on its peg",
    "Door": "open the door",
}


def adapter(
    cls: type[SimEnv],
    env_name: str,
    *,
    instruction: str | None = None,
    max_steps: int = 400,
    image_size: int = 128,
    robots: str | Sequence[str] = "Panda",
    cameras: Mapping[str, str] | None = None,
    fast_render: bool = True,
    wait_steps: int = NUM_WAIT_STEPS,
    hard_reset: bool = False,
    mesh_detail: int | str | None = None,
    **make_kwargs: Any,
) -> SimEnv:
    """Adapter over any robosuite task built with ``robosuite.make`` (OSC_POSE control, 20 Hz).

    ``reset(init_state=k)`` seeds robosuite's own randomised placement with ``k``.

    Args:
        cls: :class:`SimEnv` or a subclass, the adapter built.
        env_name: robosuite env name, e.g. ``"Lift"``, ``"Stack"``, ``"PickPlaceCan"``.
        instruction: language instruction (default: a short one for known tasks, else the env name).
        max_steps: policy steps allowed per episode.
        image_size: rendered frame size.
        robots: robot name(s).
        cameras: view -> camera name (default agentview / robot0_eye_in_hand).
        fast_render: MSAA and reflections off.
        wait_steps: no-op steps after reset.
        hard_reset: rebuild the env at every reset (see :class:`SimEnv`).
        mesh_detail: ``"full"`` or a face budget per visual mesh (see :class:`SimEnv`).
        **make_kwargs: passed to ``robosuite.make``.
    """
    require_libero()
    import robosuite

    if not isinstance(env_name, str) or env_name not in robosuite.ALL_ENVIRONMENTS:
        raise ValueError(f"env_name: unknown robosuite env {env_name!r}; known: {sorted(robosuite.ALL_ENVIRONMENTS)}")
    text = instruction or _ROBOSUITE_INSTRUCTIONS.get(env_name, env_name)
    info = TaskInfo("robosuite", 0, env_name, text, "", 0, int(max_steps))

    def build() -> Any:
        kwargs = dict(
            robots=robots,
            controller_configs=robosuite.load_controller_config(default_controller="OSC_POSE"),
            has_renderer=False,
            has_offscreen_renderer=False,  # attached by SimEnv with MSAA already set
            use_camera_obs=False,
            ignore_done=True,
            hard_reset=False,
            control_freq=20,
            horizon=100_000,
        )
        kwargs.update(make_kwargs)
        env = robosuite.make(env_name, **kwargs)
        env._vrob_deferred_renderer = True
        return env

    return cls(
        build,
        info,
        image_size=image_size,
        cameras=cameras,
        fast_render=fast_render,
        wait_steps=wait_steps,
        hard_reset=hard_reset,
        mesh_detail=mesh_detail,
    )
