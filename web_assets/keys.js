// Browser key bridge of the study server (viser 1.1.1 internals; see study_server/web/keys.py).
//
// Injected by the server through a RunJavascriptMessage, followed by a call to
// window.__aveKeys.attach({uuid, bits}). viser has no key-event API, so the page keeps a bitmask of
// the held game keys and sends every change as a GuiUpdateMessage for a hidden, client-scoped text
// input whose uuid the server gives us. Every payload is a JSON string with a fresh `seq`, so the
// server (which drops unchanged values) sees each one.
//
// Payloads: {k: "hello", token, nav, q, seq, t, ...}  on attach (who is this browser: ?p=<token>;
//                                                nav: how the page was loaded, e.g. "reload";
//                                                q: the URL's other parameters, for the open link;
//                                                long: the token was longer than any code and is
//                                                cut; stopped: this page reached the wrong-code
//                                                limit before the reconnect, see stop)
//           {k: "keys", mask, seq, t, te}       on every change of the held mask
//           {k: "start", seq, t, te}            Space / Enter pressed (break screen)
//           {k: "pong", seq, t, sent}           answer to a server ping (round-trip time)
//           {k: "shown", id, seq, t}            the break page `id` is on screen (see confirmShown)
//           {k: "page", state, seq, t}          "hidden" / "visible" (page visibility), "blurred" /
//                                                "focused" (window focus), "leaving" (pagehide)
//           {k: "device", ...}                  the device check's measurements (device.js)
//           {k: "stats", ep, frames, ms, hidden_ms, seq, t}  about once a second: animation
//                                                frames drawn in the last `ms` of page time and how
//                                                much of it the page was hidden, in the span the
//                                                server named `ep` (an episode key; see segment)
// `t` is the client clock in ms since the epoch (performance.timeOrigin + performance.now()) when
// our handler ran; `te` is the key event's own timestamp on the same clock, so te..t is how long
// the event waited for the page's main thread (busy rendering, say).
(function () {
  "use strict";

  // Listeners live for the life of the page; a websocket reconnect re-runs this script with a
  // new hidden-input uuid, so only the target changes (no duplicate listeners).
  if (window.__aveKeys) return;

  // The game keys' bits come from the server (study_server/lander/keys.py KEY_CODES) at attach.
  // Keys viser's camera would react to, or the page would scroll on: never let them through.
  const BLOCKED = new Set([
    "ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight",
    "KeyW", "KeyA", "KeyS", "KeyD", "KeyQ", "KeyE", "Space", "PageUp", "PageDown",
  ]);
  const START = new Set(["Space", "Enter", "NumpadEnter"]);
  // On a text page (consent, instructions, survey, ...: the server says which, see `mode`) these
  // also scroll the page's open window; we scroll it ourselves, so Space never presses the
  // focused button and viser's camera never sees an arrow key. The payloads are the same on
  // every page (a page told late that it shows a break still starts the episode).
  const SCROLL = new Set(["ArrowUp", "ArrowDown", "PageUp", "PageDown", "Space", "Home", "End"]);
  const LINE_PX = 40;
  const POINTER_EVENTS = [
    "pointerdown", "pointermove", "pointerup", "mousedown", "mousemove", "mouseup",
    "wheel", "dblclick", "contextmenu", "touchstart", "touchmove", "touchend",
  ];

  const STATS_EVERY_MS = 1000;

  const state = {
    uuid: null, bits: {}, mask: 0, seq: 0, held: new Set(), lastRttMs: null,
    frames: 0, statsAt: 0, hiddenMs: 0, hiddenSince: null, confirming: 0, segment: "",
    statsTimer: null, mode: "text",
  };

  function now() {
    return performance.timeOrigin + performance.now();
  }

  function send(payload) {
    const mutable = window.__viserMutable;
    if (!state.uuid || !mutable) return false;
    state.seq += 1;
    payload.seq = state.seq;
    if (payload.t === undefined) payload.t = now();
    // Looked up on every call: viser swaps sendMessage on each (re)connect.
    mutable.sendMessage({
      type: "GuiUpdateMessage",
      uuid: state.uuid,
      updates: { value: JSON.stringify(payload) },
    });
    return true;
  }

  function isFormTarget(target) {
    if (!target || !target.tagName) return false;
    const tag = target.tagName;
    return tag === "INPUT" || tag === "TEXTAREA" || tag === "SELECT" || target.isContentEditable;
  }

  function setMask(mask, t, te) {
    if (mask === state.mask) return;
    state.mask = mask;
    send({ k: "keys", mask: mask, t: t, te: te === undefined ? t : te });
  }

  function eventTime(ev) {
    return performance.timeOrigin + ev.timeStamp;
  }

  function maskOfHeld() {
    let mask = 0;
    for (const code of state.held) mask |= state.bits[code] || 0;
    return mask;
  }

  function scroller() {
    // The open modal's scrolling box (viser shows every text page in one).
    const boxes = document.querySelectorAll(".mantine-Modal-content");
    for (let i = boxes.length - 1; i >= 0; i--) {
      if (boxes[i].offsetParent !== null) return boxes[i];
    }
    return null;
  }

  function scrollPage(ev) {
    const box = scroller();
    if (!box) return;
    const page = box.clientHeight * 0.85;
    const by = {
      ArrowUp: -LINE_PX, ArrowDown: LINE_PX, PageUp: -page, PageDown: page,
      Space: ev.shiftKey ? -page : page, Home: -box.scrollHeight, End: box.scrollHeight,
    }[ev.code];
    box.scrollBy({ top: by, behavior: "instant" });
  }

  function onKeyDown(ev) {
    // Typing a participant code in a text box must work normally.
    if (isFormTarget(ev.target)) return;
    const t = now();
    if (state.mode === "text" && SCROLL.has(ev.code)) {
      ev.preventDefault();
      ev.stopPropagation();
      scrollPage(ev); // and the payloads below as on any page: the server decides what counts
    } else if (BLOCKED.has(ev.code) || START.has(ev.code)) {
      ev.preventDefault();
      ev.stopPropagation();
    }
    if (ev.repeat) return; // auto-repeat: the key is already held
    if (ev.code in state.bits) {
      state.held.add(ev.code);
      setMask(maskOfHeld(), t, eventTime(ev));
    }
    if (START.has(ev.code)) send({ k: "start", t: t, te: eventTime(ev) });
  }

  function onKeyUp(ev) {
    if (BLOCKED.has(ev.code) || START.has(ev.code)) {
      if (!isFormTarget(ev.target)) {
        ev.preventDefault();
        ev.stopPropagation();
      }
    }
    // Releases always count, even over a text box: a key must never stay stuck.
    if (state.held.delete(ev.code)) setMask(maskOfHeld(), now(), eventTime(ev));
  }

  function releaseAll() {
    state.held.clear();
    setMask(0, now());
  }

  function onPointer(ev) {
    // Only the 3D canvas: the GUI panel's buttons and inputs keep working.
    if (ev.target && ev.target.tagName === "CANVAS") {
      ev.stopPropagation();
      if (ev.cancelable) ev.preventDefault();
    }
  }

  // Capture phase on window: runs before viser's document/canvas listeners.
  window.addEventListener("keydown", onKeyDown, { capture: true });
  window.addEventListener("keyup", onKeyUp, { capture: true });
  // The server aborts an episode the page stops showing or stops getting keys for: say so.
  window.addEventListener("blur", function () {
    releaseAll();
    send({ k: "page", state: "blurred" });
  });
  window.addEventListener("focus", function () {
    send({ k: "page", state: "focused" });
  });
  document.addEventListener("visibilitychange", function () {
    if (document.hidden) {
      releaseAll();
      state.hiddenSince = now();
    } else if (state.hiddenSince !== null) {
      state.hiddenMs += now() - state.hiddenSince;
      state.hiddenSince = null;
    }
    send({ k: "page", state: document.hidden ? "hidden" : "visible" });
  });
  window.addEventListener("pagehide", function () {
    send({ k: "page", state: "leaving" });
  });

  // Frames drawn: one per animation frame (the browser draws the canvas in these; none while
  // hidden). Reported with the hidden time about once a second (timers are throttled when
  // hidden, so a report may then cover a longer span).
  function onFrame() {
    state.frames += 1;
    requestAnimationFrame(onFrame);
  }
  requestAnimationFrame(onFrame);

  // Report the span since the last report (dropped, not sent, before attach); the next report
  // is due STATS_EVERY_MS later.
  function report() {
    const t = now();
    let hidden = state.hiddenMs;
    if (state.hiddenSince !== null) {
      hidden += t - state.hiddenSince;
      state.hiddenSince = t;
    }
    send({
      k: "stats", ep: state.segment, frames: state.frames, ms: t - state.statsAt,
      hidden_ms: hidden, t: t,
    });
    state.frames = 0;
    state.statsAt = t;
    state.hiddenMs = 0;
    clearTimeout(state.statsTimer);
    state.statsTimer = setTimeout(report, STATS_EVERY_MS);
  }
  state.statsAt = now();
  state.statsTimer = setTimeout(report, STATS_EVERY_MS);

  function navigationType() {
    const nav = performance.getEntriesByType && performance.getEntriesByType("navigation")[0];
    return nav ? nav.type : "";
  }

  // A dialog (viser's modal) whose text holds every one of `needles` (case-insensitive); the
  // whole page's text if it has no dialog at all (a break page drawn some other way).
  function dialogShows(needles) {
    const dialogs = document.querySelectorAll('[role="dialog"]');
    for (const el of dialogs.length ? dialogs : [document.body]) {
      const text = (el.textContent || "").toLowerCase();
      if (needles.every((n) => text.includes(n.toLowerCase()))) return true;
    }
    return false;
  }
  for (const name of POINTER_EVENTS) {
    window.addEventListener(name, onPointer, { capture: true, passive: false });
  }

  window.__aveKeys = {
    state: state,
    send: send, // for the page's other scripts (device.js)
    attach: function (cfg) {
      state.uuid = cfg.uuid;
      state.bits = cfg.bits;
      state.held.clear();
      state.mask = 0;
      const search = new URLSearchParams(window.location.search);
      const token = search.get("p") || "";
      // No access code is this long (keys.py MAX_TOKEN_CHARS): sent whole, the hello would be
      // over the server's payload bound and dropped, and the page would wait for ever.
      const long = token.length > 200;
      // The open link's parameters (?study=...&PROLIFIC_PID=...); the server checks and caps them.
      const q = {};
      let n = 0;
      for (const [name, value] of search) {
        // A parameter given twice is sent as null: the open link refuses it (which one is meant?).
        if (name === "p" || n++ >= 16) continue;
        q[name] = Object.prototype.hasOwnProperty.call(q, name) ? null : value.slice(0, 200);
      }
      const hello = function (triesLeft) {
        const sent = send({
          k: "hello",
          token: long ? "" : token,
          long: long,
          stopped: window.__aveStopped === true,
          q: q,
          // The open link's cookie, set at this browser's first arrival (server/open_link.py):
          // what lets this browser, and no other, resume through the open link.
          ck: (document.cookie.match(/(?:^|; )ave_open=([A-Za-z0-9_-]{1,64})/) || [])[1] || "",
          nav: navigationType(),
          width: window.innerWidth,
          height: window.innerHeight,
          ua: navigator.userAgent,
        });
        // The viewer may not have exposed __viserMutable yet on a cold page load.
        if (!sent && triesLeft > 0) setTimeout(() => hello(triesLeft - 1), 50);
      };
      hello(200);
    },
    // The server drew break page `id`: report it once its text is in a dialog, the page is
    // visible and two more frames have been drawn (so it has been painted). A newer request
    // replaces an older one.
    confirmShown: function (id, needles) {
      state.confirming = id;
      let painted = -1;
      const check = function () {
        if (state.confirming !== id) return;
        if (painted < 0 && !document.hidden && dialogShows(needles)) painted = 0;
        if (painted >= 0 && ++painted > 2) {
          state.confirming = 0;
          send({ k: "shown", id: id });
          return;
        }
        requestAnimationFrame(check);
      };
      requestAnimationFrame(check);
    },
    // The server starts (an episode key) or ends ("") a span of measurement: what was counted
    // so far is reported under the old span, and counting starts afresh.
    segment: function (name) {
      report();
      state.segment = name;
    },
    // The server pings with its clock; we answer at once so it can time the round trip.
    ping: function (serverMs) {
      send({ k: "pong", sent: serverMs });
    },
    // "game" (a break or an episode: the keys fly) or "text" (the keys scroll the page).
    mode: function (mode) {
      state.mode = mode === "game" ? "game" : "text";
    },
    // The server is closing this connection after too many wrong codes: every hello of this
    // page's later connections says so (the server shows why), until the page is loaded anew.
    stop: function () {
      window.__aveStopped = true;
    },
    // After a typed participant code is accepted, keep it in the URL so a reload resumes.
    remember: function (token) {
      const params = new URLSearchParams(window.location.search);
      params.set("p", token);
      window.history.replaceState(null, "", "?" + params.toString());
    },
  };
})();
