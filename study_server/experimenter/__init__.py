"""The experimenter's commands, apart from the runtime core (``server/``, ``web/``).

``participant`` and ``export`` (``commands.py``), ``verify`` (every participant folder checked
against its log), ``lock`` (the pre-registration lock ``serve --lock`` checks), ``dry-run`` (N
bots, then the analysis) and ``bot`` (one scripted participant through ``Session``). They use
the core; the core does not use them, except ``serve --lock`` reading a lock (``lock.check_lock``).
"""
