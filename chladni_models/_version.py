"""The package version, in a module of its own so that the lowest floors (file IO's provenance) can read it
without importing the package (whose ``__init__`` registers the environment and imports the simulator)."""

__version__ = "0.1.0"
