"""Serving the study from several processes and machines behind one https address.

nginx (Debian's) terminates TLS and routes each request by its path: ``/`` to the entry that
decides where a participant goes (``serve``'s own, or ``study-server front`` for several
hosts), ``/s/<host>/`` to a host's entry and ``/s/<host><n>/`` to a serving process (routes.py
names them, nginx.py writes the configuration). The project decides the assignment (front.py,
host.py: capacity, admission); the proxy only routes. Each host keeps its own shard (shard.py).
"""
