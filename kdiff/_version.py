"""The package version, one home for the face and the sweep manifests."""

__version__ = "0.1.0"
