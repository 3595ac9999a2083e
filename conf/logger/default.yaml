tensorboard: true
figures: true
progress: true
