"""What needs a trained planner: preference mining (rules, key frames, model rejection) and semi-synthetic pairs."""
