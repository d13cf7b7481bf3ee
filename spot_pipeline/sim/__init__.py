"""Closed-loop simulation of a trained policy: a Franka Panda in PyBullet, with perception in the loop."""

from spot_pipeline.sim.quiet import quiet_stdout

with quiet_stdout():
    import pybullet  # noqa: F401  (imported here once, so that its banner stays off the console)
