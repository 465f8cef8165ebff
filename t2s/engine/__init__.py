"""Training and inference engine."""
