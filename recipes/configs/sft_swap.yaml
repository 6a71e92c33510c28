# Paper Table 7, Sec. 5: SFT (3,750) -> +10k with View Swap on 25% of steps.
train: {max_steps: 10000, run_name: "{recipe}_sft_swap", init_from: "{output_dir}/{recipe}_sft_init/checkpoints/last.ckpt"}
swap: {enabled: true, prob: 0.25, mode: swap}
