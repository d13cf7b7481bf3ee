"""Synthetic iPhone RGB-D demonstrations with ground truth, in the real apps formats."""
