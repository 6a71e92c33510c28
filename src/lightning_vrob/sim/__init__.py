"""Simulation: LIBERO/robosuite env adapters, the scripted expert and the batched rollout runner.

Importing this package is cheap (numpy only); LIBERO, robosuite and MuJoCo are imported when the first env is
built, and ``MUJOCO_GL`` is set to a headless backend (``egl``, else ``osmesa``) if the user did not set it.

- :func:`make_env` / :class:`SimEnv`: one task, fixed init states, 10 wait steps, per-suite step limits,
  ``third``/``wrist`` frames rendered on demand and upright; ``hard_reset=True`` rebuilds the env every episode
  like LIBERO's default (the fast soft reset gives bit-identical episodes: ``benchmarks/reset_check.py``).
- :class:`WaypointExpert` / :func:`run_expert`: privileged-state pick-and-place demonstrations.
- :func:`run_episodes` / :class:`EpisodeSpec` / :class:`EpisodeResult`: closed-loop evaluation in subprocess
  workers with batched policy calls, JSONL results, resume, crash recovery and videos.
- ``lightning_vrob.sim.shifts``: the seven env-shift axes, one module each, registered per axis (``make_shift``);
  their names (``SHIFT_AXES``) and the suites (``LIBERO_SUITES``: the paper's four, ``ALL_LIBERO_SUITES``: with
  ``libero_90``) are owned by :mod:`lightning_vrob.conditions` (the suite names are re-exported here).
- ``lightning_vrob.sim.tasks`` (task table), ``sim.liberoplus`` (LIBERO-Plus task lister and asset auditor),
  ``sim.bddl`` (the BDDL ``:language`` reader, stdlib only), ``sim._mujoco`` (rotation / model helpers and the
  one model-edit undo snapshot).
"""

from lightning_vrob.conditions import ALL_LIBERO_SUITES, LIBERO_SUITES
from lightning_vrob.sim.envs import (
    DEFAULT_CAMERAS,
    NUM_WAIT_STEPS,
    SUITE_MAX_STEPS,
    WAIT_ACTION,
    SimEnv,
    TaskInfo,
    libero_init_states,
    make_env,
    num_tasks,
    register_suite,
    task_info,
)
from lightning_vrob.sim.expert import (
    ExpertEpisode,
    ExpertReplayPolicy,
    UnsupportedTaskError,
    WaypointExpert,
    record_expert_actions,
    run_expert,
)
from lightning_vrob.sim.rollout import (
    ChunkedEpisodeEnv,
    EpisodeResult,
    EpisodeSpec,
    RolloutContext,
    RolloutStats,
    load_results,
    run_episodes,
    success_rate,
    summarize,
)

__all__ = [
    "ALL_LIBERO_SUITES",
    "DEFAULT_CAMERAS",
    "LIBERO_SUITES",
    "NUM_WAIT_STEPS",
    "SUITE_MAX_STEPS",
    "WAIT_ACTION",
    "ChunkedEpisodeEnv",
    "EpisodeResult",
    "EpisodeSpec",
    "ExpertEpisode",
    "ExpertReplayPolicy",
    "RolloutContext",
    "RolloutStats",
    "SimEnv",
    "TaskInfo",
    "UnsupportedTaskError",
    "WaypointExpert",
    "libero_init_states",
    "load_results",
    "make_env",
    "num_tasks",
    "record_expert_actions",
    "register_suite",
    "run_episodes",
    "run_expert",
    "success_rate",
    "summarize",
    "task_info",
]
