// The 3D view's frame cap: the dashboard's /3d/ page (Viser's own client) loads this before
// Viser's code. Viser draws on demand, but for 250 ms after every scene update it draws each
// display frame; the arm's pose updates arrive 15 times a second, so it draws all the time.
// In a browser without a GPU every frame is drawn in software (SwiftShader: tens of ms of
// CPU each), and that CPU is what the traces' frames wait for (bench/bench_browser.py).
//
// ?fps=N lets at most N display frames a second run their animation-frame callbacks while
// nobody touches the view; a pointer, wheel or key input lifts the cap for a second, so
// orbiting the camera stays as fluid as the machine allows. No ?fps, or 0: no cap.
(() => {
  const fps = Number(new URLSearchParams(location.search).get("fps"));
  if (!(fps > 0)) return;
  const period = 1000 / fps, slack = 2;  // [ms] a frame early by less than this is on time
  const raf = window.requestAnimationFrame.bind(window);
  const caf = window.cancelAnimationFrame.bind(window);
  let shown = -Infinity;  // the timestamp of the last display frame let through
  let freeUntil = 0;  // no cap before this time (an input)
  const free = () => { freeUntil = performance.now() + 1000; };
  for (const type of ["pointerdown", "pointermove", "wheel", "keydown", "touchstart"]) {
    window.addEventListener(type, free, { capture: true, passive: true });
  }
  // Every callback of a display frame that is let through runs in that frame; the others
  // sleep until the next due one (a timer, not a frame request per display frame). Ids stay
  // valid for cancelAnimationFrame across the waits.
  let nextId = 1;
  const pending = new Map();  // our id -> cancels its current wait
  const wait = (id, tick) => {
    const early = period - slack - (performance.now() - shown);
    if (early <= 0 || performance.now() < freeUntil) {
      const frame = raf(tick);
      pending.set(id, () => caf(frame));
    } else {
      const timer = setTimeout(() => wait(id, tick), early);
      pending.set(id, () => clearTimeout(timer));
    }
  };
  window.requestAnimationFrame = (callback) => {
    const id = nextId++;
    const tick = (t) => {
      if (t === shown || t < freeUntil || t - shown >= period - slack) {
        shown = t;
        pending.delete(id);
        callback(t);
      } else {
        wait(id, tick);
      }
    };
    wait(id, tick);
    return id;
  };
  window.cancelAnimationFrame = (id) => {
    const cancel = pending.get(id);
    if (cancel !== undefined) { cancel(); pending.delete(id); }
  };
  window.ngFrameCap = fps;
})();
