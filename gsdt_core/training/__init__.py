"""Training: datasets, training pairs, augmentation, CenterNet targets and batching."""
