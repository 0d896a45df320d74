"""Experiments: a grid file of algorithms x scenarios x seeds, its runner, status, results and shipped agents."""
