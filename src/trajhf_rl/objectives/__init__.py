"""Objectives, one algorithm family per file (TorchRL LossModule conventions)."""
