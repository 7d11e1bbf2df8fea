// The page's chrome, set by the study server (study_server/web/app.py) on every connection:
// the tab's title (viser's page says "Viser"); viser's notice about software WebGL closed as
// soon as it shows (it covers the top-left of the play area; the participant can do nothing
// about it, and the page's frame rate is measured and recorded anyway); and viser's settings
// button hidden, with it its whole developer panel (the server's address, Save Canvas, Dev
// Settings, and the scene tree, where one click hid the lander for the rest of the session):
// a participant gets no control of the page but the study's own. A style sheet hides the button
// as soon as it is drawn, the observer hides it too (browsers without CSS :has).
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

  // viser's "Configuration & diagnostics" toggle (and its "Return to GUI" state).
  const DEV_ICONS = ".tabler-icon-adjustments, .tabler-icon-arrow-back";
  const style = document.createElement("style");
  style.textContent =
    ".mantine-ActionIcon-root:has(.tabler-icon-adjustments)," +
    ".mantine-ActionIcon-root:has(.tabler-icon-arrow-back) { display: none !important; }";
  document.head.appendChild(style);

  function removeDevControls() {
    for (const icon of document.querySelectorAll(DEV_ICONS)) {
      // Hidden, not removed: React still owns the node (a removed one breaks its next update).
      const button = icon.closest("button");
      if (button && button.style.display !== "none") {
        button.style.setProperty("display", "none", "important");
        button.tabIndex = -1;
        button.setAttribute("aria-hidden", "true");
      }
    }
  }

  new MutationObserver(function () {
    keepTitle();
    closeSoftwareGlNotice();
    removeDevControls();
  }).observe(document.documentElement, { childList: true, subtree: true, characterData: true });

  window.__avePage = {
    configure: function (cfg) {
      state.title = cfg.title;
      keepTitle();
      closeSoftwareGlNotice();
      removeDevControls();
    },
  };
})();
