# Paper Table 7, Sec. 4: Direct AT from the pretrained VLM: Fast-AT l_inf 1/255 on 100% of steps, 30k updates.
train: {max_steps: 30000, run_name: "{recipe}_direct_at"}
at: {enabled: true, eps: 0.00392156862745098, norm: linf, views: both, prob: 1.0, ramp_steps: 500}
