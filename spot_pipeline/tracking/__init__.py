"""6-D object pose registration and tracking: render-and-compare, and the point-tracking and ICP baselines."""
