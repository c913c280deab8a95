"""The Taichi runtime: backend initialisation (arch, precision) and cheap kernel launches."""
