"""thickgen: per-pixel thickness + RGB views of 3D meshes, written as webdataset shards."""

__version__ = "0.1.0"
