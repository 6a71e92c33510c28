"""Typed, grouped recipe configuration: one dataclass per group, every field documented, paper defaults.

A recipe script is a typed ``main(...)`` whose CLI (jsonargparse) exposes each field as ``--group.field``
and reads YAML presets with ``--config``. Defaults are the paper's values (Tables 6-7 and App. B-C of
``view_collapse_paper.tex``); the CPU presets in ``recipes/configs`` override them.

Every public argument of the callbacks the recipe builds has a field here (``tests/test_recipes.py`` compares
the signatures), except the ones the recipe derives itself (schedule offsets and seeds, plans, paths).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from lightning_vrob.conditions import LIBERO_SUITES, SHIFT_AXES


@dataclass
class DataConfig:
    """Demonstrations.

    Attributes:
        source: ``generate`` (scripted-expert LIBERO demos, generated once and cached under ``cache_dir``),
            ``synthetic`` (small drawn scenes, no simulator needed), or a path to LIBERO HDF5 file(s)/directory
            or a LeRobot dataset directory (paper: the LIBERO datasets of the four suites).
        suites: LIBERO suites of the demonstrations (paper: one policy on all four); ``generate`` makes demos for
            each (the scripted expert covers libero_object and libero_spatial fully, libero_goal/libero_10 in
            part: unsupported tasks are reported and skipped).
        tasks: task ids for ``generate`` in every suite (None: all 10).
        episodes_per_task: demonstrations per task for ``generate``/``synthetic``; with ``generate`` exactly this
            many are read, the first in init-state order, even when the cache holds more from an earlier run.
        init_states: benchmark init states ``generate`` may start demos from, in order (None: 0, 1, 2, ...).
            The closed-loop evaluation's init states are always excluded, so evaluation stays held out.
        action_noise: ``generate`` with DART-style noise injection: executed action = expert action + Gaussian
            noise of this std on the arm dimensions; the stored label is the clean expert action (0: off).
        frame_size: stored frame size for ``generate``/``synthetic`` (paper: 224 raw frames).
        cache_dir: where generated demos are cached (reused between runs; null: ``demos`` under the cache root,
            ``$VROB_CACHE`` if set, else ``~/.cache/lightning_vrob``).
        mesh_detail: render detail of ``generate``'s frames: ``full`` (meshes as authored) or a face budget per
            visual mesh (e.g. 1000: frames ~4x cheaper on a CPU, trajectories identical; ``SimEnv``). Recorded in
            the demos and part of their cache folder; the evaluation follows it (``rollout.mesh_detail``).
        batch_size: per-device batch size (paper: 32).
        num_workers: DataLoader workers.
        val_fraction: fraction of episodes held out for validation (split by episode).
        normalization: action normalisation: ``bounds_q99`` (OpenVLA), ``mean_std`` or ``none``.
        cache_in_memory: decode all frames once into memory (small datasets, fast CPU training).
        generate_workers: simulator processes used by ``generate`` (one task each at a time).
        random_shift: per-view random-shift augmentation of training batches (pad by this many pixels, random
            crop back; 0: off, the paper's setting). Never applied to validation, probe or rollouts.
        seed: seed of the train/val split, the shuffling and the augmentation (null: ``train.seed``); fix it to
            compare training seeds on identical data.
        view_keys: dataset keys of the two cameras, ``{third: ..., wrist: ...}`` (null: detected; LeRobot's
            published LIBERO layouts and LIBERO HDF5 need none).
        action_key: dataset key of the actions (null: detected).
        proprio_keys: dataset keys concatenated into the proprio vector (null: detected).
    """

    source: str = "generate"
    suites: list[str] = field(default_factory=lambda: list(LIBERO_SUITES))
    tasks: list[int] | None = None
    episodes_per_task: int = 50
    init_states: list[int] | None = None
    action_noise: float = 0.0
    frame_size: int = 224
    cache_dir: str | None = None
    mesh_detail: int | str = "full"
    batch_size: int = 32
    num_workers: int = 4
    val_fraction: float = 0.05
    normalization: str = "bounds_q99"
    cache_in_memory: bool = False
    generate_workers: int = 2
    random_shift: int = 0
    seed: int | None = None
    view_keys: dict[str, str] | None = None
    action_key: str | None = None
    proprio_keys: list[str] | None = None


@dataclass
class ModelConfig:
    """Policy (:class:`~lightning_vrob.module.MultiViewVLAModule`).

    Attributes:
        backbone: ``tiny-qwen3.5`` (random tiny Qwen3.5 + the real tokenizer, offline), ``cnn``,
            ``mobilenet`` (ImageNet MobileNetV2 pair), or a local path / hub id of a Qwen3.5, Qwen3-VL or
            PaliGemma checkpoint (paper: Qwen/Qwen3.5-0.8B). The dry run says where it comes from (``built-in``,
            ``local path``, ``hf cache`` or ``download``); a hub id that is neither cached nor downloadable
            (``HF_HUB_OFFLINE=1``, or the hub unreachable) is refused before anything is built.
        head: ``oft`` (L1 regression of the chunk, paper's primary) or ``flow`` (PI-style flow matching).
        chunk_len: action chunk length (paper: 8).
        action_dim: action dimension (LIBERO: 7).
        proprio_dim: proprio fed to the head (LIBERO: 8 = eef pos + axis-angle + gripper); 0 disables.
        image_size: internal square size raw frames are resized to (paper: 224 -> 256).
        lora: LoRA-adapt a transformers backbone (its base weights frozen); false trains all weights.
        lora_r: LoRA rank (paper: 32).
        lora_alpha: LoRA alpha (paper: 64).
        lora_dropout: LoRA dropout (paper: 0.05).
        lora_targets: module names to wrap (null: the paper's 11, anchored to skip the patch-embed Conv3d).
        lora_linear_attn: also wrap Qwen3.5's Gated-DeltaNet projections (not in the paper's list).
        lr_backbone: LoRA / backbone learning rate (paper: 1e-4).
        lr_head: action-head learning rate (paper: 2e-5).
        weight_decay: AdamW weight decay.
        warmup_steps: linear warm-up steps before the cosine decay (paper: 300).
        hidden_size: token width of the ``cnn``/``mobilenet`` backbones (VLMs use their own).
        head_mlp_dim: width of the head's MLP.
        lean_checkpoint: checkpoints hold only what training changes (LoRA, head, trainable parts, statistics,
            optimiser) and a fingerprint of the frozen base, which is rebuilt from this config on load
            (Qwen3.5-0.8B: 233 MB instead of 1.94 GB); false keeps full checkpoints.
    """

    backbone: str = "Qwen/Qwen3.5-0.8B"
    head: Literal["oft", "flow"] = "oft"
    chunk_len: int = 8
    action_dim: int = 7
    proprio_dim: int = 8
    image_size: int = 256
    lora: bool = True
    lora_r: int = 32
    lora_alpha: int = 64
    lora_dropout: float = 0.05
    lora_targets: list[str] | None = None
    lora_linear_attn: bool = False
    lr_backbone: float = 1e-4
    lr_head: float = 2e-5
    weight_decay: float = 0.0
    warmup_steps: int = 300
    hidden_size: int = 128
    head_mlp_dim: int = 512
    lean_checkpoint: bool = True


@dataclass
class TrainConfig:
    """Trainer.

    Attributes:
        max_steps: optimiser updates (paper: 30k from the VLM, or 3,750 SFT + 10k continuation).
        effective_batch_size: per-device batch x accumulation x devices (paper: 128); the gradient
            accumulation is derived from it. None: no accumulation.
        precision: Lightning precision (paper: bf16-mixed; use 32-true on CPU).
        devices, strategy, accelerator, num_nodes: passed to ``lightning.Trainer`` (``--train.strategy ddp``).
        seed: global seed.
        output_dir: where the run folders are: logs and checkpoints go to ``output_dir/run_name``.
        run_name: the run folder's name (one folder name). ``{recipe}`` in it stands for the recipe of
            ``model.head``: ``qwen_oft`` (``oft``) or ``qwen_pi`` (``flow``), so the two recipes' runs of a preset
            never share a folder (``sft.yaml``: ``runs/qwen_oft_sft`` and ``runs/qwen_pi_sft``).
        loggers: any of ``csv``, ``tensorboard``, ``wandb`` (W&B offline unless WANDB_MODE says otherwise).
        val_every_n_steps: validation (val loss, probe, rollouts) every N optimiser steps.
        checkpoint_every_n_steps: save ``last.ckpt`` (and keep every checkpoint) every N steps.
        init_from: checkpoint whose weights initialise the policy (SFT -> X continuations); the optimiser,
            schedule and step counter start fresh. ``{output_dir}`` and ``{recipe}`` are replaced as in
            ``run_name`` (the continuation presets: ``{output_dir}/{recipe}_sft_init/checkpoints/last.ckpt``, the
            same recipe's SFT run).
        ckpt_path: resume a run (``last`` = the run's ``last.ckpt``), as ``Trainer.fit(ckpt_path=...)``; read with
            ``torch.load(weights_only=True)``.
        overwrite: start a fresh run in a run folder that already holds checkpoints, deleting the folder first.
            Without it such a run is refused (resume it with ``ckpt_path: last``, or choose another ``run_name``),
            so a run never mixes its checkpoints, config and logs with another run's.
        log_every_n_steps: logging interval.
        limit_val_batches: cap validation batches (float fraction or int count).
    """

    max_steps: int = 30_000
    effective_batch_size: int | None = 128
    precision: str = "bf16-mixed"
    devices: int | str = "auto"
    strategy: str = "auto"
    accelerator: str = "auto"
    num_nodes: int = 1
    seed: int = 42
    output_dir: str = "runs"
    run_name: str = "{recipe}"
    loggers: list[str] = field(default_factory=lambda: ["csv"])
    val_every_n_steps: int = 1000
    checkpoint_every_n_steps: int = 1000
    init_from: str | None = None
    ckpt_path: str | None = None
    overwrite: bool = False
    log_every_n_steps: int = 10
    limit_val_batches: float | int = 1.0


@dataclass
class FastATConfig:
    """Fast-AT (FGSM with random start, :class:`~lightning_vrob.callbacks.FastATCallback`).

    Attributes:
        enabled: adversarial training on/off (off = SFT).
        eps: budget per view in [0,1] pixel units (paper: 1/255; per-view AT and ablations 2/255; l2: 1 or 2).
        alpha: step size (null: eps, as the paper).
        norm: threat model, ``linf`` or ``l2``.
        views: views attacked: ``both`` (joint, independent per-view budgets), ``third`` or ``wrist``.
        prob: fraction of optimiser steps that are adversarial (AT+Swap: 0.75).
        ramp_steps: eps ramps linearly from 0 over this many optimiser steps (paper: 500).
        steps: attack steps (1 = Fast-AT; k > 1 = PGD-k).
        model_mode: module mode during the attack's forward/backward (``train``: dropout as in the step).
        log_clean_loss: also log the clean loss of adversarial steps (one extra forward).
        guard_every_n_steps: every N steps compare FGSM's loss gain with a PGD's (catastrophic-overfitting
            guard; null: off).
        guard_steps: PGD steps of the guard.
        guard_ratio: warn when FGSM's gain is below this fraction of PGD's.
        seed: seed of the attack's random starts.
        attack: registered attack that makes the perturbation (``pgd``: from a random start, FGSM-RS for 1 step;
            others: ``lightning_vrob.attacks.register_attack``, in a module imported before the run).
    """

    enabled: bool = False
    eps: float = 1 / 255
    alpha: float | None = None
    norm: Literal["linf", "l2"] = "linf"
    views: Literal["both", "third", "wrist"] = "both"
    prob: float = 1.0
    ramp_steps: int = 500
    steps: int = 1
    model_mode: Literal["train", "eval"] = "train"
    log_clean_loss: bool = False
    guard_every_n_steps: int | None = None
    guard_steps: int = 10
    guard_ratio: float = 0.5
    seed: int = 0
    attack: str = "pgd"


@dataclass
class ViewSwapConfig:
    """View Swap / matched View Dropout (see :class:`~lightning_vrob.callbacks.ViewSwapCallback`).

    Attributes:
        enabled: view intervention on/off.
        prob: fraction of optimiser steps with the intervention (paper: 0.25).
        mode: ``swap`` (the view from another sample), ``dropout`` (black-out; matched baseline) or ``noise``.
        views: which view may be replaced: ``both`` (one of the two, drawn per sample), ``third`` or ``wrist``.
        sample_prob: fraction of the samples of an intervention step that get it (paper: all).
        seed: seed of the per-sample draws.
        exclusive_with_at: make swap steps and AT steps mutually exclusive (the paper's AT+Swap: AT on
            ``at.prob`` = 75% of steps, swap on the other 25%).
    """

    enabled: bool = False
    prob: float = 0.25
    mode: Literal["swap", "dropout", "noise"] = "swap"
    views: Literal["both", "third", "wrist"] = "both"
    sample_prob: float = 1.0
    seed: int = 0
    exclusive_with_at: bool = True


@dataclass
class ProbeConfig:
    """Offline view-reliance probe run at every validation (paper Appendix C).

    Attributes:
        enabled: run the probe.
        at_start: also probe before the first training step (step 0, as App. C's table does).
        draws: probe-set draws (paper: 3).
        per_draw: frames per draw (paper: 128).
        eps: budget of the one-step per-view attack (paper: l_inf 2/255).
        alpha: attack step size (null: eps, as the paper).
        norm: attack norm (paper: ``linf``).
        batch_size: probe batch size.
        seed: seed of the probe-set draws and random starts (null: ``train.seed``).
        model_mode: module mode during the probe's attack (``train``, as the training step's attack).
        float32: compute the probe's losses in float32 outside the trainer's autocast (App. C's differences are
            ~1e-5; bf16 rounding can swamp them).
        progress_bar: show the probe's progress (null: on rank zero when the trainer shows a progress bar).
        alarm: add a CollapseAlarm on the probe's gradient share and black-out loss share.
        alarm_monitors: metrics the alarm watches (shares of the third view in [0, 1]).
        alarm_threshold: alarm when one view's share exceeds this (the band is [1 - t, t]).
        alarm_reference: a checkpoint of a run known to need both views (e.g. the SFT run that ``train.init_from``
            continues): each share's band is read off its probe history instead (``reference_bands``; the
            threshold is then unused). null: the fixed band.
        alarm_reference_ratio: how far a share may fall towards 0 (or 1), as a fraction of the reference's margin.
        alarm_patience: for this many consecutive validations.
        alarm_require: ``any`` monitor out of band, or ``all`` of them.
        alarm_action: ``warn``, ``stop`` training, or ``swap`` (raise the View Swap probability).
        alarm_swap_increment: how much ``swap`` raises the swap probability per alarm.
        alarm_max_swap_prob: the highest swap probability ``swap`` sets.
    """

    enabled: bool = True
    at_start: bool = True
    draws: int = 3
    per_draw: int = 128
    eps: float = 2 / 255
    alpha: float | None = None
    norm: Literal["linf", "l2"] = "linf"
    batch_size: int = 32
    seed: int | None = None
    model_mode: Literal["train", "eval"] = "train"
    float32: bool = True
    progress_bar: bool | None = None
    alarm: bool = False
    alarm_monitors: list[str] = field(
        default_factory=lambda: ["val/probe/grad_share_third", "val/probe/blackout_share_third"]
    )
    alarm_threshold: float = 0.8
    alarm_reference: str | None = None
    alarm_reference_ratio: float = 0.5
    alarm_patience: int = 3
    alarm_require: Literal["any", "all"] = "any"
    alarm_action: Literal["warn", "stop", "swap"] = "warn"
    alarm_swap_increment: float = 0.25
    alarm_max_swap_prob: float = 0.5


@dataclass
class RolloutConfig:
    """Closed-loop evaluation in LIBERO during validation (held-out episodes only).

    Attributes:
        enabled: run rollouts.
        every_n_validations: run rollouts on every N-th validation (they are expensive).
        suites: suites of the episode plan (paper: the four).
        tasks: task ids (None: all 10).
        init_states: benchmark init states evaluated per task. None: every one of the task's 50 that the training
            data did not start from (the paper evaluates 50 per task). Demos generated by the recipe never start
            from these.
        conditions: conditions evaluated at every rollout validation (``clean``, the 7 shift axes, view
            interventions ``blackout_<v>``, ``gray_<v>``, ``blur_<v>_<s>``).
        final_conditions: extra conditions evaluated once, at the last step (e.g. blur, shift axes), by a second
            evaluator named ``final`` (its metrics: ``val/rollout/final/<condition>/success``).
        official_variants: also evaluate LIBERO-Plus's official variants of ``suites`` x ``tasks`` at every rollout
            validation: ``N``, a seeded stratified subsample of at most N per axis and suite, the same at every
            checkpoint, or ``all`` (conditions ``liberoplus_<axis>``; needs the ``liberoplus`` extra); null: none.
        official_final: evaluate every runnable official variant of ``suites`` x ``tasks`` once, at the last step
            (by the ``final`` evaluator; one episode per variant, the benchmark's protocol).
        official_axes: the axes of both (light and background need LIBERO-Plus's unpacked ``assets.zip`` at
            ``LIBERO_PLUS_ASSETS``; without it they are counted as skipped). Non-layout variants start from init state
            0 of their task, a start of the recipe's generated demos: give ``train_overlap: warn`` to evaluate them
            (each evaluation then warns).
        severity: shift severity 1-5 of the shift axes (null: the runner's default, 3).
        num_workers: simulator subprocesses.
        frame_size: rendered frame size fed to the policy.
        action_horizon: actions executed per policy call (8 = the whole chunk, the paper's OFT; fewer =
            receding horizon).
        video_episodes: MP4 videos of the first K episodes per condition.
        max_episode_steps: step limit per episode (null: the suite's standard 220/280/300/520).
        sufficient_ratio: a view is sufficient when success without the other keeps this fraction of clean.
        log_per_suite: also log per-suite success rates.
        progress_bar: show a progress bar over episodes.
        plots: write the reliance map and curves.
        train_overlap: ``raise`` (default) or ``warn`` when an evaluated init state was a training episode.
        reset: env reset between episodes, ``hard`` (rebuild from XML, LIBERO's official protocol) or ``soft``
            (faster); null: the runner's default.
        mesh_detail: render detail of the evaluation's frames (``full`` or a face budget per visual mesh); null:
            the training data's (``data.mesh_detail`` for generated demos, ``full`` for a dataset made elsewhere).
        instruction_source: the LIBERO instruction convention handed to the policy (``auto``: the training data's;
            ``bddl`` or ``task_language``, see :mod:`lightning_vrob.sim.instructions`).
        instruction_check: ``raise`` (default) or ``warn`` when an evaluated task's instruction is not in the
            training data.
        render_detail_check: ``raise`` (default) or ``warn`` when the training frames were rendered at another
            mesh detail than the evaluation's.
    """

    enabled: bool = False
    every_n_validations: int = 1
    suites: list[str] = field(default_factory=lambda: list(LIBERO_SUITES))
    tasks: list[int] | None = None
    init_states: list[int] | None = None
    conditions: list[str] = field(
        default_factory=lambda: ["clean", "blackout_third", "blackout_wrist", "blur_third_6", "blur_wrist_6"]
    )
    final_conditions: list[str] = field(default_factory=list)
    official_variants: int | str | None = None
    official_final: bool = False
    official_axes: list[str] = field(default_factory=lambda: list(SHIFT_AXES))
    severity: int | None = None
    num_workers: int = 2
    frame_size: int = 224
    action_horizon: int = 8
    video_episodes: int = 1
    max_episode_steps: int | None = None
    sufficient_ratio: float = 0.5
    log_per_suite: bool = True
    progress_bar: bool = True
    plots: bool = True
    train_overlap: Literal["raise", "warn"] = "raise"
    reset: Literal["hard", "soft"] | None = None
    mesh_detail: int | str | None = None
    render_detail_check: Literal["raise", "warn"] = "raise"
    instruction_source: Literal["auto", "bddl", "task_language"] = "auto"
    instruction_check: Literal["raise", "warn"] = "raise"


@dataclass
class RecipeConfig:
    """The seven groups of one run, in the order :func:`~lightning_vrob.recipe.run` takes them.

    ``dataclasses.asdict`` of it is the run's ``config.json`` (``{group: {field: value}}``).

    Example:
        >>> RecipeConfig(train=TrainConfig(run_name="demo")).train.run_name
        'demo'
    """

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    at: FastATConfig = field(default_factory=FastATConfig)
    swap: ViewSwapConfig = field(default_factory=ViewSwapConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)


RECIPES: dict[str, str] = {"oft": "qwen_oft", "flow": "qwen_pi"}
"""The recipe of each ``model.head`` (``recipes/<recipe>.py``): what ``{recipe}`` in ``train.run_name`` stands for."""

NUM_BENCHMARK_INIT_STATES = 50
"""Init states per LIBERO task (``benchmark.get_task_init_states``)."""
