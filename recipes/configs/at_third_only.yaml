# Paper Appendix C (attack-target intervention): 3rd-only AT from the VLM, one-step l_inf 2/255, 10k schedule.
train: {max_steps: 10000, run_name: "{recipe}_at_third_only"}
at: {enabled: true, eps: 0.00784313725490196, views: third, prob: 1.0}
