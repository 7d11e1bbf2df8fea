// Browser key bridge of the study server (viser 1.1.1 internals; see study_server/web/keys.py).
//
// Injected by the server through a RunJavascriptMessage, followed by a call to
// window.__aveKeys.attach({uuid, bits}). viser has no key-event API, so the page keeps a bitmask of
// the held game keys and sends every change as a GuiUpdateMessage for a hidden, client-scoped text
// input whose uuid the server gives us. Every payload is a JSON string with a fresh `seq`, so the
// server (which drops unchanged values) sees each one.
//
// Payloads: {k: "hello", token, seq, t, ...}   on attach (who is this browser: ?p=<token>)
//           {k: "keys", mask, seq, t, te}       on every change of the held mask
//           {k: "start", seq, t, te}            Space / Enter pressed (break screen)
//           {k: "pong", seq, t, sent}           answer to a server ping (round-trip time)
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

  const state = {
    uuid: null, bits: {}, mask: 0, seq: 0, held: new Set(), lastRttMs: null, mode: "text",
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
  window.addEventListener("blur", releaseAll);
  document.addEventListener("visibilitychange", function () {
    if (document.hidden) releaseAll();
  });
  for (const name of POINTER_EVENTS) {
    window.addEventListener(name, onPointer, { capture: true, passive: false });
  }

  window.__aveKeys = {
    state: state,
    attach: function (cfg) {
      state.uuid = cfg.uuid;
      state.bits = cfg.bits;
      state.held.clear();
      state.mask = 0;
      const token = new URLSearchParams(window.location.search).get("p") || "";
      const hello = function (triesLeft) {
        const sent = send({
          k: "hello",
          token: token,
          width: window.innerWidth,
          height: window.innerHeight,
          ua: navigator.userAgent,
        });
        // The viewer may not have exposed __viserMutable yet on a cold page load.
        if (!sent && triesLeft > 0) setTimeout(() => hello(triesLeft - 1), 50);
      };
      hello(200);
    },
    // The server pings with its clock; we answer at once so it can time the round trip.
    ping: function (serverMs) {
      send({ k: "pong", sent: serverMs });
    },
    // "game" (a break or an episode: the keys fly) or "text" (the keys scroll the page).
    mode: function (mode) {
      state.mode = mode === "game" ? "game" : "text";
    },
    // After a typed participant code is accepted, keep it in the URL so a reload resumes.
    remember: function (token) {
      const params = new URLSearchParams(window.location.search);
      params.set("p", token);
      window.history.replaceState(null, "", "?" + params.toString());
    },
  };
})();
