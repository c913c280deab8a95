"""Input and output of a run: scenes (TOML), checkpoints, result series (VTU/PVD, CSV),
and probe-cell snapshots."""
