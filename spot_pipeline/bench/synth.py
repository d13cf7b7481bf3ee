"""Generator benchmark: one 10-second demo at 30 fps with the default sizes."""

from __future__ import annotations

import resource
import tempfile
import time
from pathlib import Path

from spot_pipeline.synth.generate import SynthConfig, generate


def bench_synth(task: str = "mug-on-coaster", seconds: float = 10.0, fps: float = 30.0) -> dict:
    """Wall time of generating one demo (no scans) and the frames per second it reached."""
    config = SynthConfig(task=task, demos=1, objects="mesh", duration=seconds, fps=fps)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        generate(config, Path(tmp))
        wall = time.perf_counter() - start
        size_mb = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file()) / 1e6
    frames = round(seconds * fps)
    return {
        "benchmark": "synth",
        "task": task,
        "seconds": seconds,
        "fps": fps,
        "frames": frames,
        "rgb_size": list(config.rgb_size),
        "depth_size": list(config.depth_size),
        "wall_s": round(wall, 2),
        "frames_per_s": round(frames / wall, 2),
        "output_mb": round(size_mb, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
