"""Training: configs, the BC + DAgger loop, checkpoints, DDP."""
