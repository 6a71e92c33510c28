# Paper Table 7, Sec. 5: SFT (3,750) -> +10k SFT. Run sft_init.yaml first.
train: {max_steps: 10000, run_name: qwen_oft_sft_cont, init_from: runs/qwen_oft_sft_init/checkpoints/last.ckpt}
