// The experimenter's monitor page (study_server/web/monitor.py; viser 1.1.1 internals, as keys.js).
//
// Run by the server on every connection with the uuid of a hidden, client-scoped text input:
// sends the link's key (?k=...) and the participant to watch first (&w=...) once, as JSON in a
// GuiUpdateMessage for that input. The server shows nothing of the study until the key matches.
(function (uuid) {
  "use strict";
  const params = new URLSearchParams(window.location.search);
  function send() {
    const mutable = window.__viserMutable;
    if (!mutable || !mutable.sendMessage) return setTimeout(send, 50);
    mutable.sendMessage({
      type: "GuiUpdateMessage",
      uuid: uuid,
      updates: { value: JSON.stringify({ k: params.get("k") || "", w: params.get("w") || "" }) },
    });
  }
  send();
})
