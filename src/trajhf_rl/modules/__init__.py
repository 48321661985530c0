"""Learned modules: condition encoders, the multi-conditional denoiser, planners, EM aggregation, the
trajectory autoencoder, the reward model, the planner step as a TorchRL policy (``policy``), checkpoints."""
