// The device and connection check before consent (study_server/web/device_check.py runs it).
//
// Injected by the server, followed by window.__aveDevice.run({measure_ms, settle_ms}). The page
// waits for a key press (a real one: KeyboardEvent.isTrusted) and says so at once ({k: "device",
// stage: "start", ...}): the server then flies a lander over the game's scene and pings the
// page, as play does. After settle_ms (the scene is moving by then) the page counts the
// animation frames it draws for measure_ms and sends one {k: "device", stage: "done", keyboard,
// key, frames, ms, width, height, ua, touch, coarse} payload through the key bridge (keys.js).
// noKeyboard() does the same without a key press (the participant confirmed they have no
// keyboard). The server times the round trips itself (its pings) and decides.
(function () {
  "use strict";
  if (window.__aveDevice) return; // a websocket reconnect re-runs this script

  const state = { run: 0, waiting: 0, measuring: false, measureMs: 3000, settleMs: 500 };

  function payload(stage, keyboard, key, frames, ms) {
    return {
      k: "device", stage: stage, keyboard: keyboard, key: key, frames: frames, ms: ms,
      width: window.innerWidth, height: window.innerHeight, ua: navigator.userAgent,
      touch: navigator.maxTouchPoints || 0,
      coarse: !!(window.matchMedia && window.matchMedia("(pointer: coarse)").matches),
    };
  }

  function measure(run, keyboard, key) {
    if (state.measuring) return;
    state.measuring = true;
    window.__aveKeys.send(payload("start", keyboard, key, 0, 0));
    setTimeout(function () {
      if (state.run !== run) return;
      let frames = 0;
      const t0 = performance.now();
      const onFrame = function () {
        if (state.run !== run) return;
        const ms = performance.now() - t0;
        if (ms < state.measureMs) {
          frames += 1;
          requestAnimationFrame(onFrame);
          return;
        }
        state.measuring = false;
        window.__aveKeys.send(payload("done", keyboard, key, frames, ms));
      };
      requestAnimationFrame(onFrame);
    }, state.settleMs);
  }

  window.addEventListener("keydown", function (ev) {
    // Only a key a person pressed counts (a script's synthetic event is not trusted).
    if (!ev.isTrusted || ev.repeat || state.waiting !== state.run || state.run === 0) return;
    state.waiting = 0; // one key press per run
    ev.preventDefault(); // an Enter must not also press the page's focused button
    measure(state.run, true, /^[A-Za-z0-9]{0,32}$/.test(ev.code) ? ev.code : "");
  }, { capture: true });

  window.__aveDevice = {
    run: function (cfg) {
      state.run += 1;
      state.measuring = false;
      state.measureMs = cfg.measure_ms;
      state.settleMs = cfg.settle_ms;
      state.waiting = state.run;
    },
    noKeyboard: function () {
      if (state.waiting !== state.run) return;
      state.waiting = 0;
      measure(state.run, false, "");
    },
  };
})();
