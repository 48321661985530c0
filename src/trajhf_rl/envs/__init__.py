"""Environments: the denoising chain as a TorchRL MDP (``denoising``), its scene cache, reward modules
(``rewards``), and highway-env driven closed loop by a planner (``closed_loop``)."""
