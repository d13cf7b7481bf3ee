"""Two small stages with real image work, to measure the engine's own overhead and caching."""
