"""Analysis of recorded sessions: ``study-server analyze`` (report.py) and ``replay``.

``load`` reads participant folders into tidy rows with named exclusions, ``stats`` has the tests
the paper uses, ``tables`` builds Tables 3 and 4 and the rest, ``figures`` draws them, ``steps``
reads per-step data back from the rerun recordings, ``synthetic`` makes test folders with the
project's own bots and writers.
"""
