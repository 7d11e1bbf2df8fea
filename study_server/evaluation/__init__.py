"""The evaluation of recorded sessions and simulations: ``study-server analyze`` (report.py),
``replay`` and ``simulate``'s data; the top-level ``analysis/`` holds the scripts that ran it for
the committed results pages.

``load`` reads participant folders into tidy rows with named exclusions, ``stats`` has the tests
the paper uses, ``tables`` builds Tables 3 and 4 and the rest, ``simulation`` reads
``study-server simulate``'s data and draws the simulation table (Table 2) for its page and the
report, ``figures`` draws the figures, ``steps`` reads per-step data back from the rerun
recordings, ``synthetic`` makes test folders with the project's own bots and writers. The
paper's own numbers are in ``study_server.paper``.
"""
