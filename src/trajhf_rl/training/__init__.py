"""Shared training utilities for the recipes: config files with overrides, resume state, loggers."""
