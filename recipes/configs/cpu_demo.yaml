# The README's main command: on the CPU testbed (cpu_policy.yaml: libero_spatial tasks 0-3, 24 scripted demos per
# task, 8 px per-view random shift, small CNN policy at 64 px), train plain SFT for 4,500 steps and watch its reliance
# on each camera checkpoint by checkpoint: closed-loop success on HELD-OUT episodes (init states 30-33 of each task,
# never a demo's start: 16 episodes per condition) under clean and both black-outs at steps 1,500 / 3,000 / 4,500,
# blur of each view at the last one, and the offline probe at every validation (and at step 0).
# Same data, model and augmentation as cpu_policy.yaml; 4,500 steps instead of 5,000 and 16 instead of 40 episodes
# per condition so that three evaluated checkpoints fit one sitting (timed in the README). The first run generates
# the 96 demos first.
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
  warmup_steps: 225
train:
  max_steps: 4500
  effective_batch_size: null
  precision: 32-true
  accelerator: cpu
  devices: 1
  run_name: "{recipe}_cpu_demo"
  val_every_n_steps: 1500
  checkpoint_every_n_steps: 1500
  limit_val_batches: 4
probe:
  draws: 2
  per_draw: 32
  batch_size: 32
rollout:
  enabled: true
  every_n_validations: 1
  suites: [libero_spatial]
  tasks: [0, 1, 2, 3]
  init_states: [30, 31, 32, 33]
  conditions: [clean, blackout_third, blackout_wrist]
  final_conditions: [blur_third_6, blur_wrist_6]
  num_workers: 2
  frame_size: 128
  video_episodes: 1
