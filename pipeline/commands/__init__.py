"""Subcommands of the ``pano3d`` CLI; each module exposes ``add_parser(subparsers)``."""
