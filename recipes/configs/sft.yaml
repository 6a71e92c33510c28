# Paper Table 7, Sec. 4: SFT from the pretrained VLM, 30k optimiser updates, effective batch 128.
train: {max_steps: 30000, run_name: "{recipe}_sft"}
