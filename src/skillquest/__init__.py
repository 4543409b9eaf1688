"""skillquest: QueST (Quantized Skill Transformer) skill tokens for imitation learning."""

__version__ = "0.1.0"
