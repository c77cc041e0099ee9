"""console: the viser 3D operator console."""
