"""System 1: the deep-kernel GP pose predictor (DESIGN §7 gp): model, losses, training, checkpoints."""
