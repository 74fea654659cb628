"""The defaults of a session's two targets, here and nowhere else: the controller's configuration, the
session flow's parameters, the command line and the replay read them from here (tests/test_one_default.py
checks that no other module writes them). A module of its own, without numpy or scipy, so that the
command line's ``--help`` can show them without importing the solver.

- ``DEFAULT_A``: the long-term quality requirement A (constraint C4 of P1: the long-term average F-score
  at or above A);
- ``DEFAULT_V``: the Lyapunov balance V of the drift-plus-penalty objective (Eq. 8, P2/P3): larger V weighs
  the epoch's time more against the virtual queue Q.
"""

from __future__ import annotations

DEFAULT_A = 0.85
DEFAULT_V = 3.0
