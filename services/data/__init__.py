"""Training data: procedural creatures, pose augmentation, dataset shards and the train/validation split."""
