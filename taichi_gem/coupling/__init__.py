"""The two-scale coupling: the batch of cells as the macro material point, the coupled
load path, and unloading under displacement control."""
