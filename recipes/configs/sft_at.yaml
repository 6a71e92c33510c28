# Paper Table 7, Sec. 5: SFT (3,750) -> +10k Fast-AT (l_inf 1/255, 100% of steps).
train: {max_steps: 10000, run_name: "{recipe}_sft_at", init_from: "{output_dir}/{recipe}_sft_init/checkpoints/last.ckpt"}
at: {enabled: true, eps: 0.00392156862745098, prob: 1.0}
