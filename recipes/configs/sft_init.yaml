# Paper Table 7, Sec. 5: the shared SFT initialisation (3,750 updates) that every matched continuation starts from.
train: {max_steps: 3750, run_name: "{recipe}_sft_init"}
