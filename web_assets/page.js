// The page's chrome, set by the study server (study_server/web/app.py) on every connection:
// the tab's title (viser's page says "Viser"), and viser's notice about software WebGL closed as
// soon as it shows (it covers the top-left of the play area; the participant can do nothing
// about it, and the page's frame rate is measured and recorded anyway).
(function () {
  "use strict";
  if (window.__avePage) return; // a websocket reconnect re-runs this script: one observer

  const state = { title: null };

  function keepTitle() {
    if (state.title !== null && document.title !== state.title) document.title = state.title;
  }

  function closeSoftwareGlNotice() {
    for (const note of document.querySelectorAll(".mantine-Notifications-notification")) {
      if (!/WebGL/.test(note.textContent || "")) continue;
      const close = note.querySelector(".mantine-Notification-closeButton");
      if (close) close.click();
      else note.style.display = "none";
    }
  }

  new MutationObserver(function () {
    keepTitle();
    closeSoftwareGlNotice();
  }).observe(document.documentElement, { childList: true, subtree: true, characterData: true });

  window.__avePage = {
    configure: function (cfg) {
      state.title = cfg.title;
      keepTitle();
      closeSoftwareGlNotice();
    },
  };
})();
