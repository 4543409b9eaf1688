"""Building blocks; this package imports nothing else of skillquest's."""

from skillquest.nn.attention import KVCache, Transformer, TransformerBlock
from skillquest.nn.observation import ObservationEncoder, TaskEncoder
from skillquest.nn.positional import sinusoidal_positions
from skillquest.nn.temporal_conv import TemporalConv, TemporalConvStack

__all__ = [
    "KVCache",
    "ObservationEncoder",
    "TaskEncoder",
    "TemporalConv",
    "TemporalConvStack",
    "Transformer",
    "TransformerBlock",
    "sinusoidal_positions",
]
