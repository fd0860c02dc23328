"""QuadRace tracking controllers (thesis ch. 7): SE(3) and LESO-modified control.

Depends only on :mod:`quadrace_env`'s core. Modules are added as their issues land; see
``README.md`` for what is available in this version.
"""
