"""sidp-train: SIDP fine-tuning, evaluation and inference over a scene store."""

__version__ = "0.1.0"
