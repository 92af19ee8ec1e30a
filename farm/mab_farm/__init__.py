"""mab-farm: repair a folder of mocap takes with `mab repair` and Blender, scheduled by Dask."""

__version__ = "0.1.0"
