"""Data sources for training and evaluation (one file per source), pose-based mining and the prepared-sample cache."""
