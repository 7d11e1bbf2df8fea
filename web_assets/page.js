// The page's chrome, set by the study server (study_server/web/app.py) on every connection:
// the tab's title (viser's page says "Viser"); viser's notice about software WebGL closed as
// soon as it shows (it covers the top-left of the play area; the participant can do nothing
// about it, and the page's frame rate is measured and recorded anyway); and viser's settings
// button hidden, with it its whole developer panel (the server's address, Save Canvas, Dev
// Settings, and the scene tree, where one click hid the lander for the rest of the session):
// a participant gets no control of the page but the study's own. A style sheet hides the button
// as soon as it is drawn, the observer hides it too (browsers without CSS :has).
// And a notice over the page while its connection is lost (its serving process restarting,
// serving/restarts.py): viser's client keeps the last page frozen and retries in silence. viser
// swaps its sendMessage on every close and (re)connect, and the server calls configure() on each
// new connection: a sendMessage other than the one of the last configure() means the
// connection it came on is gone; the next configure() (the page's server back) takes it away.
(function () {
  "use strict";
  if (window.__avePage) return; // a websocket reconnect re-runs this script: one observer

  const state = { title: null, lost: null, send: null, lostSince: null, notice: null };
  const LOST_AFTER_MS = 1000; // a blip shorter than this shows nothing

  function connectionGone() {
    const mutable = window.__viserMutable;
    return state.send !== null && (!mutable || mutable.sendMessage !== state.send);
  }

  function showLost(show) {
    if (show && state.notice === null) {
      const notice = document.createElement("div");
      notice.id = "ave-connection-lost";
      notice.setAttribute("role", "alert");
      notice.style.cssText =
        "position:fixed;inset:0;z-index:2147483647;display:flex;align-items:center;" +
        "justify-content:center;background:rgba(255,255,255,0.92);font:1.3em sans-serif;" +
        "padding:2em;text-align:center";
      notice.textContent = state.lost;
      document.body.appendChild(notice);
      state.notice = notice;
    } else if (!show && state.notice !== null) {
      state.notice.remove();
      state.notice = null;
    }
  }

  function watchConnection() {
    if (!state.lost || !connectionGone()) {
      state.lostSince = null;
      showLost(false);
      return;
    }
    if (state.lostSince === null) state.lostSince = Date.now();
    if (Date.now() - state.lostSince >= LOST_AFTER_MS) showLost(true);
  }
  setInterval(watchConnection, 250);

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
      state.lost = cfg.lost || null;
      // Called on a connection just made: the sendMessage viser gave it.
      state.send = window.__viserMutable ? window.__viserMutable.sendMessage : null;
      watchConnection();
      keepTitle();
      closeSoftwareGlNotice();
      removeDevControls();
    },
  };
})();
