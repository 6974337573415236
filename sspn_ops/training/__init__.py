"""Training and evaluating the models: the loop, checkpoints, the multi-scale loss, evaluation,
DDP helpers, learning-curve plots and the datasets (data/)."""
