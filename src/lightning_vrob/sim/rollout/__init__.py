"""Closed-loop rollouts: many episodes in subprocess env workers, one batched policy call per chunk.

:func:`run_episodes` (a thin wrapper over :class:`RolloutScheduler` with :class:`RolloutOptions`) runs a list of
:class:`EpisodeSpec` with ``num_workers`` processes, each holding one :class:`ChunkedEpisodeEnv` (a
``gymnasium.Env`` over :class:`~lightning_vrob.sim.envs.SimEnv`):

- the policy is called in the main process, batched over every worker that waits for actions, with the batch
  contract's observation (``views`` float (B,3,H,W) in [0,1] keys ``third``/``wrist``, ``instruction``,
  ``proprio`` (B,8)); view interventions (``blackout_*``, ``gray_*``, ``swap_*``, ``blur_*``) are applied to the
  policy's views here (``swap_*`` takes another task's demo frame from ``substitution_bank``, a
  :class:`SubstitutionBank`);
- a worker executes ``action_horizon`` (8) actions of the returned chunk open-loop and renders only at the end of
  the chunk, where the policy looks next (plus every step of the episodes chosen for video);
- workers are paced independently: a worker building an env for a new task (3-6 s) does not hold the others;
  episodes of one task go to the worker that already has its env;
- observations travel through gymnasium shared memory (no pickling of frames); commands and replies are small
  typed messages (``_worker.Begin``/``Act``/``Close`` and ``Observed``/``Finished``/``Failed``);
- each finished episode is appended to ``results_path`` as one JSON line (flush + fsync) and never rewritten; a
  rerun skips the episodes already there (a torn last line from a killed run is ignored);
- nothing fails more episodes than it touches: a policy error (exception, wrong shape) fails the episodes of
  that policy call and a NaN/inf row its own episode, each recorded with the reason, while the other episodes go
  on; a worker that dies (segfault, ``os.kill``, out of memory) gets its episode started again once
  (``retry_crashes``) before it is recorded as failed; a worker that raises, or stays silent for
  ``worker_timeout_s``, fails its episode and is restarted. An episode recorded with an ``error`` is *not
  completed*: success rates (:func:`summarize`, :mod:`lightning_vrob.metrics`) count completed episodes only;
- held-out evaluation: with ``train_init_states`` (e.g. ``MultiViewDataModule.train_init_states``) an episode
  that starts from a training init state raises (or warns with ``on_train_overlap="warn"``);
- results depend only on the spec and the policy: the env side is seeded per episode and a reused env starts
  every episode exactly like a fresh one, so a deterministic policy gives the same results for any
  ``num_workers`` (randomness inside the policy is the policy's business);
- workers start from a ``forkserver`` that has imported the simulator stack once (a restart takes ~0.1 s plus
  the env build). Both ``forkserver`` and ``spawn`` import the main module again in every worker, so a script
  that calls :func:`run_episodes` (or trains with ``ClosedLoopEvalCallback``) needs the usual
  ``if __name__ == "__main__":`` guard; without it every worker dies before its first reset and the run stops at
  once with a message saying so (Python's own error is on stderr). Workers do not see what the parent did at run time (a suite added with
  ``sim.envs.register_suite``): pass a picklable ``worker_init`` that does it.

What gymnasium provides and what is written here: the per-worker env is a plain ``gymnasium.Env``
(spaces, ``reset(seed, options)``, ``step``), so it also runs under ``gymnasium.vector.SyncVectorEnv`` /
``AsyncVectorEnv``; the observation buffers are ``gymnasium.vector.utils`` shared memory. ``AsyncVectorEnv``
itself is not used because it steps all envs in lock-step (one slow reset stalls every worker), gives every
sub-env the same reset options, builds a throw-away env in the parent process, and shuts a worker down on its
first error with no way to restart it; the scheduler, the restart logic, the per-episode specs and the JSONL log
are written here.

Example::

    from lightning_vrob.sim.rollout import EpisodeSpec, run_episodes

    specs = [EpisodeSpec("libero_object", t, k) for t in range(10) for k in range(40, 45)]
    results = run_episodes(policy, specs, num_workers=2, results_path="eval/results.jsonl")
    print(summarize(results)["clean"])  # success over completed episodes, Wilson interval, counts
"""

from __future__ import annotations

import importlib.util

from lightning_vrob.sim.rollout.env import DEFAULT_ACTION_HORIZON, RESET_MODES, ChunkedEpisodeEnv
from lightning_vrob.sim.rollout.records import (
    EpisodeKey,
    EpisodeResult,
    EpisodeSpec,
    JsonlLog,
    RolloutContext,
    check_render_detail,
    check_train_overlap,
    episode_key,
    load_results,
)
from lightning_vrob.sim.rollout.runner import (
    RolloutOptions,
    RolloutScheduler,
    RolloutStats,
    run_episodes,
    success_rate,
    summarize,
)
from lightning_vrob.sim.rollout.substitution import BankEpisode, SubstitutionBank

SIM_MODULES: tuple[str, ...] = ("gymnasium", "mujoco", "robosuite", "libero")
"""Top-level modules of the ``sim`` extra the default runner needs."""


def check_sim_stack(purpose: str = "closed-loop rollouts") -> None:
    """Raise if the simulator stack (the ``sim`` extra) is not installed; imports nothing (``find_spec`` only).

    Raises:
        ModuleNotFoundError: naming the missing modules and the pip extra that installs them.
    """
    missing = [m for m in SIM_MODULES if importlib.util.find_spec(m) is None]
    if missing:
        raise ModuleNotFoundError(
            f"{purpose} need the simulator stack; not installed: {missing}. Install the sim extra: "
            "pip install 'lightning_vrob[sim]' (from a clone: pip install -e \".[sim]\")",
            name=missing[0],
        )


__all__ = [
    "DEFAULT_ACTION_HORIZON",
    "RESET_MODES",
    "SIM_MODULES",
    "BankEpisode",
    "ChunkedEpisodeEnv",
    "EpisodeKey",
    "EpisodeResult",
    "EpisodeSpec",
    "JsonlLog",
    "RolloutContext",
    "RolloutOptions",
    "RolloutScheduler",
    "RolloutStats",
    "SubstitutionBank",
    "check_sim_stack",
    "check_render_detail",
    "check_train_overlap",
    "episode_key",
    "load_results",
    "run_episodes",
    "success_rate",
    "summarize",
]
