"""Thin experiment scripts: parse arguments, call kdiff, write results/."""
