"""The runtime layer shared by builders, training, export and the runner."""
