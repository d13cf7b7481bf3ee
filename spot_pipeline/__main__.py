"""`python -m spot_pipeline` runs the command line."""

from spot_pipeline.cli import main

main()
