"""The recruiting platform's side of a study, driven from the data (``study-server prolific``).

- ``bonus``: the protocol's bonus rule (``[recruitment.bonus]``) and what it gives a participant.
- ``marks``: ``platform.json`` in a participant's folder: ``returned`` / ``timed_out`` as the
  platform reported them (read by ``storage.participant_status``).
- ``prolific``: the Prolific API client (the calls this project makes, retries on 429).
- ``token``: the API token, from the environment or a file only its owner can read.
- ``audit``: the append-only audit file, one line per call made and per answer.
- ``plan``: what to do, computed from the participants' folders and the platform's submissions.
- ``command``: the ``study-server prolific`` command (dry run by default, ``--apply``).
- ``local_api``: a stand-in for the platform on loopback, speaking the documented shapes (for
  tests and rehearsals: the real platform is never reached from a test).
"""
