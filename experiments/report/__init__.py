"""Report steps: Markdown and figures from what an experiment computed.

Each module here belongs to the experiment of the same name in experiments/
(which computes and writes the CSV/NPZ/JSON, then calls its report step) and
holds that experiment's Markdown templates and plots; no report module
imports an experiment, and none computes a simulation.
"""
