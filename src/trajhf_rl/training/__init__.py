"""Training utilities for the recipes: configs with overrides, resume state and loggers, the shared
optimiser step (``loop``), the finetune building blocks (``builders``), devices, distributed helpers and
the recipe loader (``recipes``)."""
