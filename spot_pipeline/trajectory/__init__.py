"""From tracks to trajectories: cleaning, the target frame, the manipulation segment, keyframes."""
