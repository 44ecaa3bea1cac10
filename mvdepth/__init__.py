"""mvdepth: multi-view depth estimation with camera-aware attention."""

__version__ = "0.1.0"
