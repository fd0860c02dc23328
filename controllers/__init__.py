"""QuadRace tracking controllers (thesis ch. 7): SE(3) and LESO-modified control.

Depends only on :mod:`quadrace_env`'s core (the CLI alone also has the planners plan a
reference); :mod:`controllers.evaluation` flies a given reference.
"""
