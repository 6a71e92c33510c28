# Paper Table 7, Sec. 5: SFT (3,750) -> +10k with Fast-AT on 75% and View Swap on the other 25% of steps.
train: {max_steps: 10000, run_name: "{recipe}_sft_at_swap", init_from: "{output_dir}/{recipe}_sft_init/checkpoints/last.ckpt"}
at: {enabled: true, eps: 0.00392156862745098, prob: 0.75}
swap: {enabled: true, prob: 0.25, mode: swap, exclusive_with_at: true}
