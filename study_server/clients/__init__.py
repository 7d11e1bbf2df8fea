"""The study's clients without a person: a page speaking viser's protocol over a real websocket
(``page_client``), a participant's page played by a scripted pilot (``ws_participant``), and
Debian's Chromium (``browser``). The bench measures through them and the tests drive the server
with them; neither is the other's library."""
