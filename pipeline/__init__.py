"""Pano3DComposer method library: geometry, rendering, stages, metrics, synthetic scenes.

A plain Python library with no web or queue imports; the CLI ``pano3d`` and the
worker are thin layers over it.
"""

__version__ = "0.1.0"
