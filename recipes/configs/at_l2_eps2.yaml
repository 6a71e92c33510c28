# Paper Sec. 4 threat-model ablation: Direct AT with l2 eps 2 (per sample and view, [0,1] pixels).
train: {max_steps: 30000, run_name: "{recipe}_at_l2_eps2"}
at: {enabled: true, eps: 2.0, norm: l2}
