"""t2s data pipeline: meshes in, T-SDFs and simulated touch out, all in Zarr stores."""

__version__ = "0.1.0"
