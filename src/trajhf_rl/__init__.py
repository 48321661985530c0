"""trajhf-rl: RLHF finetuning of diffusion trajectory planners toward human driving styles."""

__version__ = "0.1.0"
