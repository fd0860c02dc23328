"""The thesis studies: Monte Carlo runs and reproductions, each also a script of its own.

``python -m studies run NAME --workers N`` runs one of them, spreading its independent items over
N processes with Ray where it has such items (:mod:`studies.__main__` lists which do).
"""
