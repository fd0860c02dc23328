"""QuadRace training layer: RL policies (stable-baselines3) on the QuadRace environments.

Sits at the edge of the dependency graph (imports the environments, never the reverse).
"""
