"""Thin experiment scripts: parse arguments, call kdiff, write results/.

Each ``experiments/<name>.py`` is one stage of ``make reproduce``
(:mod:`experiments.reproduce`) with ``main(argv)`` and a ``--quick`` toy size.
It computes (the CSV, NPZ and provenance JSON of results/) and then calls its
report step, :mod:`experiments.report`.<name>, which holds the Markdown
templates and the figures. Pieces several experiments share live in
:mod:`experiments._common`; no experiment imports another.
"""
