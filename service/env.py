"""The names the service's settings go by, without the settings model: `pano3d`'s
argument parser needs them for `serve`'s defaults, and every `pano3d` command builds
that parser (service.settings, with its pydantic model, costs each one 0.1-0.2 s)."""

#: Prefix of the service's environment variables (PANO3D_REDIS_URL, ...).
ENV_PREFIX = "PANO3D_"
#: Default data directory (relative to the working directory), ignored by git.
DEFAULT_DATA_DIR = ".pano3d-data"
