"""What a run leaves: trajectories, metrics, plots, run folders, and the progress line."""
