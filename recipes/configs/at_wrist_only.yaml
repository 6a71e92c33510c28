# Paper Appendix C (attack-target intervention): wrist-only AT from the VLM, one-step l_inf 2/255, 10k schedule.
train: {max_steps: 10000, run_name: "{recipe}_at_wrist_only"}
at: {enabled: true, eps: 0.00784313725490196, views: wrist, prob: 1.0}
