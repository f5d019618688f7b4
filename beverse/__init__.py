"""BEVerse: unified multi-camera perception and prediction in bird's-eye view (pure library)."""

__version__ = "0.1.0"
