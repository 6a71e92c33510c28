# The CPU testbed (issue 11): a policy that succeeds on held-out LIBERO episodes in minutes on 2 cores and, trained
# with plain SFT, needs both cameras. libero_spatial tasks 0-3 (the black bowl among look-alike bowls: the third
# view tells which bowl and where the plate is, the wrist view guides the grasp), 24 scripted-expert demos per
# task, small CNN policy from scratch at 64 px, OFT chunk 8 with proprio, per-view random shift of 8 px at the
# 128 px frame (4 px at the policy's 64 px; DrQ / robomimic-style, training batches only), AdamW 1e-3, 5000 steps.
# (The first version, 12 demos per task and no shift, reached 34/40 held-out clean success: see the README.)
# Held out: demos start from init states 0, 1, 2, ... (skipping 30-39); evaluation runs init states 30-39 of
# each task (40 episodes per condition). Not the paper's model or numbers: its mechanisms at CPU scale.
data:
  source: generate
  suites: [libero_spatial]
  tasks: [0, 1, 2, 3]
  episodes_per_task: 24
  frame_size: 128
  mesh_detail: 1000  # visual meshes at ~1000 faces each: frames 2.8-5.4x cheaper, same physics; rollouts follow
  batch_size: 32
  num_workers: 0
  val_fraction: 0.05
  cache_in_memory: true
  random_shift: 8
model:
  backbone: cnn
  hidden_size: 64
  head_mlp_dim: 128
  proprio_dim: 8
  image_size: 64
  lr_backbone: 1.0e-3
  lr_head: 1.0e-3
  warmup_steps: 250
train:
  max_steps: 5000
  effective_batch_size: null
  precision: 32-true
  accelerator: cpu
  devices: 1
  run_name: cpu_policy
  val_every_n_steps: 1000
  checkpoint_every_n_steps: 1000
  limit_val_batches: 4
probe:
  draws: 2
  per_draw: 32
  batch_size: 32
rollout:
  enabled: true
  every_n_validations: 5
  suites: [libero_spatial]
  tasks: [0, 1, 2, 3]
  init_states: [30, 31, 32, 33, 34, 35, 36, 37, 38, 39]
  conditions: [clean, blackout_third, blackout_wrist]
  num_workers: 2
  frame_size: 128
  video_episodes: 1
