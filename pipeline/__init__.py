"""twin-pipeline: UAV survey -> AR-ready digital twin."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("twin-pipeline")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
