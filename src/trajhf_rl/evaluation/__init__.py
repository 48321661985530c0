"""Evaluation: displacement metrics, diversity, and (later) BOE, closed-loop scores, plots."""
