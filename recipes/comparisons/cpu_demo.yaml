# The README's main command (python recipes/side_by_side.py --config recipes/comparisons/cpu_demo.yaml): the CPU
# testbed's plain SFT and Direct AT (Fast-AT l_inf 2/255 on both views, every step, from scratch: the closed-loop
# study's Direct AT, its eps ramp scaled to the 3,000 steps) trained side by side on the same 96 demos and seed,
# each evaluated at steps 1,000 / 2,000 / 3,000 on the same 24 held-out episodes, one report over both
# (runs/cpu_demo/report: curves.png, reliance maps, tables with intervals and paired tests against SFT).
preset: recipes/configs/cpu_demo.yaml
out: runs/cpu_demo
arms:
  sft: null
  direct_at:
    at: {enabled: true, eps: 0.00784313725490196, norm: linf, views: both, prob: 1.0, ramp_steps: 150}
