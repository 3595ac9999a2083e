# Small BIC sweeps and short EM: for tests and quick looks (model=fast)
defaults:
  - default
forward_candidates: [2, 4, 8]
inverse_candidates: [2, 4, 8]
single_candidates: [2, 4, 8]
max_iter: 30
tol: 1.0e-3
