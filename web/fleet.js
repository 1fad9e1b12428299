// nullguard fleet view: every robot as one card, from GET /api/fleet (about twice a second).
// Self-contained: no trace data reaches this page; clicking a card opens the single-robot
// page (/?robot=<id>), which streams that robot alone.
"use strict";

const POLL_MS = 500;
const STALE_S = 1.0; // no sample for this long: the card's numbers are dimmed
const params = new URLSearchParams(location.search);
const cards = new Map(); // robot id -> {el, parts}
let lastRows = [];
window.ngFleet = { polls: 0, robots: 0, lastError: null };

const $ = (id) => document.getElementById(id);

function fmt(x, digits) {
  return typeof x === "number" && isFinite(x) ? x.toFixed(digits) : "–";
}

function robotUrl(id) {
  const q = new URLSearchParams({ robot: id });
  if (params.get("token")) q.set("token", params.get("token"));
  return `/?${q}`;
}

function card(id) {
  let c = cards.get(id);
  if (c) return c;
  const el = document.createElement("div");
  el.className = "robot-card";
  el.setAttribute("role", "listitem");
  el.tabIndex = 0;
  el.dataset.robot = id;
  const parts = {};
  for (const k of ["id", "name", "by", "state", "nums"]) {
    parts[k] = document.createElement("span");
    parts[k].className = k;
    el.appendChild(parts[k]);
  }
  parts.id.textContent = id;
  parts.id.title = id;
  const open = () => { location.href = robotUrl(id); };
  el.onclick = open;
  el.onkeydown = (e) => { if (e.key === "Enter") open(); };
  c = { el, parts };
  cards.set(id, c);
  return c;
}

function update(c, r) {
  const p = c.parts;
  const monitored = r.monitored;
  const age = r.age_s == null ? "" : r.age_s > STALE_S ? `${fmt(r.age_s, 0)} s ago` : "live";
  p.name.textContent = [r.name, age].filter(Boolean).join(" · ");
  p.by.textContent = monitored
    ? `monitored by ${r.monitored_by}` + (r.monitors.length > 1 ? ` +${r.monitors.length - 1} standby` : "")
    : "NOT MONITORED";
  p.by.title = r.monitor_reason || "";
  p.state.textContent = r.collision ? "COLLISION" : r.contact ? "contact" : r.score == null ? "–" : "free";
  p.nums.textContent = `${fmt(r.score, 2)}/${fmt(r.threshold, 1)} · ${fmt(r.latency_s == null ? null : r.latency_s * 1e3, 1)} ms`;
  p.nums.title = "score / threshold · stamp → index latency";
  p.state.title = `latency p99 ${fmt(r.latency_p99_s == null ? null : r.latency_p99_s * 1e3, 2)} ms · ${r.alerts} alerts`;
  const cl = c.el.classList;
  cl.toggle("collision", !!r.collision);
  cl.toggle("contact", !r.collision && !!r.contact);
  cl.toggle("unmonitored", !monitored);
  cl.toggle("stale", r.age_s == null || r.age_s > STALE_S);
}

function render(rows) {
  const grid = $("fleet-grid");
  const filter = $("fleet-filter").value.trim().toLowerCase();
  const seen = new Set();
  let unmonitored = 0;
  let collisions = 0;
  for (const r of rows) {
    seen.add(r.id);
    const c = card(r.id);
    update(c, r);
    if (!r.monitored) unmonitored++;
    if (r.collision) collisions++;
    const text = `${r.id} ${r.name || ""} ${r.monitors.join(" ")}`.toLowerCase();
    c.el.hidden = !!filter && !text.includes(filter);
    if (c.el.parentNode !== grid) grid.appendChild(c.el);
  }
  for (const [id, c] of cards) {
    if (!seen.has(id)) { c.el.remove(); cards.delete(id); }
  }
  // keep the cards in id order (the server sorts them)
  let prev = null;
  for (const r of rows) {
    const el = cards.get(r.id).el;
    if ((prev ? prev.nextSibling : grid.firstChild) !== el) grid.insertBefore(el, prev ? prev.nextSibling : grid.firstChild);
    prev = el;
  }
  $("fleet-empty").hidden = rows.length > 0;
  $("fleet-count").textContent = `${rows.length} robots`;
  const um = $("fleet-unmonitored");
  um.textContent = `${unmonitored} not monitored`;
  um.className = `badge ${unmonitored ? "bad" : "ok"}`;
  const co = $("fleet-collisions");
  co.textContent = `${collisions} in collision`;
  co.className = `badge ${collisions ? "bad" : "ok"}`;
  window.ngFleet.robots = rows.length;
}

async function poll() {
  const conn = $("fleet-conn");
  try {
    const r = await fetch("/api/fleet", { cache: "no-store" });
    if (!r.ok) throw new Error(`HTTP ${r.status}`);
    const body = await r.json();
    lastRows = body.robots;
    render(lastRows);
    window.ngFleet.polls++;
    conn.textContent = "live";
    conn.className = "badge ok";
  } catch (e) {
    window.ngFleet.lastError = String(e);
    conn.textContent = "no server";
    conn.className = "badge bad";
  }
  setTimeout(poll, document.hidden ? 4 * POLL_MS : POLL_MS);
}

$("fleet-filter").oninput = () => render(lastRows);
poll();
