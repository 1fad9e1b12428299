// nullguard dashboard page: WebSocket frames -> uPlot traces, history views, events, controls.
//
// Live: the server decimates 1 kHz input to ~40 frames/s of [min, max, last] envelopes; the
// page keeps the last LIVE_S of them (seeded from /history at load) and redraws at most once
// per animation frame, drawing only the window on screen (uPlot's x scale; no copies).
// History: freezing, dragging on a chart (uPlot's zoom, cursor-synced over every chart) or on
// the overview strip, the ◀ ▶ buttons or clicking an event fetch that span's envelopes from
// /api/robots/<id>/history at screen resolution (full rate where the server still has it).
// Latency: every frame carries its stage times; the page adds receipt and draw times, shows
// p50 / p99 per stage and reports them to the server (/api/stream/stats).
"use strict";

const LIVE_S = 130;          // seconds of live frames kept in the page
const OVERVIEW_S = 660;      // the overview strip's span (the server keeps ≥ 10 min)
const LAT_FRAMES = 400;      // frames in the latency window (~10 s at 40 frames/s)
const DRILL_S = 4;           // span shown around an event that was clicked
const TARGET_MS = 100;       // stamp → screen target (p99)
const BADGE_MS = 200;        // the header's rate and cond badges change at most this often
const params0 = new URLSearchParams(location.search);
const NO_CHARTS = params0.has("nocharts");  // benchmarks: the page without chart redraws
const BANDS = params0.has("bands");  // fill between min and max (costs a third path per row)
// Live redraws per second at most (?fps=N; 0 = at the first animation frame after each
// stream frame, which saves up to 33 ms of wait but kept the renderer so busy on the 2-core
// machine that Playwright's input events timed out in the fresh-clone CI run)
const MAX_FPS = params0.has("fps") ? +params0.get("fps") : 30;
const params = new URLSearchParams(location.search);

const S = {
  cfg: null, robot: params.get("robot"), robots: [], ws: null,
  token: params.get("token") || localStorage.getItem("nullguard.token") || "",
  n: 0, hidden: new Set(), windowS: 10, dirty: false, triggerAt: null, auditN: 0,
  view: null,                 // null: live; else {start, end, data, source}
  live: null,                 // store of live frames
  alerts: [], truth: [], span: null, overview: null, info: null,
  thresholdsFilled: false, simPaused: false, rateWindow: [],
  pendingLat: [], lat: [], drawnAt: null, rafLast: null, rafGaps: [], renderMs: [],
};
// counters for tests and the curious
window.ngStats = {
  frames: 0, alerts: 0, renders: 0, lastFrameT: null, injectToAlertMs: null, paused: false,
  joints: 0, viewFetches: 0, markers: 0, latency: null, longestFrameGapMs: 0,
};
let injectClickedAt = null;

const $ = (id) => document.getElementById(id);
const nowS = () => (performance.timeOrigin + performance.now()) / 1000;

// ------------------------------------------------------------------------------- colors
const BASE_COLORS = ["#4f8cff", "#ffa940", "#36cfc9", "#f759ab", "#95de64", "#b37feb", "#ffd666",
  "#ff7a45", "#5cdbd3", "#adc6ff"];
const color = (j) => BASE_COLORS[j % BASE_COLORS.length];
const alpha = (hex, a) => {
  const v = parseInt(hex.slice(1), 16);
  return `rgba(${v >> 16}, ${(v >> 8) & 255}, ${v & 255}, ${a})`;
};

// -------------------------------------------------------------------------------- stores
// Columnar arrays, one per uPlot series; charts hold references to them (no copies).
function makeStore(n) {
  const cols = () => Array.from({ length: n }, () => []);
  return { n, x: [], tmax: cols(), tmin: cols(), nmax: cols(), nmin: cols(), rthp: cols(),
    rthm: cols(), score: [], thr: [], seq: [], seqThr: [], hasSeq: false };
}

function trimStore(d, cap) {
  const extra = d.x.length - cap;
  if (extra < 200) return;
  for (const k of ["x", "score", "thr", "seq", "seqThr"]) d[k].splice(0, extra);
  for (const k of ["tmax", "tmin", "nmax", "nmin", "rthp", "rthm"]) for (const a of d[k]) a.splice(0, extra);
}

const env = (arr, j, k) => (arr && arr[j] ? arr[j][k] : null);

function pushFrameToStore(d, f) {
  d.x.push(f.t);
  for (let j = 0; j < d.n; j++) {
    d.tmin[j].push(env(f.tau_ext, j, 0)); d.tmax[j].push(env(f.tau_ext, j, 1));
    d.nmin[j].push(env(f.N, j, 0)); d.nmax[j].push(env(f.N, j, 1));
    const r = f.rows_threshold && f.rows_threshold[j] != null ? f.rows_threshold[j] : null;
    d.rthp[j].push(r); d.rthm[j].push(r == null ? null : -r);
  }
  d.score.push(f.score ? f.score[1] : null);
  d.thr.push(f.threshold);
  const seq = f.sequential ? f.sequential[1] : null;
  if (seq != null) d.hasSeq = true;
  d.seq.push(seq);
  d.seqThr.push(f.sequential_threshold == null ? null : f.sequential_threshold);
}

// The thresholds in force at each stamp, from the server's list of changes [[stamp, thr]].
function thresholdAt(changes, t, i0) {
  let i = i0;
  while (i + 1 < changes.length && changes[i + 1][0] <= t) i++;
  return i;
}

// A /history answer as a store (bins: min / max of each column).
function storeFromHistory(h, n) {
  const d = makeStore(n);
  const lo = h.min, hi = h.max, th = h.thresholds || [];
  let ti = 0;
  h.t.forEach((t, i) => {
    d.x.push(t);
    for (let j = 0; j < n; j++) {
      d.tmin[j].push(lo[`tau_ext_${j + 1}`][i]); d.tmax[j].push(hi[`tau_ext_${j + 1}`][i]);
      d.nmin[j].push(lo[`N_${j + 1}`][i]); d.nmax[j].push(hi[`N_${j + 1}`][i]);
    }
    ti = thresholdAt(th, t, ti);
    const thr = th.length && th[ti][0] <= t ? th[ti][1] : null;
    for (let j = 0; j < n; j++) {
      const r = thr && thr.rows && thr.rows[j] != null ? thr.rows[j] : null;
      d.rthp[j].push(r); d.rthm[j].push(r == null ? null : -r);
    }
    d.score.push(hi.score[i]);
    d.thr.push(hi.threshold[i]);
    const seq = hi.sequential ? hi.sequential[i] : null;
    if (seq != null) d.hasSeq = true;
    d.seq.push(seq);
    d.seqThr.push(thr && thr.sequential != null ? thr.sequential : null);
  });
  return d;
}

function jointCount(h) {
  let n = 0;
  while (h.min && h.min[`tau_ext_${n + 1}`]) n++;
  return n;
}

// ---------------------------------------------------------------------------------- charts
function axisStyle() {
  return { stroke: "#8593a3", grid: { stroke: "#242b35", width: 1 }, ticks: { stroke: "#2a323d" } };
}
// hh:mm:ss in the browser's locale, 00-23 h (hour12: false gave "24:05:09" after midnight).
// One formatter for the page: toLocaleTimeString with options builds a new one per call, and
// the axes' tick labels made that a fifth of a redraw.
const HMS = new Intl.DateTimeFormat([], { hour: "2-digit", minute: "2-digit", second: "2-digit",
  hourCycle: "h23" });
// Wall-clock tick labels; nothing at all while a chart holds no data (never "00:00:00").
const clock = (u, splits) => {
  if (!u.data[0] || !u.data[0].length) return splits.map(() => "");
  const fine = splits.length > 1 && splits[1] - splits[0] < 1;  // sub-second ticks
  return splits.map((v) => {
    const d = new Date(v * 1000);
    const hms = HMS.format(d);
    return fine ? `${hms}.${String(d.getMilliseconds()).padStart(3, "0").slice(0, 2)}` : hms;
  });
};
const yRange = (u, lo, hi) => (lo == null || hi == null ? [-1, 1]
  : hi - lo < 1e-9 ? [lo - 1, hi + 1] : uPlot.rangeNum(lo, hi, 0.1, true));

const charts = {};
window.ngCharts = charts;  // for tests: the uPlot instances
const SYNC = "ng-detail";

function makeChart(el, series, bands, hooks, opts = {}) {
  const u = new uPlot({
    width: el.clientWidth || 400, height: el.clientHeight || 100,
    legend: { show: false },
    cursor: opts.cursor || {
      sync: { key: SYNC }, drag: { x: true, y: false, setScale: false }, points: { show: false },
    },
    scales: { x: { time: true, auto: false }, y: { range: yRange } },
    axes: [{ ...axisStyle(), values: clock, size: 22, space: 70 }, { ...axisStyle(), size: 44 }],
    series: [{}, ...series], bands, hooks,
  }, [[], ...series.map(() => [])], el);
  new ResizeObserver(() => u.setSize({ width: el.clientWidth, height: el.clientHeight })).observe(el);
  return u;
}

function drawEvents(u) {
  const ctx = u.ctx, { left, top, width, height } = u.bbox;
  const x0 = u.scales.x.min, x1 = u.scales.x.max;
  if (x0 == null || x1 == null) return;
  ctx.save();
  ctx.beginPath(); ctx.rect(left, top, width, height); ctx.clip();
  ctx.fillStyle = "rgba(255, 150, 0, 0.16)";
  let windows = 0;
  for (const w of S.truth) {
    const end = w.end == null ? x1 : w.end;
    if (end < x0 || w.start > x1) continue;
    windows++;
    const a = u.valToPos(w.start, "x", true), b = u.valToPos(end, "x", true);
    ctx.fillRect(a, top, Math.max(b - a, 2), height);
  }
  let drawn = 0;
  for (const a of S.alerts) {
    if (a.stamp < x0 || a.stamp > x1) continue;
    drawn++;
    const px = u.valToPos(a.stamp, "x", true);
    ctx.strokeStyle = a.level === "collision" ? (a.edge === "start" ? "#ff4d4f" : "#ff9c9e") : "#69b1ff";
    ctx.lineWidth = a.edge === "start" ? 2 : 1;
    ctx.setLineDash(a.edge === "start" ? [] : [3, 3]);
    ctx.beginPath(); ctx.moveTo(px, top); ctx.lineTo(px, top + height); ctx.stroke();
  }
  if (u === charts.score) { window.ngStats.markers = drawn; window.ngStats.truthInView = windows; }
  if (u === charts.overview) {  // the span on screen
    const v = currentSpan();
    if (v) {
      const a = u.valToPos(v[0], "x", true), b = u.valToPos(v[1], "x", true);
      ctx.fillStyle = "rgba(79, 140, 255, 0.18)"; ctx.fillRect(a, top, Math.max(b - a, 2), height);
      ctx.strokeStyle = "#4f8cff"; ctx.lineWidth = 1; ctx.setLineDash([]);
      ctx.strokeRect(a, top, Math.max(b - a, 2), height);
    }
  }
  ctx.restore();
}

// a drag on a chart selects a span: zoom into it (fetched at screen resolution)
function onSelect(u) {
  if (u.select.width < 3) return;
  const a = u.posToVal(u.select.left, "x"), b = u.posToVal(u.select.left + u.select.width, "x");
  for (const c of Object.values(charts)) c.setSelect({ left: 0, width: 0, top: 0, height: 0 }, false);
  showSpan(a, b);
}

function onCursor(u) {
  if (u !== charts.tau) return;
  const left = u.cursor.left;
  const t = left != null && left >= 0 && u.data[0].length ? u.posToVal(left, "x") : null;
  window.ngStats.cursorT = t;
  $("cursor-label").textContent = t == null ? "" : `cursor ${fmtTime(t)}`;
}

function envelopeSeries(prefix, n) {
  const series = [], bands = [];
  for (let j = 0; j < n; j++) {
    series.push({ label: `${prefix}${j + 1} max`, stroke: color(j), width: 1 });
    series.push({ label: `${prefix}${j + 1} min`, stroke: alpha(color(j), 0.75), width: 1 });
    if (BANDS) bands.push({ series: [1 + 2 * j, 2 + 2 * j], fill: alpha(color(j), 0.22) });
  }
  return { series, bands };
}

function buildCharts(n) {
  for (const c of Object.values(charts)) c.destroy();
  for (const k of Object.keys(charts)) delete charts[k];
  const hooks = { draw: [drawEvents], setSelect: [onSelect], setCursor: [onCursor] };
  const tau = envelopeSeries("τ", n);
  charts.tau = makeChart($("chart-tau"), tau.series, tau.bands, hooks);
  const N = envelopeSeries("N", n);
  for (let j = 0; j < n; j++) {
    N.series.push({ label: `+thr${j + 1}`, stroke: color(j), width: 1, dash: [5, 4] });
    N.series.push({ label: `-thr${j + 1}`, stroke: color(j), width: 1, dash: [5, 4] });
  }
  charts.N = makeChart($("chart-N"), N.series, N.bands, hooks);
  charts.score = makeChart($("chart-score"), [
    { label: "score", stroke: "#e6e6e6", width: 1.3, fill: "rgba(230,230,230,0.06)" },
    { label: "threshold", stroke: "#ff4d4f", width: 1.4, dash: [6, 4] },
  ], [], hooks);
  charts.seq = makeChart($("chart-seq"), [
    { label: "sequential", stroke: "#b37feb", width: 1.3 },
    { label: "threshold", stroke: "#ff4d4f", width: 1.4, dash: [6, 4] },
  ], [], hooks);
  charts.overview = makeChart($("chart-overview"), [
    { label: "score", stroke: "#cfd6de", width: 1 },
    { label: "threshold", stroke: "#ff4d4f", width: 1, dash: [4, 3] },
  ], [], { draw: [drawEvents], setSelect: [onSelect] },
  { cursor: { drag: { x: true, y: false, setScale: false }, points: { show: false }, y: false } });
  for (const c of [charts.tau, charts.N, charts.score, charts.seq]) {
    c.over.addEventListener("dblclick", () => {  // zoom out 3x around the middle
      const [a, b] = currentSpan() || [0, 0];
      const mid = (a + b) / 2, half = 1.5 * (b - a);
      showSpan(mid - half, mid + half);
    });
  }
  S.n = n;
  window.ngStats.joints = n;
  buildJointToggles(n);
  applyJointVisibility();
}

function buildJointToggles(n) {
  const box = $("joint-toggles");
  box.innerHTML = "";
  for (let j = 0; j < n; j++) {
    const chip = document.createElement("span");
    chip.className = `joint-chip${S.hidden.has(j) ? " off" : ""}`;
    chip.dataset.joint = String(j);
    chip.title = `joint ${j + 1}: show / hide its τ_ext, N and threshold rows`;
    chip.innerHTML = `<i style="background:${color(j)}"></i>${j + 1}`;
    chip.onclick = () => {
      if (S.hidden.has(j)) S.hidden.delete(j); else S.hidden.add(j);
      chip.classList.toggle("off", S.hidden.has(j));
      applyJointVisibility();
    };
    box.appendChild(chip);
  }
}

function applyJointVisibility() {
  const n = S.n;
  for (let j = 0; j < n; j++) {
    const show = !S.hidden.has(j);
    for (const k of [1 + 2 * j, 2 + 2 * j]) {
      charts.tau.setSeries(k, { show }, false);
      charts.N.setSeries(k, { show }, false);
    }
    charts.N.setSeries(1 + 2 * n + 2 * j, { show }, false);
    charts.N.setSeries(2 + 2 * n + 2 * j, { show }, false);
  }
}

// First index whose stamp is >= t (x ascending).
function lowerBound(x, t) {
  let lo = 0, hi = x.length;
  while (lo < hi) { const mid = (lo + hi) >> 1; if (x[mid] < t) lo = mid + 1; else hi = mid; }
  return lo;
}

// A piecewise-constant series (a threshold) over the span shown: its values where the span
// starts and ends and on both sides of each change, `undefined` elsewhere. uPlot joins a line
// over undefined (null stays a gap), so a threshold row is a few segments instead of one per
// frame: the 2n dashed rows of the N chart took a fifth of each redraw.
function steps(ys, i0, i1) {
  const out = new Array(ys.length);  // holes: read as undefined
  for (let i = i0; i <= i1; i++) {
    if (i === i0 || i === i1 || ys[i] !== ys[i - 1] || ys[i] !== ys[i + 1]) out[i] = ys[i];
  }
  return out;
}

function chartData(d, span) {
  const tau = [d.x], nn = [d.x], last = d.x.length - 1;
  const i0 = Math.max(lowerBound(d.x, span[0]) - 1, 0);
  const i1 = Math.min(lowerBound(d.x, span[1]), last);
  // (window.ngFullThresholds: every frame's value, as before; bench_browser's A/B)
  const st = (ys) => (window.ngFullThresholds ? ys : steps(ys, i0, i1));  // (no frame: i1 < i0)
  for (let j = 0; j < d.n; j++) { tau.push(d.tmax[j], d.tmin[j]); nn.push(d.nmax[j], d.nmin[j]); }
  for (let j = 0; j < d.n; j++) nn.push(st(d.rthp[j]), st(d.rthm[j]));
  return { tau, N: nn, score: [d.x, d.score, st(d.thr)], seq: [d.x, d.seq, st(d.seqThr)] };
}

function currentSpan() {
  if (S.view) return [S.view.start, S.view.end];
  const x = S.live && S.live.x;
  if (!x || !x.length) return null;
  const last = x[x.length - 1];
  return [last - S.windowS, last];
}

function render() {
  const d = S.view ? S.view.data : S.live;
  const span = currentSpan();
  if (!d || !span || !S.n || d.n !== S.n || NO_CHARTS) return;
  const t0 = performance.now();
  const cd = chartData(d, span);
  $("seq-block").hidden = !d.hasSeq;
  for (const k of ["tau", "N", "score", "seq"]) {
    if (k === "seq" && !d.hasSeq) continue;
    const u = charts[k];
    u.batch(() => { u.setData(cd[k], false); u.setScale("x", { min: span[0], max: span[1] }); });
  }
  if (S.view || t0 - (S.overviewDrawn || 0) > 500) {  // the span marker moves slowly
    S.overviewDrawn = t0;
    charts.overview.redraw(false, false);
  }
  S.renderMs.push(performance.now() - t0);
  if (S.renderMs.length > LAT_FRAMES) S.renderMs.shift();
  window.ngStats.renders++;
  updateViewLabel();
}

function loop(ts) {
  if (S.rafLast != null) {
    S.rafGaps.push(ts - S.rafLast);
    if (S.rafGaps.length > LAT_FRAMES) S.rafGaps.shift();
    // the longest time the page showed no new frame (a browser whose compositor stalls)
    window.ngStats.longestFrameGapMs = Math.max(window.ngStats.longestFrameGapMs, ts - S.rafLast);
  }
  S.rafLast = ts;
  // frames drawn in the previous animation frame are on screen now
  if (S.drawnAt != null) { finishLatency(nowS()); S.drawnAt = null; }
  if (S.dirty && !S.view && (!MAX_FPS || ts - (S.renderedAt || 0) >= 1000 / MAX_FPS - 2)) {
    S.dirty = false;
    S.renderedAt = ts;
    render();
    S.drawnAt = nowS();
  }
  requestAnimationFrame(loop);
}

// ------------------------------------------------------------------------------- history
let spanSeq = 0;
async function showSpan(start, end) {
  if (!S.robot || !(end > start)) return;
  const my = ++spanSeq;
  const points = Math.max(200, Math.round(2 * (charts.tau ? charts.tau.bbox.width / devicePixelRatio : 600)));
  setFrozen(true, { start, end, data: S.view ? S.view.data : S.live, source: "…" });
  const q = `start=${start}&end=${end}&points=${points}`;
  try {
    const r = await fetch(`/api/robots/${encodeURIComponent(S.robot)}/history?${q}`);
    if (!r.ok) throw new Error(`${r.status}`);
    const h = await r.json();
    if (my !== spanSeq || !S.view) return;  // a newer request or back to live
    const n = jointCount(h);
    if (n && n !== S.n) buildCharts(n);
    S.view = { start, end, data: storeFromHistory(h, n || S.n), source: h.source, res: h.resolution_s };
    mergeEvents(h);
    window.ngStats.viewFetches++;
    render();
  } catch (e) { toast(`history: ${e}`, true); }
}

function mergeEvents(h) {
  if (h.truth_windows) {
    const byKey = new Map(S.truth.map((w) => [`${w.id}@${w.start}`, w]));
    for (const w of h.truth_windows) byKey.set(`${w.id}@${w.start}`, w);
    S.truth = [...byKey.values()].sort((a, b) => a.start - b.start).slice(-500);
  }
  if (h.alerts) addAlerts(h.alerts.filter((a) => !S.alerts.some((b) => b.n === a.n)), true);
}

async function refreshOverview() {
  if (S.robot && !document.hidden && charts.overview) {
    try {
      const points = Math.max(200, Math.round(charts.overview.bbox.width / devicePixelRatio));
      const r = await fetch(`/api/robots/${encodeURIComponent(S.robot)}/history?seconds=${OVERVIEW_S}&points=${points}`);
      if (r.ok) {
        const h = await r.json();
        S.span = h.span;
        mergeEvents(h);
        const u = charts.overview;
        u.batch(() => {
          u.setData([h.t, h.max.score, h.max.threshold], false);
          u.setScale("x", { min: Math.max(h.span[0], h.span[1] - OVERVIEW_S), max: h.span[1] });
        });
        const back = h.span[1] - h.span[0];
        $("history-label").textContent = `${fmtDuration(back)} kept · drag to look back`;
      }
    } catch (e) { /* next time */ }
  }
  setTimeout(refreshOverview, 2000);
}

function setFrozen(frozen, view) {
  S.view = frozen ? (view || { start: currentSpan()[0], end: currentSpan()[1], data: S.live }) : null;
  window.ngStats.paused = frozen;
  $("pause-view").textContent = frozen ? "Live" : "Freeze";
  $("pause-view").classList.toggle("active", frozen);
  S.pendingLat = [];
  if (!frozen) { S.dirty = true; document.querySelectorAll("#alert-log tr.selected").forEach((r) => r.classList.remove("selected")); }
  render();
}

function updateViewLabel() {
  const span = currentSpan();
  const el = $("view-label");
  if (!S.view) {
    setText(el, `live · last ${fmtDuration(S.windowS)}`, "muted");
  } else {
    const res = S.view.res != null ? ` · ${S.view.source === "raw" ? "full rate" : `${(S.view.res * 1e3).toFixed(0)} ms bins`}` : "";
    setText(el, `frozen · ${fmtTime(S.view.start)} – ${fmtTime(S.view.end)}${res}`, "frozen");
  }
  if (span && S.robot) {
    const href = `/api/robots/${encodeURIComponent(S.robot)}/history.csv?start=${span[0]}&end=${span[1]}`;
    const csv = $("csv-link");
    if (csv.getAttribute("href") !== href) csv.setAttribute("href", href);
  }
}

// ------------------------------------------------------------------------------ streaming
function pushFrame(f) {
  if (f.t == null) return;
  const n = (f.tau_ext || []).length;
  if (!S.live || S.live.n !== n) { S.live = makeStore(n); if (n !== S.n) buildCharts(n); }
  const d = S.live;
  if (d.x.length && f.t <= d.x[d.x.length - 1]) {
    if (f.t < d.x[d.x.length - 1] - 1) {  // stamps went back: the robot restarted
      S.live = makeStore(n); S.rateWindow = [];
      return pushFrame(f);
    }
    return;  // already seeded from the history
  }
  pushFrameToStore(d, f);
  trimStore(d, Math.ceil(LIVE_S * (S.cfg ? S.cfg.stream_rate_hz : 40)));
  S.dirty = true;
  if (!S.view) S.pendingLat.push(f);
  if (S.triggerAt !== null && f.t >= S.triggerAt) {
    S.triggerAt = null;
    setFrozen(true);
  }
  window.ngStats.frames++;
  window.ngStats.lastFrameT = f.t;

  // input rate from the stamps (robust to bursty delivery) and the server's running count of
  // samples (robust to frames this page never got): samples per second over the last second
  const lastCount = S.rateWindow.length ? S.rateWindow[S.rateWindow.length - 1][1] : 0;
  if (f.samples_total < lastCount) S.rateWindow = [];  // another robot, or a restarted server
  S.rateWindow.push([f.t, f.samples_total]);
  while (S.rateWindow.length > 2 && S.rateWindow[1][0] <= f.t - 1) S.rateWindow.shift();
  const now = performance.now();
  if (!(now - (S.badgesAt || 0) < BADGE_MS)) {  // numbers a person reads: 5 times a second
    S.badgesAt = now;
    const [t0, n0] = S.rateWindow[0];
    if (f.t > t0) {  // (one frame so far: no span to count over yet)
      const rate = Math.round((f.samples_total - n0) / (f.t - t0));
      setBadge("rate", `${rate} Hz`, rate > 0 ? "ok" : "bad");
    }
    const cond = f.cond == null ? "–" : f.cond.toFixed(1);
    setBadge("cond", `${cond} · null ${f.null_dim == null ? "–" : f.null_dim}`,
      f.cond != null && f.cond > 1e3 ? "bad" : "", "cond");
  }
  const a = f.active_alert;
  const alarm = $("alarm");
  if (a) {
    // the detector may not name the link; in simulation the ground truth does
    const truthLink = f.truth_collision && f.truth_collision.link;
    S.hitLink = a.link || truthLink || S.hitLink;
    const link = a.link || S.hitLink;
    if (alarm.hidden) alarm.hidden = false;
    // one line in the header; the title says where the link comes from and the rule
    setText(alarm, `COLLISION${link ? " · " + link : ""}`);
    const title = `collision latched${link ? ` on ${link}` : ""}${a.link ? "" : link ?
      " (the simulator's ground truth: the detector names no link)" : ""}${a.rule ?
      `, rule ${a.rule}` : ""}; Clear latch (Events) releases it`;
    if (alarm.title !== title) alarm.title = title;
  } else {
    if (!alarm.hidden) alarm.hidden = true;
    S.hitLink = null;
  }
  if (!S.thresholdsFilled && (f.threshold != null || f.rows_threshold)) {
    if (f.threshold != null) $("thr-score").value = (+f.threshold).toFixed(2);
    if (f.rows_threshold && f.rows_threshold.length) $("thr-rows").value = (+f.rows_threshold[0]).toFixed(2);
    S.thresholdsFilled = true;
  }
}

// ------------------------------------------------------------------------------- latency
// Per frame drawn: the newest sample's stages (stamp → detector publish → dashboard receipt →
// frame built → page receipt → on screen) and the total from the frame's oldest sample.
function finishLatency(drawn) {
  for (const f of S.pendingLat) {
    const l = f.lat || {}, recvPage = f._recv;
    const row = {
      sim_to_detector: l.e2e,
      detector_to_dashboard: l.recv != null && l.e2e != null ? l.recv - f.t - l.e2e : null,
      dashboard_hold: l.sent != null && l.recv != null ? l.sent - l.recv : null,
      dashboard_to_browser: l.sent != null ? recvPage - l.sent : null,
      browser_draw: drawn - recvPage,
      newest_to_screen: drawn - f.t,
      total: drawn - (f.t0 != null ? f.t0 : f.t),
    };
    S.lat.push(row);
  }
  S.pendingLat = [];
  if (S.lat.length > LAT_FRAMES) S.lat.splice(0, S.lat.length - LAT_FRAMES);
}

const STAGE_LABELS = [
  ["sim_to_detector", "sim→detector"], ["detector_to_dashboard", "detector→dashboard"],
  ["dashboard_hold", "dashboard (decimation)"], ["dashboard_to_browser", "dashboard→browser"],
  ["browser_draw", "browser draw"], ["total", "stamp→screen"],
];

function pct(values, p) {
  const v = values.filter((x) => x != null && Number.isFinite(x)).sort((a, b) => a - b);
  if (!v.length) return null;
  return v[Math.min(v.length - 1, Math.floor(p * v.length))];
}

function latencySummary() {
  const out = {};
  for (const [key] of STAGE_LABELS.concat([["newest_to_screen"]])) {
    const vals = S.lat.map((r) => r[key]);
    const p50 = pct(vals, 0.5), p99 = pct(vals, 0.99);
    out[key] = { p50_ms: p50 == null ? null : +(p50 * 1e3).toFixed(2), p99_ms: p99 == null ? null : +(p99 * 1e3).toFixed(2) };
  }
  const gap99 = pct(S.rafGaps, 0.99), r99 = pct(S.renderMs, 0.99);
  out.frame_interval = { p50_ms: pct(S.rafGaps, 0.5), p99_ms: gap99 };
  out.render_script = { p50_ms: pct(S.renderMs, 0.5), p99_ms: r99 };
  return out;
}

function showLatency() {
  if (S.lat.length) {
    const sum = latencySummary();
    window.ngStats.latency = sum;
    const fmt = (x) => (x == null ? "–" : x < 10 ? x.toFixed(1) : x.toFixed(0));
    $("latency-strip").innerHTML = STAGE_LABELS.map(([k, label]) => {
      const s = sum[k];
      const bad = k === "total" && s.p99_ms != null && s.p99_ms > TARGET_MS;
      return `<span class="${bad ? "bad" : ""}" data-stage="${k}">${label} <b>${fmt(s.p50_ms)} / ${fmt(s.p99_ms)}</b></span>`;
    }).join("") + `<span>ms p50 / p99 · frame gap p99 <b>${fmt(sum.frame_interval.p99_ms)}</b></span>`;
    const tot = sum.total.p99_ms;
    // over the target with the 3D view drawn on the CPU: say so (bench_browser: on the 2-core
    // machine Viser's view in SwiftShader takes most of a core uncapped, a third at 5 frames/s)
    if (tot != null && tot > TARGET_MS && S.softwareGL && !$("viser-frame").hidden) {
      $("latency-strip").innerHTML += `<span class="bad" id="latency-hint" title="${S.softwareGL}">`
        + `software WebGL: the 3D view draws on the CPU here (at most ${S.viewFps || "∞"} `
        + "frames/s untouched); <a href=\"?fps3d=2\">?fps3d=2</a> draws fewer, "
        + "<a href=\"?no3d\">?no3d</a> opens this page without it</span>";
    }
    setBadge("latency", `${fmt(tot)} ms`, tot == null ? "" : tot > TARGET_MS ? "bad" : "ok",
      "stamp→screen p99");
    if (S.ws && S.ws.readyState === 1) {
      S.ws.send(JSON.stringify({ type: "latency", stages: sum, frames: S.lat.length }));
    }
  }
  setTimeout(showLatency, 1000);
}

// -------------------------------------------------------------------------------- events
function addAlerts(alerts, fromHistory) {
  const tbody = $("alert-log").querySelector("tbody");
  for (const a of alerts) {
    S.alerts.push(a);
    const tr = document.createElement("tr");
    tr.className = `${a.level} ${a.edge}${fromHistory ? "" : " fresh"}`;
    tr.dataset.kind = "alert";
    tr.dataset.stamp = String(a.stamp);
    tr.dataset.n = String(a.n);
    const cells = [fmtTime(a.stamp), a.level, a.edge, a.cleared_by ? `${a.rule} · by ${a.cleared_by}` : a.rule || "–",
      a.peak_score != null ? (+a.peak_score).toFixed(2) : "–", a.link || "–"];
    for (const c of cells) { const td = document.createElement("td"); td.textContent = c; tr.appendChild(td); }
    tr.onclick = () => drill(a, tr);
    // newest first, also for events that arrive late from a history answer
    let before = tbody.firstChild;
    while (before && +before.dataset.stamp > a.stamp) before = before.nextSibling;
    tbody.insertBefore(tr, before);
    if (fromHistory) continue;
    window.ngStats.alerts++;
    if (a.level === "collision" && a.edge === "start" && $("trigger").checked && !S.view) {
      S.triggerAt = a.stamp + 2.0;  // freeze with the event inside the window
      $("trigger").checked = false;
    }
    if (injectClickedAt !== null && a.level === "collision" && a.edge === "start") {
      window.ngStats.injectToAlertMs = performance.now() - injectClickedAt;
      injectClickedAt = null;
    }
  }
  while (tbody.children.length > 500) tbody.removeChild(tbody.lastChild);
  if (S.alerts.length > 2000) S.alerts.splice(0, S.alerts.length - 2000);
  $("alert-count").textContent = String(tbody.children.length);
  if (alerts.length) { S.dirty = true; if (charts.overview) charts.overview.redraw(false, false); }
}

// Every command a service received (its `audit`: who, what, before → after) joins the list.
function addAudits(audits) {
  const tbody = $("alert-log").querySelector("tbody");
  for (const a of audits) {
    S.auditN = Math.max(S.auditN, a.n);
    const tr = document.createElement("tr");
    tr.className = `audit${a.error ? " refused" : ""}`;
    tr.dataset.kind = "audit";
    tr.dataset.stamp = String(a.stamp);
    const who = a.identity + (a.claimed ? ` (claims ${a.claimed})` : "") + (a.client ? ` for ${a.client}` : "");
    const before = a.before || {};
    const changed = Object.entries(a.after || {}).filter(([k, v]) => JSON.stringify(before[k]) !== JSON.stringify(v))
      .map(([k, v]) => `${k} ${JSON.stringify(before[k])} → ${JSON.stringify(v)}`).join("; ");
    const cells = [fmtTime(a.stamp), "command", a.command, `by ${who}`,
      a.error ? `refused: ${a.error}` : changed || "no change"];
    cells.forEach((c, i) => {
      const td = document.createElement("td");
      td.textContent = c;
      if (i === 4) td.colSpan = 2;
      tr.appendChild(td);
    });
    tr.title = `${a.service}: ${JSON.stringify(a.body)}`;
    let next = tbody.firstChild;
    while (next && +next.dataset.stamp > a.stamp) next = next.nextSibling;
    tbody.insertBefore(tr, next);
    if (a.command === "detector/clear" && !a.error && before.collision && !(a.after || {}).collision) {
      // the latch's end alert says who released it
      const end = [...tbody.querySelectorAll('tr[data-kind="alert"].collision.end')]
        .find((r) => r.children[3].textContent === "clear");
      if (end) end.children[3].textContent = `clear · by ${who}`;
    }
  }
  $("alert-count").textContent = String(tbody.children.length);
}

async function pollAudit() {
  try {
    if (S.robot) {
      const robot = S.robot;
      const r = await fetch(`/api/robots/${encodeURIComponent(robot)}/audit?after=${S.auditN}`);
      if (r.ok && robot === S.robot) addAudits(await r.json());
    }
  } catch (e) { /* next time */ }
  setTimeout(pollAudit, 1000);
}

// Jump every chart to an event's moment and put the (synced) cursor on it.
async function drill(a, tr) {
  document.querySelectorAll("#alert-log tr.selected").forEach((r) => r.classList.remove("selected"));
  if (tr) tr.classList.add("selected");
  await showSpan(a.stamp - DRILL_S / 2, a.stamp + DRILL_S / 2);
  const u = charts.tau;
  const left = u.valToPos(a.stamp, "x");
  u.setCursor({ left, top: u.bbox.height / devicePixelRatio / 2 }, true, true);
  window.ngStats.drilled = a.stamp;
}

// ------------------------------------------------------------------------------ connection
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const q = S.robot ? `?robot=${encodeURIComponent(S.robot)}` : "";
  const ws = new WebSocket(`${proto}://${location.host}/ws${q}`);
  S.ws = ws;
  ws.onopen = () => { setBadge("conn", "live", "ok"); ws.send(JSON.stringify({ type: "ack", n: 0 })); };
  ws.onclose = () => { setBadge("conn", "reconnecting…", "bad"); setTimeout(connect, 1000); };
  ws.onmessage = (ev) => {
    const recv = nowS();
    const m = JSON.parse(ev.data);
    if (m.type === "hello" || m.type === "meta") {
      updateRobots(m.robots, m.robot);
      if (m.status) updateStatus(m.status);
      if (m.scenario !== undefined) showScenario(m.scenario);
    } else if (m.type === "batch") {
      if (m.robot !== S.robot) updateRobots(S.robots, m.robot);
      if (m.alerts.length) addAlerts(m.alerts, false);
      if (m.frame) {
        m.frame._recv = recv;
        pushFrame(m.frame);
        ws.send(JSON.stringify({ type: "ack", n: m.n }));  // the server's flow control
      }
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
  else if (current && !S.loaded) loadRobot();
  if (S.robot) sel.value = S.robot;
}

function updateStatus(st) {
  const bad = (st.dropped || 0) + (st.invalid || 0) + (st.late || 0);
  const fmt = (s) => (s == null ? "–" : `${(s * 1e3).toFixed(1)} ms`);
  setBadge("health", `${st.dropped} dropped · ${st.late} late`, st.lagging ? "bad" : bad ? "" : "ok",
    `detector p99 ${fmt(st.latency_p99_s)} ·`);
  $("health").title = `detector: ${st.samples} samples, ${st.dropped} dropped, ${st.late} late, ${st.invalid} invalid; stamp → index publish p99 ${fmt(st.latency_p99_s)}`;
}

function showScenario(name) {
  const el = $("scn-name");
  if (document.activeElement === el) return;  // the operator is typing another one
  el.value = name || "";
  el.placeholder = name ? "" : "not a simulator";
}

// Writes that change nothing still make the browser restyle and lay out the element: the
// per-frame ones (badges, labels, the alarm) write only what differs.
function setText(el, text, cls) {
  if (el.textContent !== text) el.textContent = text;
  if (cls !== undefined && el.className !== cls) el.className = cls;
}

// a badge's `label` (optional) gives way first on a narrow header, ending in "…"; its value
// (`text`) always shows
function setBadge(id, text, cls, label) {
  const el = $(id);
  if (label === undefined) { setText(el, text, `badge ${cls || ""}`); return; }
  if (!el.ngValue) {
    el.textContent = "";
    el.ngLabel = el.appendChild(document.createElement("span"));
    el.ngLabel.className = "lbl";
    el.ngValue = el.appendChild(document.createElement("span"));
  }
  setText(el.ngLabel, label);
  setText(el.ngValue, text);
  if (el.className !== `badge labelled ${cls || ""}`) el.className = `badge labelled ${cls || ""}`;
}

// -------------------------------------------------------------------------------- robots
async function loadRobot() {
  if (!S.robot) return;
  S.loaded = true;
  S.live = null; S.view = null; S.alerts = []; S.truth = []; S.thresholdsFilled = false; S.auditN = 0;
  S.rateWindow = [];  // the rate counts this robot's samples only
  $("alert-log").querySelector("tbody").innerHTML = "";
  const id = encodeURIComponent(S.robot);
  try {
    const points = Math.round(LIVE_S * (S.cfg ? S.cfg.stream_rate_hz : 40));
    const [info, hist, seed] = await Promise.all([
      fetch(`/api/robots/${id}`).then((r) => r.json()),
      fetch(`/api/robots/${id}/alerts?limit=500`).then((r) => r.json()),
      fetch(`/api/robots/${id}/history?seconds=${LIVE_S}&points=${points}`).then((r) => (r.ok ? r.json() : null)),
    ]);
    S.info = info;
    showScenario(info.info && info.info.scenario);
    const links = info.links || [];
    const sel = $("inj-link");
    sel.innerHTML = "";
    for (const l of links) { const o = document.createElement("option"); o.value = o.textContent = l; sel.appendChild(o); }
    const pick = links.find((l) => /link_?3$/.test(l)) || links[Math.min(2, links.length - 1)];
    if (pick) sel.value = pick;
    if (seed && seed.t.length) {
      // the live charts start with the server's recent history, then frames append to it
      const n = jointCount(seed);
      if (n !== S.n) buildCharts(n);
      const fresh = S.live;
      S.live = storeFromHistory(seed, n);
      if (fresh && fresh.n === n) {
        const last = S.live.x.length ? S.live.x[S.live.x.length - 1] : -Infinity;
        fresh.x.forEach((t, i) => {
          if (t <= last) return;
          S.live.x.push(t);
          for (const k of ["score", "thr", "seq", "seqThr"]) S.live[k].push(fresh[k][i]);
          for (const k of ["tmax", "tmin", "nmax", "nmin", "rthp", "rthm"]) for (let j = 0; j < n; j++) S.live[k][j].push(fresh[k][j][i]);
        });
        S.live.hasSeq = S.live.hasSeq || fresh.hasSeq;
      }
      mergeEvents(seed);
      S.dirty = true;
    }
    if (Array.isArray(hist)) addAlerts(hist.filter((a) => !S.alerts.some((b) => b.n === a.n)), true);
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
  // applied: its service's audit says so; null: sent, no audit came back in time
  toast(`${verb} ${out.applied ? "applied" : "sent (no answer yet)"} → ${out.key}`, false);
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
    if ($("thr-rows").value) body.rows = Array(S.n || 7).fill(num("thr-rows"));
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
  $("pause-view").onclick = () => setFrozen(!S.view);
  $("pan-back").onclick = () => { const [a, b] = currentSpan() || [0, 0]; showSpan(a - (b - a) / 2, b - (b - a) / 2); };
  $("pan-fwd").onclick = () => { const [a, b] = currentSpan() || [0, 0]; showSpan(a + (b - a) / 2, b + (b - a) / 2); };
  $("window-select").onchange = () => {
    S.windowS = +$("window-select").value;
    if (S.view) setFrozen(false); else render();
  };
  $("robot-select").onchange = () => {
    const r = $("robot-select").value;
    if (!r || r === S.robot) return;
    S.robot = r;
    S.ws && S.ws.readyState === 1 && S.ws.send(JSON.stringify({ type: "select", robot: r }));
    loadRobot();
    fetch("/api/scene", { method: "PUT", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ robot: r }) });
  };
}

function fmtTime(stamp) {
  const d = new Date(stamp * 1000);
  return HMS.format(d) + "." + String(d.getMilliseconds()).padStart(3, "0");
}
function fmtDuration(s) {
  return s >= 120 ? `${(s / 60).toFixed(s >= 600 ? 0 : 1)} min` : `${s.toFixed(s < 10 ? 1 : 0)} s`;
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
// The 3D view from another site than the page when the page is on loopback (127.0.0.1 <->
// localhost): the browser then runs it in its own renderer process, so that its WebGL work
// (software-rendered on machines without a GPU) does not hold up the traces' main thread.
// Measured: bench/bench_browser.py. ?viser_host= overrides.
function viserHost() {
  if (params.get("viser_host")) return params.get("viser_host");
  const h = location.hostname;
  return h === "127.0.0.1" ? "localhost" : h === "localhost" ? "127.0.0.1" : h;
}

// The 3D view's page: Viser's own client from this dashboard's /3d/ (which puts the frame cap
// web/viser-fps.js in front of it), on the other loopback name, talking to the Viser server
// through Viser's ?websocket=.
function view3dUrl(viserPort, fps) {
  const host = viserHost(), port = location.port ? `:${location.port}` : "";
  const ws = `${location.protocol === "https:" ? "wss" : "ws"}://${host}:${viserPort}`;
  return `${location.protocol}//${host}${port}/3d/?websocket=${encodeURIComponent(ws)}` +
    `&hideViserLogo&darkMode&fps=${fps}`;
}

// The 3D view's frames per second at most while nobody touches it: ?fps3d=N, else
// SOFTWARE_GL_FPS where WebGL is software-rendered (no GPU), else no cap (0). Measured with
// the arm moving on the 2-core machine: bench/bench_browser.py --fps3d.
const SOFTWARE_GL_FPS = 5;
function viewFps(software) {
  const asked = Number(params.get("fps3d"));
  if (params.has("fps3d") && Number.isFinite(asked) && asked >= 0) return asked;
  return software ? SOFTWARE_GL_FPS : 0;
}

const VISER_MIN_W = 600;  // Viser's desktop layout needs > 576 px
function fitViser() {
  const box = $("viser-box"), frame = $("viser-frame");
  const fit = () => {
    const w = box.clientWidth, h = box.clientHeight;
    const k = w < VISER_MIN_W ? w / VISER_MIN_W : 1;
    frame.style.width = `${w / k}px`;
    frame.style.height = `${h / k}px`;
    frame.style.transform = k < 1 ? `scale(${k})` : "";
  };
  new ResizeObserver(fit).observe(box);
  fit();
}

// The WebGL renderer if it is a software one (no GPU: SwiftShader, llvmpipe, ...), else null.
function softwareGL() {
  try {
    const gl = document.createElement("canvas").getContext("webgl");
    if (!gl) return null;
    const ext = gl.getExtension("WEBGL_debug_renderer_info");
    const name = String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    const lose = gl.getExtension("WEBGL_lose_context");
    if (lose) lose.loseContext();
    return /swiftshader|llvmpipe|softpipe|software/i.test(name) ? name : null;
  } catch (e) { return null; }
}

async function main() {
  S.cfg = await fetch("/api/config").then((r) => r.json());
  S.softwareGL = softwareGL();
  const frame = $("viser-frame");
  if (S.cfg.viser_port && !params.has("no3d")) {  // ?no3d: this page without the 3D view
    // ?dpr=0.5 on this page renders the 3D view at a fixed, lower resolution (weak machines)
    const dpr = params.get("dpr") ? `&fixedDpr=${encodeURIComponent(params.get("dpr"))}` : "";
    S.viewFps = viewFps(S.softwareGL);
    frame.src = view3dUrl(S.cfg.viser_port, S.viewFps) + dpr;
    fitViser();
  } else { frame.hidden = true; $("viser-off").hidden = false; }
  $("click-hint").hidden = !S.cfg.click_to_push;
  $("auth-hint").textContent = S.cfg.auth_required ? "token required" : "loopback: no token needed";
  wireControls();
  connect();
  pollDetectability();
  pollMonitored();
  pollAudit();
  refreshOverview();
  showLatency();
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
