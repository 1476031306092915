"""``swarmctl sweep``: Monte Carlo studies over a grid of mission fields, on Ray.

:mod:`.grid` (the grid, cell ids, seeds; pure), :mod:`.cells` (one cell's computation,
the Ray task), :mod:`.run` (orchestration, resuming), :mod:`.results` (files),
:mod:`.plots` (figures), :mod:`.cli` (the command). Ray is an optional extra
(``pip install -e '.[cluster]'``), imported only when cells have to run.
"""
