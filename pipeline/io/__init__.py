"""I/O at the edges: atomic files, checksums, rasters."""
