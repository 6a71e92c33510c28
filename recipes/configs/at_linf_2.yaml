# Paper Sec. 4 threat-model ablation: Direct AT with l_inf eps 2/255 (schedule as direct_at.yaml).
train: {max_steps: 30000, run_name: "{recipe}_at_linf_2"}
at: {enabled: true, eps: 0.00784313725490196, norm: linf}
