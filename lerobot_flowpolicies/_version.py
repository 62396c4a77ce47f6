"""The package version, in a module that imports nothing, so any floor may read it (the model card does)."""

__version__ = "0.1.0"
