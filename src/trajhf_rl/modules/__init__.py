"""Learned modules: condition encoders, the multi-conditional denoiser, planners, EM aggregation."""
