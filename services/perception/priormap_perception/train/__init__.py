"""Training: grid masking, temporal sampling, the loop, checkpoints, metric logs and DDP."""
