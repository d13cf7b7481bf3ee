"""Object mesh reconstruction from a scan capture: isolate, fuse, close, refine."""
