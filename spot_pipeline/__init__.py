"""spot-pipeline: RGB-D demonstrations to object-centric SE(3) trajectory data."""
