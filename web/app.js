// nullguard dashboard page: WebSocket frames -> uPlot traces, alert log, controls -> REST.
// The server decimates 1 kHz input to ~40 frames/s of [min, max, last] envelopes; the page
// keeps ~2 minutes of frames for scroll-back and redraws at most once per animation frame.
"use strict";

const COLORS = ["#4f8cff", "#ffa940", "#36cfc9"];
const BANDS = ["rgba(79,140,255,0.28)", "rgba(255,169,64,0.28)", "rgba(54,207,201,0.28)"];
const HISTORY_S = 130;
const params = new URLSearchParams(location.search);

const S = {
  cfg: null, robot: params.get("robot"), robots: [], ws: null,
  token: params.get("token") || localStorage.getItem("nullguard.token") || "",
  paused: false, windowS: 10, scrollFrac: 1, dirty: false, triggerAt: null,
  thresholdsFilled: false, simPaused: false, clickHint: true,
  rateWindow: [], alerts: [],
  data: null,
};
// counters for tests and the curious: frames received, alerts logged, chart redraws, and the
// time from the last "Inject" click to the first collision alert logged after it [ms]
window.ngStats = {
  frames: 0, alerts: 0, renders: 0, lastFrameT: null, injectToAlertMs: null, paused: false,
};
let injectClickedAt = null;

const $ = (id) => document.getElementById(id);

function emptyData() {
  const d = { x: [], score: [], thr: [] };
  for (let j = 0; j < 3; j++) {
    d[`tmax${j}`] = []; d[`tmin${j}`] = []; d[`nmax${j}`] = []; d[`nmin${j}`] = [];
    d[`rthp${j}`] = []; d[`rthm${j}`] = [];
  }
  return d;
}
S.data = emptyData();

// ---------------------------------------------------------------------------------- charts
function axisStyle() {
  return { stroke: "#8593a3", grid: { stroke: "#242b35", width: 1 }, ticks: { stroke: "#2a323d" } };
}
const clock = (u, splits) => {
  const fine = splits.length > 1 && splits[1] - splits[0] < 1;  // sub-second ticks
  return splits.map((v) => {
    const d = new Date(v * 1000);
    const hms = d.toLocaleTimeString([], { hour12: false });
    return fine ? `${hms}.${Math.floor(d.getMilliseconds() / 100)}` : hms;
  });
};

function makeChart(el, series, bands, extraHooks) {
  const opts = {
    width: el.clientWidth || 600, height: el.clientHeight || 150,
    legend: { show: false }, cursor: { drag: { x: false, y: false } },
    // a flat trace (e.g. no contact yet) gets ±1 around its value, not uPlot's 0..100
    scales: {
      x: { time: true },
      y: { range: (u, lo, hi) => (hi - lo < 1e-9 ? [lo - 1, hi + 1] : uPlot.rangeNum(lo, hi, 0.1, true)) },
    },
    axes: [{ ...axisStyle(), values: clock, size: 28, space: 80 }, { ...axisStyle(), size: 48 }],
    series: [{}, ...series], bands, hooks: extraHooks || {},
  };
  const u = new uPlot(opts, [[], ...series.map(() => [])], el);
  new ResizeObserver(() => u.setSize({ width: el.clientWidth, height: el.clientHeight })).observe(el);
  return u;
}

function envelopeSeries(prefix) {
  const out = [];
  for (let j = 0; j < 3; j++) {
    out.push({ label: `${prefix}${j + 1} max`, stroke: COLORS[j], width: 1.3 });
    out.push({ label: `${prefix}${j + 1} min`, stroke: BANDS[j].replace("0.28", "0.9"), width: 1 });
  }
  return out;
}
// envelopes are drawn as two lines per channel (max solid, min thinner); uPlot band fills
// left artifacts where frames arrive in bursts
const envBands = [];

function alertMarkers(u) {
  const ctx = u.ctx;
  const [x0, x1] = [u.scales.x.min, u.scales.x.max];
  ctx.save();
  for (const a of S.alerts) {
    if (a.stamp < x0 || a.stamp > x1) continue;
    const px = u.valToPos(a.stamp, "x", true);
    ctx.strokeStyle = a.level === "collision" ? (a.edge === "start" ? "#ff4d4f" : "#ff9c9e")
      : "#69b1ff";
    ctx.lineWidth = a.edge === "start" ? 2 : 1;
    ctx.setLineDash(a.edge === "start" ? [] : [3, 3]);
    ctx.beginPath();
    ctx.moveTo(px, u.bbox.top);
    ctx.lineTo(px, u.bbox.top + u.bbox.height);
    ctx.stroke();
  }
  ctx.restore();
}

const charts = {};
function buildCharts() {
  charts.tau = makeChart($("chart-tau"), envelopeSeries("τ"), envBands);
  const nSeries = envelopeSeries("N");
  for (let j = 0; j < 3; j++) {
    nSeries.push({ label: `+thr${j + 1}`, stroke: COLORS[j], width: 1, dash: [5, 4] });
    nSeries.push({ label: `-thr${j + 1}`, stroke: COLORS[j], width: 1, dash: [5, 4] });
  }
  charts.N = makeChart($("chart-N"), nSeries, envBands);
  charts.score = makeChart($("chart-score"), [
    { label: "score", stroke: "#e6e6e6", width: 1.4, fill: "rgba(230,230,230,0.06)" },
    { label: "threshold", stroke: "#ff4d4f", width: 1.5, dash: [6, 4] },
  ], [], { draw: [alertMarkers] });
  $("legend-tau").innerHTML = COLORS.map((c, j) => `<span title="joint ${j + 1}"><i style="background:${c}"></i>j${j + 1}</span>`).join("");
}

function windowSlice() {
  const x = S.data.x;
  if (!x.length) return [0, 0];
  const first = x[0], last = x[x.length - 1];
  const span = Math.max(last - first - S.windowS, 0);
  const end = S.paused ? first + S.windowS + span * S.scrollFrac : last;
  const start = end - S.windowS;
  let i0 = 0; while (i0 < x.length && x[i0] < start) i0++;
  let i1 = x.length; while (i1 > i0 && x[i1 - 1] > end) i1--;
  return [i0, i1];
}

function render() {
  const d = S.data;
  const [i0, i1] = windowSlice();
  const sl = (a) => a.slice(i0, i1);
  const x = sl(d.x);
  const tau = [x], nn = [x];
  for (let j = 0; j < 3; j++) { tau.push(sl(d[`tmax${j}`]), sl(d[`tmin${j}`])); nn.push(sl(d[`nmax${j}`]), sl(d[`nmin${j}`])); }
  for (let j = 0; j < 3; j++) nn.push(sl(d[`rthp${j}`]), sl(d[`rthm${j}`]));
  charts.tau.setData(tau);
  charts.N.setData(nn);
  charts.score.setData([x, sl(d.score), sl(d.thr)]);
  if (S.paused && d.x.length) {
    $("scroll-label").textContent = x.length ? `${fmtTime(x[0])} – ${fmtTime(x[x.length - 1])}` : "";
  }
  window.ngStats.renders++;
}

function loop() {
  if (S.dirty && !S.paused) { S.dirty = false; render(); }
  requestAnimationFrame(loop);
}

// ------------------------------------------------------------------------------ streaming
function pushFrame(f) {
  const d = S.data;
  if (f.t == null) return;
  if (d.x.length && f.t <= d.x[d.x.length - 1]) {
    // stamps went back: the robot restarted; start the traces over
    S.data = emptyData();
    S.rateWindow = [];
    return pushFrame(f);
  }
  d.x.push(f.t);
  const env = (arr, j, k) => (arr && arr[j] ? arr[j][k] : null);
  for (let j = 0; j < 3; j++) {
    d[`tmin${j}`].push(env(f.tau_ext, j, 0)); d[`tmax${j}`].push(env(f.tau_ext, j, 1));
    d[`nmin${j}`].push(env(f.N, j, 0)); d[`nmax${j}`].push(env(f.N, j, 1));
    const r = f.rows_threshold && f.rows_threshold[j] != null ? f.rows_threshold[j] : null;
    d[`rthp${j}`].push(r); d[`rthm${j}`].push(r == null ? null : -r);
  }
  S.lastRowsLen = (f.rows_threshold && f.rows_threshold.length) || (f.tau_ext && f.tau_ext.length) || 7;
  d.score.push(f.score ? f.score[1] : null);
  d.thr.push(f.threshold);
  const cap = Math.ceil(HISTORY_S * (S.cfg ? S.cfg.stream_rate_hz : 40));
  if (d.x.length > cap + 200) for (const k in d) d[k].splice(0, 200);
  S.dirty = true;
  if (S.triggerAt !== null && f.t >= S.triggerAt) {
    S.triggerAt = null;
    render();
    setPaused(true);
  }
  window.ngStats.frames++;
  window.ngStats.lastFrameT = f.t;

  // input rate from the stamps (robust to bursty delivery): samples over the last second
  S.rateWindow.push([f.t, f.samples]);
  while (S.rateWindow.length && S.rateWindow[0][0] <= f.t - 1) S.rateWindow.shift();
  const rate = S.rateWindow.reduce((a, b) => a + b[1], 0);
  setBadge("rate", `${rate} Hz`, rate > 0 ? "ok" : "bad");
  const cond = f.cond == null ? "–" : f.cond.toFixed(1);
  setBadge("cond", `cond ${cond} · null ${f.null_dim == null ? "–" : f.null_dim}`,
    f.cond != null && f.cond > 1e3 ? "bad" : "");
  if (f.latency && f.latency.e2e_s != null) S.lastE2e = f.latency.e2e_s;
  const a = f.active_alert;
  const alarm = $("alarm");
  if (a) {
    // the detector may not name the link; in simulation the ground truth does
    const truthLink = f.truth_collision && f.truth_collision.link;
    S.hitLink = a.link || truthLink || S.hitLink;
    const where = a.link ? ` · ${a.link}` : S.hitLink ? ` · ${S.hitLink} (sim truth)` : "";
    alarm.hidden = false;
    alarm.textContent = `COLLISION${where}${a.rule ? " · rule " + a.rule : ""}`;
  } else { alarm.hidden = true; S.hitLink = null; }
  if (!S.thresholdsFilled && (f.threshold != null || f.rows_threshold)) {
    if (f.threshold != null) $("thr-score").value = (+f.threshold).toFixed(2);
    if (f.rows_threshold && f.rows_threshold.length) $("thr-rows").value = (+f.rows_threshold[0]).toFixed(2);
    S.thresholdsFilled = true;
  }
}

function addAlerts(alerts) {
  const tbody = $("alert-log").querySelector("tbody");
  for (const a of alerts) {
    S.alerts.push(a);
    const tr = document.createElement("tr");
    tr.className = `${a.level} ${a.edge} fresh`;
    const cells = [fmtTime(a.stamp), a.level, a.edge, a.rule || "–",
      a.peak_score != null ? (+a.peak_score).toFixed(2) : "–", a.link || "–"];
    for (const c of cells) { const td = document.createElement("td"); td.textContent = c; tr.appendChild(td); }
    tbody.insertBefore(tr, tbody.firstChild);
    window.ngStats.alerts++;
    if (a.level === "collision" && a.edge === "start" && $("trigger").checked && !S.paused) {
      S.triggerAt = a.stamp + 2.0;  // freeze with the event inside the window
      $("trigger").checked = false;
    }
    if (injectClickedAt !== null && a.level === "collision" && a.edge === "start") {
      window.ngStats.injectToAlertMs = performance.now() - injectClickedAt;
      injectClickedAt = null;
    }
  }
  while (tbody.children.length > 300) tbody.removeChild(tbody.lastChild);
  if (S.alerts.length > 1000) S.alerts.splice(0, S.alerts.length - 1000);
  $("alert-count").textContent = String(window.ngStats.alerts);
  if (alerts.length) S.dirty = true;
}

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const q = S.robot ? `?robot=${encodeURIComponent(S.robot)}` : "";
  const ws = new WebSocket(`${proto}://${location.host}/ws${q}`);
  S.ws = ws;
  ws.onopen = () => setBadge("conn", "live", "ok");
  ws.onclose = () => { setBadge("conn", "reconnecting…", "bad"); setTimeout(connect, 1000); };
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "hello" || m.type === "meta") {
      updateRobots(m.robots, m.robot);
      if (m.status) updateStatus(m.status);
    } else if (m.type === "batch") {
      if (m.robot !== S.robot) updateRobots(S.robots, m.robot);
      if (m.alerts.length) addAlerts(m.alerts);
      if (m.frame) pushFrame(m.frame);
    }
  };
}

function updateRobots(robots, current) {
  S.robots = robots || [];
  const sel = $("robot-select");
  const have = Array.from(sel.options).map((o) => o.value).join(",");
  if (have !== S.robots.join(",")) {
    sel.innerHTML = S.robots.length ? "" : "<option value=''>waiting for robots…</option>";
    for (const r of S.robots) { const o = document.createElement("option"); o.value = o.textContent = r; sel.appendChild(o); }
  }
  if (current && current !== S.robot) { S.robot = current; loadRobot(); }
  if (S.robot) sel.value = S.robot;
}

function updateStatus(st) {
  const fmt = (s) => (s == null ? "–" : `${(s * 1e3).toFixed(2)} ms`);
  setBadge("latency", `p99 ${fmt(st.latency_p99_s)}`, st.lagging ? "bad" : "");
  const bad = (st.dropped || 0) + (st.invalid || 0) + (st.late || 0);
  setBadge("health", `${st.samples} samples · ${st.dropped} dropped · ${st.late} late`, bad ? "" : "ok");
}

function setBadge(id, text, cls) {
  const el = $(id);
  el.textContent = text;
  el.className = `badge ${cls || ""}`;
}

// -------------------------------------------------------------------------------- robots
async function loadRobot() {
  if (!S.robot) return;
  S.data = emptyData(); S.alerts = []; S.thresholdsFilled = false; S.dirty = true;
  $("alert-log").querySelector("tbody").innerHTML = "";
  $("csv-link").href = `/api/robots/${encodeURIComponent(S.robot)}/traces.csv?seconds=60`;
  try {
    const [info, hist] = await Promise.all([
      fetch(`/api/robots/${encodeURIComponent(S.robot)}`).then((r) => r.json()),
      fetch(`/api/robots/${encodeURIComponent(S.robot)}/alerts?limit=50`).then((r) => r.json()),
    ]);
    const links = info.links || [];
    const sel = $("inj-link");
    sel.innerHTML = "";
    for (const l of links) { const o = document.createElement("option"); o.value = o.textContent = l; sel.appendChild(o); }
    const pick = links.find((l) => /link_?3$/.test(l)) || links[Math.min(2, links.length - 1)];
    if (pick) sel.value = pick;
    if (Array.isArray(hist)) addAlerts(hist.filter((a) => !S.alerts.some((b) => b.n === a.n)));
  } catch (e) { toast(`could not load robot ${S.robot}: ${e}`, true); }
}

// ------------------------------------------------------------------------------ controls
async function command(verb, body) {
  if (!S.robot) { toast("no robot yet", true); return null; }
  const headers = { "Content-Type": "application/json" };
  if (S.token) headers.Authorization = `Bearer ${S.token}`;
  const r = await fetch(`/api/robots/${encodeURIComponent(S.robot)}/cmd/${verb}`,
    { method: "POST", headers, body: JSON.stringify(body) });
  if (r.status === 401) {
    const t = prompt("This dashboard needs its token for controls:");
    if (t) { S.token = t; localStorage.setItem("nullguard.token", t); return command(verb, body); }
  }
  const out = await r.json().catch(() => ({}));
  if (!r.ok) {
    const detail = Array.isArray(out.detail)
      ? out.detail.map((e) => `${e.loc.slice(1).join(".")}: ${e.msg}`).join("; ") : out.detail;
    toast(`${verb}: ${detail || r.status}`, true);
    return null;
  }
  toast(`${verb} → ${out.key}`, false);
  return out;
}

let toastTimer = null;
function toast(text, err) {
  const el = $("toast");
  el.textContent = text;
  el.className = `toast ${err ? "err" : "ok"}`;
  el.hidden = false;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => { el.hidden = true; }, err ? 6000 : 2500);
}

const num = (id) => parseFloat($(id).value);

function wireControls() {
  const mag = $("inj-mag"), dur = $("inj-dur"), err = $("err");
  mag.oninput = () => { $("inj-mag-out").textContent = `${mag.value} N`; };
  dur.oninput = () => { $("inj-dur-out").textContent = `${(+dur.value).toFixed(2)} s`; };
  err.oninput = () => { $("err-out").textContent = `${err.value} %`; };
  err.onchange = () => command("error", { percent: num("err") });
  $("inject-form").onsubmit = (ev) => {
    ev.preventDefault();
    injectClickedAt = performance.now();
    window.ngStats.injectToAlertMs = null;
    command("inject", {
      link: $("inj-link").value, shape: $("inj-shape").value,
      direction: [num("inj-dx"), num("inj-dy"), num("inj-dz")],
      point: [num("inj-px"), num("inj-py"), num("inj-pz")],
      magnitude: num("inj-mag"), duration: num("inj-dur"),
    });
  };
  $("wrench-btn").onclick = () => command("wrench", { wrench: [0, 1, 2, 3, 4, 5].map((i) => num(`w${i}`)) });
  $("thr-btn").onclick = () => {
    const body = {};
    if ($("thr-score").value) body.score = num("thr-score");
    if ($("thr-rows").value) {
      const n = (S.data && S.lastRowsLen) || 7;
      body.rows = Array(n).fill(num("thr-rows"));
    }
    command("thresholds", body);
  };
  $("scn-btn").onclick = () => command("scenario", { name: $("scn-name").value.trim(), loop: $("scn-loop").checked });
  $("pause-sim").onclick = async () => {
    const want = !S.simPaused;
    if (await command("pause", { paused: want })) {
      S.simPaused = want;
      $("pause-sim").textContent = want ? "Resume sim" : "Pause sim";
      $("pause-sim").classList.toggle("active", want);
    }
  };
  $("reset-sim").onclick = () => command("reset", {});
  $("clear-latch").onclick = () => command("clear", {});
  $("pause-view").onclick = () => setPaused(!S.paused);
  $("scroll-range").oninput = () => { S.scrollFrac = $("scroll-range").value / 1000; render(); };
  $("window-select").onchange = () => { S.windowS = +$("window-select").value; render(); };
  $("robot-select").onchange = () => {
    const r = $("robot-select").value;
    if (!r || r === S.robot) return;
    S.robot = r;
    S.ws && S.ws.readyState === 1 && S.ws.send(JSON.stringify({ type: "select", robot: r }));
    loadRobot();
    fetch("/api/scene", { method: "PUT", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ robot: r }) });
  };
}

function setPaused(paused) {
  S.paused = paused;
  window.ngStats.paused = paused;
  $("pause-view").textContent = paused ? "Live" : "Pause view";
  $("pause-view").classList.toggle("active", paused);
  $("scrollback").hidden = !paused;
  S.scrollFrac = 1; $("scroll-range").value = 1000;
  render();
}

function fmtTime(stamp) {
  const d = new Date(stamp * 1000);
  return d.toLocaleTimeString([], { hour12: false }) + "." + String(d.getMilliseconds()).padStart(3, "0");
}

// -------------------------------------------------------------------------- detectability
async function pollDetectability() {
  if (S.robot && !document.hidden) {
    try {
      const r = await fetch(`/api/robots/${encodeURIComponent(S.robot)}/detectability`);
      if (r.ok) showDetectability(await r.json());
    } catch (e) { /* next time */ }
  }
  setTimeout(pollDetectability, 1000);
}

function showDetectability(d) {
  const force = num("inj-mag") || 50;
  $("det-unit").textContent = `[Nm for ${force} N]`;
  const gains = d.gains_nm_per_n;
  const top = Math.max(1e-9, ...gains.flat());
  const tbody = $("det-table").querySelector("tbody");
  tbody.innerHTML = "";
  d.links.forEach((link, i) => {
    const tr = document.createElement("tr");
    const name = document.createElement("td");
    name.textContent = link.replace(/^.*?link_?/, "link ");
    name.title = link;
    tr.appendChild(name);
    for (const g of gains[i]) {
      const td = document.createElement("td");
      td.textContent = (g * force).toFixed(2);
      const a = Math.min(1, g / top);
      td.style.background = `rgba(60, 200, 120, ${(0.08 + 0.6 * a).toFixed(2)})`;
      tr.appendChild(td);
    }
    tbody.appendChild(tr);
  });
}

// --------------------------------------------------------------------------------- start
async function main() {
  S.cfg = await fetch("/api/config").then((r) => r.json());
  const frame = $("viser-frame");
  if (S.cfg.viser_port) {
    // ?dpr=0.5 on this page renders the 3D view at a fixed, lower resolution (weak machines)
    const dpr = params.get("dpr") ? `&fixedDpr=${encodeURIComponent(params.get("dpr"))}` : "";
    frame.src = `${location.protocol}//${location.hostname}:${S.cfg.viser_port}/?hideViserLogo&darkMode${dpr}`;
  } else { frame.hidden = true; $("viser-off").hidden = false; }
  $("click-hint").hidden = !S.cfg.click_to_push;
  $("auth-hint").textContent = S.cfg.auth_required ? "token required" : "loopback: no token needed";
  buildCharts();
  wireControls();
  connect();
  pollDetectability();
  pollMonitored();
  requestAnimationFrame(loop);
}

// "not monitored" is a state (server/monitoring.py): a red banner while no detector watches
async function pollMonitored() {
  try {
    if (S.robot) {
      const r = await fetch(`/api/robots/${encodeURIComponent(S.robot)}/status`);
      if (r.ok) {
        const st = await r.json();
        $("not-monitored").hidden = st.monitored;
        $("not-monitored-why").textContent = st.monitored ? "" : `${S.robot}: ${st.monitor_reason}`;
      }
    }
  } catch (e) { /* the connection badge shows a lost server */ }
  setTimeout(pollMonitored, 250);
}
main();
