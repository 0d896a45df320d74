"""Evaluation: episodes on held-out seeds, success and route-completion rates."""
