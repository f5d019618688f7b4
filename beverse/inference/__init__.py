"""Inference-only compilation of a loaded model (imports ``beverse.model``; ``beverse.model`` never imports this)."""
