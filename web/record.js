// Record / Stop button and recording download (server/recording.py). Separate from app.js:
// it only needs the header, the robot selector and the token app.js stores.
(() => {
  "use strict";
  const bar = document.querySelector("header.bar");
  const select = document.getElementById("robot-select");
  if (!bar || !select) return;
  const box = document.createElement("span");
  box.className = "record";
  box.innerHTML = '<button id="record-btn" class="btn" title="record this robot to MCAP">● Rec</button> ' +
    '<small id="record-info"></small> <a id="record-link" class="link" hidden>download</a>';
  bar.insertBefore(box, bar.querySelector('a[href="fleet.html"]'));
  const btn = box.querySelector("#record-btn"), info = box.querySelector("#record-info"),
    link = box.querySelector("#record-link");
  const token = () => new URLSearchParams(location.search).get("token") ||
    localStorage.getItem("nullguard.token") || "";
  const robot = () => select.value || "";
  let recording = false;

  async function call(method) {
    const headers = {};
    if (token()) headers.Authorization = `Bearer ${token()}`;
    const r = await fetch(`/api/robots/${encodeURIComponent(robot())}/recording`,
                          { method, headers });
    const body = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(body.detail || r.statusText);
    return body;
  }
  const WHY = { duration: "its longest", size: "its largest size", disk: "a nearly full disk",
    error: "an error (the dashboard's log says which)" };
  function offer(file) {
    link.href = `/api/recordings/${encodeURIComponent(file.name)}`;
    link.download = file.name;
    link.textContent = `download ${file.name} (${(file.bytes / 1e6).toFixed(1)} MB)`;
    link.hidden = false;
  }
  function show(s) {
    const was = recording;
    recording = !!s.recording;
    btn.textContent = recording ? "■ Stop" : "● Rec";
    btn.classList.toggle("active", recording);
    const cap = s.max_s ? ` of ${(s.max_s / 60).toFixed(0)} min` : "";
    info.textContent = recording ? `${s.elapsed_s.toFixed(0)} s${cap} · ${(s.bytes / 1e6).toFixed(1)} MB` : "";
    if (was && !recording && s.ended) {  // the server ended it: the recording is complete
      offer(s.ended);
      info.textContent = `ended at ${WHY[s.ended.reason] || s.ended.reason}`;
    }
  }
  btn.addEventListener("click", async () => {
    if (!robot()) return;
    try {
      if (!recording) { await call("POST"); show({ recording: true, elapsed_s: 0, bytes: 0 }); }
      else {
        const done = await call("DELETE");
        show({ recording: false });
        offer(done);
      }
    } catch (e) { info.textContent = `recording: ${e.message}`; }
  });
  setInterval(async () => {
    if (!robot()) return;
    try {
      const r = await fetch(`/api/robots/${encodeURIComponent(robot())}/recording`);
      if (r.ok) show(await r.json());  // {recording: false} while none runs
    } catch (_) { /* the page's own badges report a lost server */ }
  }, 1000);
})();
