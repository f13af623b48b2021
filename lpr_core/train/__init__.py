"""Training: TrainConfig (config/train/<model>.yaml), augmentation, the papers' losses, the trainer."""
