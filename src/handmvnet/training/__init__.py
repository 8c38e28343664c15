"""Training: typed TrainConfig, the paper's losses, the Lightning module and data module, run folders."""
