"""The toolkit's version, in the bottom layer so that any module (a model's sidecar, a provenance
record) can name it without importing the public-API package ``toolkit/__init__.py``."""

__version__ = "0.1.0"
