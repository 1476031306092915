"""The formation control core: pure numpy, no I/O.

Every function takes positions shaped ``(..., n, d)``: any number of leading batch
dimensions (Monte Carlo trials), ``n`` agents, ``d`` = 2 or 3 spatial dimensions.
"""
