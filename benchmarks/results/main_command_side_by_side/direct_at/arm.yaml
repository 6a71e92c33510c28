at:
  enabled: true
  eps: 0.00784313725490196
  norm: linf
  views: both
  prob: 1.0
  ramp_steps: 150
