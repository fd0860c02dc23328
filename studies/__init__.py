"""The thesis studies: Monte Carlo runs and reproductions, each also a script of its own.

``python -m studies run NAME --workers N`` runs one of them, spreading its independent items over
N processes with Ray where it has such items (:mod:`studies.__main__` lists which do).

Every study checks its outputs before any work (a folder where a file goes, a file where its
folder goes, a path it cannot write), writes each file atomically (:mod:`quadrace_env.io`: a
temporary file renamed over the old one) and prints what it wrote. A study that checkpoints its
items refuses to start afresh over an earlier run's checkpoint (hours of work, say): give
``--resume`` to continue that run or ``--overwrite`` to start a new one there
(:func:`quadrace_env.io.resume_checkpoint`). The studies import nothing from this package, so
``python studies/NAME.py`` runs each from the checkout's root as well.
"""
