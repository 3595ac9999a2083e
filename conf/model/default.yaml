# Forward/inverse GMMs per module (paper sec. 3.2.3, 4.3.2); BIC picks the number of Gaussians
forward_candidates: [2, 4, 6, 8, 12, 16, 20, 25]
inverse_candidates: [2, 4, 6, 8, 12, 16, 20, 25]
single_candidates: [2, 4, 6, 8, 12, 16, 20, 25]
max_iter: 100
tol: 1.0e-4
n_init: 1
reg_covar: 1.0e-6
inverse_reg_per_demo: 0.02  # inverse models: reg_covar >= this / n_segments (0: off)
forward_reg_per_demo: 0.02  # forward models: the same floor
differences: true
training: em            # em | gradient (EM, then joint fine-tuning through the mixer)
gradient_steps: 100
gradient_lr: 3.0e-3
gradient_batch: 16
