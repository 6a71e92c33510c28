# Paper appendix (View Swap vs matched View Dropout): as sft_at_swap.yaml but the chosen view is blacked out.
train: {max_steps: 10000, run_name: "{recipe}_sft_at_dropout", init_from: "{output_dir}/{recipe}_sft_init/checkpoints/last.ckpt"}
at: {enabled: true, eps: 0.00392156862745098, prob: 0.75}
swap: {enabled: true, prob: 0.25, mode: dropout, exclusive_with_at: true}
