"""daisyd: hierarchical locomotion learning for a Daisy-class hexapod."""

__version__ = "0.1.0"
