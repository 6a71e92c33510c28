# The README's main command trains this preset twice side by side (recipes/comparisons/cpu_demo.yaml: plain SFT and
# Direct AT, Fast-AT l_inf 2/255), each on one core; alone (python recipes/qwen_oft.py --config <this file>) it is
# the SFT arm. The CPU testbed of cpu_policy.yaml (libero_spatial tasks 0-3, 24 scripted demos per task, 8 px
# per-view random shift, small CNN policy at 64 px), shortened so that two trainings and their evaluations fit one
# sitting on 2 cores: 3,000 steps, closed-loop success on HELD-OUT episodes (init states 30-31 of each task, never a
# demo's start: 8 episodes per condition) under clean and both black-outs at steps 1,000 / 2,000 / 3,000, and the
# offline probe at every validation (and at step 0). The sizes were fixed by cost before any run of them (timed in
# the README). The first run generates the 96 demos first.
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
  warmup_steps: 150
train:
  max_steps: 3000
  effective_batch_size: null
  precision: 32-true
  accelerator: cpu
  devices: 1
  run_name: "{recipe}_cpu_demo"
  val_every_n_steps: 1000
  checkpoint_every_n_steps: 1000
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
  init_states: [30, 31]
  conditions: [clean, blackout_third, blackout_wrist]
  num_workers: 2
  frame_size: 128
  video_episodes: 1
