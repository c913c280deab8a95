"""Packings: the disk-packing file and constructors, size gradings, and the generator of
packings (and sub-cells) at a target pressure."""
