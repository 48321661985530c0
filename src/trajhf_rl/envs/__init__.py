"""Environments: the denoising chain as a TorchRL MDP, reward modules (closed-loop driving later)."""
