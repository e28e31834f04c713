"""Command-line entry points, ground-control examples, recorder, plots and the benchmark."""
