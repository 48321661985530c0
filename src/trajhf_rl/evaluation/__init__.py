"""Evaluation: displacement metrics and diversity, EM-plan metrics, BOE with automatic and human judges,
PDMS-style closed-loop scores, reward-model checks, comparisons of planners and plots."""
