"""The participant-facing web app: a viser server (``app.py``, one ``client.py`` per browser;
`study-server serve` is ``serve.py``), the browser key bridge (``keys.py`` +
``web_assets/keys.js``), the scene renderer (``scene.py``) and the per-phase GUI (``pages.py``).
It translates browser events into ``Session`` calls and session state into pixels; it decides
nothing about the study itself.
"""
