"""QuadRace planners: reference trajectories through gate courses (thesis ch. 3-6).

Depends only on :mod:`quadrace_env`'s core. Modules are added as their issues land; see
``README.md`` for what is available in this version.
"""
