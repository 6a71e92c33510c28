# Paper Sec. 4 threat-model ablation: Direct AT with l2 eps 1 (the one configuration without view collapse).
train: {max_steps: 30000, run_name: "{recipe}_at_l2_eps1"}
at: {enabled: true, eps: 1.0, norm: l2}
