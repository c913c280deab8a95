"""Pictures of a run folder: curves and fields (matplotlib) and offscreen pyvista renders."""
