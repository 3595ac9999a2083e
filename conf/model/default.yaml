# Forward/inverse GMMs per module (paper sec. 3.2.3, 4.3.2)
# selection: how the number of Gaussians is chosen among the candidates:
#   bic (the paper's Fig. 9; every 100 Hz sample counted as independent) | bic_effective
#   (BIC with the effective sample size from the autocorrelation times) | heldout
#   (likelihood of held-out segments, one training repetition left out in turn)
selection: heldout       # the best held-out likelihood on repetition 3 in 12 runs (README.md)
forward_candidates: [1, 2, 3, 4, 6, 8, 10, 12, 16, 20, 25, 30, 40, 50, 60]
inverse_candidates: [1, 2, 3, 4, 6, 8, 10, 12, 16, 20, 25, 30, 40, 50, 60]
single_candidates: [1, 2, 3, 4, 6, 8, 10, 12, 16, 20, 25, 30, 40, 50, 60]
heldout_folds: 5         # heldout without repetitions to leave out: grouped folds of whole segments
selection_patience: 3    # stop the sweep 3 candidates past the best (null: try every candidate)
max_iter: 100
tol: 1.0e-4
n_init: 1
reg_covar: 1.0e-6
inverse_reg_per_demo: 0.02  # inverse models: reg_covar >= this / n_segments (0: off)
forward_reg_per_demo: 0.02  # forward models: the same floor
differences: true
inverse_inputs: chain   # the command's conditioning: chain (channel by channel: the first as state_gate on its own a_t-1, the later ones on the states and the channels already commanded) | state_gate (GMR weights on s_t, s*_t+1) | state (a_t-1 + E[increment | s_t, s*_t+1]) | all (the paper's GMR)
training: em            # em | gradient (EM, then joint fine-tuning through the mixer)
gradient_steps: 100
gradient_lr: 3.0e-3
gradient_batch: 16
