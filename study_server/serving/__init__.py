"""Serving the study from several processes and machines behind one https address.

nginx (Debian's) terminates TLS and routes each request by its path: ``/`` to the entry that
decides where a participant goes, ``/s/<process>/`` to that serving process (routes.py names
them, nginx.py writes the configuration). The project decides the assignment; the proxy only
routes (docs/deployment.md).
"""
