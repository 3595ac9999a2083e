# EM, then joint gradient fine-tuning of every GMM through the mixer (model=gradient)
defaults:
  - default
training: gradient
