"""Learned models and adapters to off-the-shelf ones, each imported lazily and loading weights from a local path."""
