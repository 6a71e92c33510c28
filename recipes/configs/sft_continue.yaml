# Paper Table 7, Sec. 5: SFT (3,750) -> +10k SFT. Run sft_init.yaml first.
train: {max_steps: 10000, run_name: "{recipe}_sft_cont", init_from: "{output_dir}/{recipe}_sft_init/checkpoints/last.ckpt"}
