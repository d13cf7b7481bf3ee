"""Detecting and masking the task objects in a frame."""
