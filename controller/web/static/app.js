// cleanfleet dashboard: the live map, the robots, the mission and its alerts, and the buttons.
// Plain JS, no build step, no third-party code: the base laptop may be offline.
"use strict";

const COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2"];
const ROBOT_RADIUS_M = 0.17;
// Events that mean someone should look now, and those worth a second look.
const ALERTS = new Set(["robot_failed", "robot_crashed", "mission_failed"]);
const ALERT_STATES = new Set(["fault", "estop"]);
const WARN_STATES = new Set(["stale"]);
const MAX_EVENTS = 300;
const SVGNS = "http://www.w3.org/2000/svg";

const view = {
  token: null,
  state: null,
  map: null, // {version, occupancy, grid}
  mapImage: null, // canvas holding the occupancy picture
  plan: null,
  done: {}, // robot -> [[r, c], ...]
  fetching: new Set(),
  mapVersion: null,
  planVersion: null,
  colors: {},
  offset: null, // wall - t: event clock seconds to calendar time
  T: null, // the map's last transform (metres <-> pixels), for the mouse
  layers: { regions: true, tours: true, done: true, nogo: true },
  dirtLayer: "", // "", "expected" or "left"
  dirt: null, // {version, rows, cols, max, expected, left} with the bytes decoded
  dirtVersion: null,
  dirtFetched: 0, // performance.now() of the last fetch: the dirt left changes every cell
  drawing: false, // the no-go tool is armed
  drag: null, // [x, y] in pixels where the drag began
  runs: {}, // run directory name -> its listing (status, pictures)
};
// The dirt left changes with every cell done: fetched at most this often (ms) while shown.
const DIRT_EVERY_MS = 2000;

function $(sel) { return document.querySelector(sel); }

function initToken() {
  const url = new URL(window.location.href);
  const t = url.searchParams.get("token");
  if (t) {
    sessionStorage.setItem("cleanfleet-token", t);
    url.searchParams.delete("token");
    window.history.replaceState(null, "", url.pathname + url.search + url.hash);
  }
  view.token = sessionStorage.getItem("cleanfleet-token");
}

function headers() {
  const h = { "Content-Type": "application/json" };
  if (view.token) h.Authorization = "Bearer " + view.token;
  return h;
}

function needToken() {
  $("#token-box").hidden = false;
}

async function getJSON(path) {
  const r = await fetch(path, { headers: headers() });
  if (r.status === 401) { needToken(); throw new Error("token required"); }
  if (!r.ok) throw new Error(path + ": HTTP " + r.status);
  return r.json();
}

// -- commands --------------------------------------------------------------------------------
async function send(method, robot, extra) {
  const params = Object.assign(robot ? { robot } : {}, extra || {});
  const reply = $("#reply");
  reply.className = "";
  reply.dataset.method = method;
  reply.dataset.robot = robot || "";
  reply.textContent = method + (robot ? " " + robot : "") + " ...";
  try {
    const r = await fetch("/api/command", { method: "POST", headers: headers(), body: JSON.stringify({ method, params }) });
    if (r.status === 401) { needToken(); throw new Error("token required"); }
    const body = await r.json();
    if (body.error) {
      reply.className = "error";
      reply.textContent = method + ": " + body.error.message;
    } else {
      reply.textContent = method + (robot ? " " + robot : "") + ": " + JSON.stringify(body.result);
    }
    reply.dataset.done = "1";
    return body;
  } catch (e) {
    reply.className = "error";
    reply.textContent = method + ": " + e.message;
  }
}

function wireButtons() {
  for (const b of document.querySelectorAll("header button[data-method]")) {
    b.addEventListener("click", () => send(b.dataset.method, null));
  }
  $("#robots tbody").addEventListener("click", (ev) => {
    const b = ev.target.closest("button[data-method]");
    if (b) send(b.dataset.method, b.dataset.robot);
  });
  $("#token-set").addEventListener("click", () => {
    view.token = $("#token").value.trim();
    sessionStorage.setItem("cleanfleet-token", view.token);
    $("#token-box").hidden = true;
    connect();
  });
  window.addEventListener("resize", draw);
  for (const box of document.querySelectorAll("#tools input[data-layer]")) {
    box.addEventListener("change", () => { view.layers[box.dataset.layer] = box.checked; draw(); });
  }
  $("#dirt-layer").addEventListener("change", (ev) => {
    view.dirtLayer = ev.target.value;
    view.dirtFetched = 0;
    if (view.dirtLayer && view.state) loadDirt(view.state.dirt_version);
    draw();
  });
  $("#nogo-draw").addEventListener("click", () => setDrawing(!view.drawing));
  $("#nogo-clear").addEventListener("click", () => sendZones([]));
  const svg = $("#overlay");
  svg.addEventListener("pointerdown", onPointerDown);
  svg.addEventListener("pointermove", onPointerMove);
  svg.addEventListener("pointerup", onPointerUp);
  $("#history-load").addEventListener("click", loadHistory);
  $("#runs").addEventListener("click", (ev) => {
    const a = ev.target.closest("a[data-run]");
    if (a) showRun(a.dataset.run);
  });
}

// -- no-go zones -----------------------------------------------------------------------------
function setDrawing(on) {
  view.drawing = on;
  $("#nogo-draw").classList.toggle("on", on);
  $("#overlay").classList.toggle("drawing", on);
}

function svgPoint(ev) {
  const r = $("#overlay").getBoundingClientRect();
  return [ev.clientX - r.left, ev.clientY - r.top];
}

// Pixels to map metres: the inverse of transform().
function toMetres(T, px, py) {
  return [T.x0 + (px - T.ox) / T.s, T.y0 + (T.H - T.oy - py) / T.s];
}

function onPointerDown(ev) {
  if (!view.T) return;
  if (!view.drawing) { cellHistoryAt(svgPoint(ev)); return; }
  view.drag = svgPoint(ev);
  $("#overlay").setPointerCapture(ev.pointerId);
  ev.preventDefault();
}

function draftBox(a, b) {
  return [Math.min(a[0], b[0]), Math.min(a[1], b[1]), Math.abs(a[0] - b[0]), Math.abs(a[1] - b[1])];
}

function onPointerMove(ev) {
  if (!view.drag) return;
  const [x, y, w, h] = draftBox(view.drag, svgPoint(ev));
  const d = $("#draft");
  d.setAttribute("x", x); d.setAttribute("y", y); d.setAttribute("width", w); d.setAttribute("height", h);
  d.setAttribute("visibility", "visible");
}

async function onPointerUp(ev) {
  if (!view.drag) return;
  const a = view.drag, b = svgPoint(ev);
  view.drag = null;
  $("#draft").setAttribute("visibility", "hidden");
  setDrawing(false);
  if (Math.abs(a[0] - b[0]) < 4 || Math.abs(a[1] - b[1]) < 4) return; // a click, not a zone
  const p = toMetres(view.T, a[0], a[1]), q = toMetres(view.T, b[0], b[1]);
  const round = (v) => Math.round(v * 1000) / 1000;
  const zone = [Math.min(p[0], q[0]), Math.min(p[1], q[1]), Math.max(p[0], q[0]), Math.max(p[1], q[1])].map(round);
  const mine = (view.map && view.map.keepout) ? view.map.keepout.operator : [];
  await sendZones(mine.concat([zone]));
}

async function sendZones(zones) {
  const body = await send("keepout", null, { set: zones });
  if (body && body.result) {
    // The map's version moves with the zones: the next state fetches them; show them now.
    if (view.map) view.map.keepout = { config: body.result.config, operator: body.result.operator };
    draw();
  }
}

function drawZones(T) {
  const g = $("#zones");
  g.replaceChildren();
  const k = view.map && view.map.keepout;
  if (!k || !view.layers.nogo) return;
  for (const [kind, zones] of [["config", k.config], ["operator", k.operator]]) {
    for (const z of zones) {
      const r = document.createElementNS(SVGNS, "rect");
      r.setAttribute("class", kind);
      r.setAttribute("x", T.x(z[0])); r.setAttribute("y", T.y(z[3]));
      r.setAttribute("width", (z[2] - z[0]) * T.s); r.setAttribute("height", (z[3] - z[1]) * T.s);
      r.dataset.zone = z.join(",");
      const t = document.createElementNS(SVGNS, "title");
      t.textContent = (kind === "config" ? "the config's no-go zone " : "a no-go zone drawn here ") + z.join(", ");
      r.appendChild(t);
      g.appendChild(r);
    }
  }
}

// -- dirt ------------------------------------------------------------------------------------
async function loadDirt(version) {
  if (view.fetching.has("dirt")) return;
  view.fetching.add("dirt");
  view.dirtFetched = performance.now();
  try {
    const d = await getJSON("/api/dirt");
    if (d.expected) { d.expected = b64bytes(d.expected); d.left = b64bytes(d.left); }
    view.dirt = d;
    view.dirtVersion = version;
    renderDirtScale();
    draw();
  } catch (e) { /* the next state retries */ } finally { view.fetching.delete("dirt"); }
}

function renderDirtScale() {
  const d = view.dirt, el = $("#dirt-scale");
  if (!view.dirtLayer) { el.textContent = ""; return; }
  if (!d || !d.expected) { el.textContent = "no dirt map yet (made at the plan)"; return; }
  el.textContent = "darkest " + d.max.toFixed(1) + " or more per cell; in all " +
    (view.dirtLayer === "left" ? d.total_left + " left (" + d.total_expected + " expected)" : d.total_expected + " expected");
}

function drawDirt(ctx, T, g) {
  const d = view.dirt;
  if (!view.dirtLayer || !d || !d[view.dirtLayer] || d.rows !== g.rows || d.cols !== g.cols) return;
  const v = d[view.dirtLayer];
  const w = g.cell_size * T.s;
  ctx.fillStyle = "#8b4513";
  for (let r = 0; r < g.rows; r++) {
    for (let c = 0; c < g.cols; c++) {
      const b = v[r * g.cols + c];
      if (b === 255 || b === 0) continue; // not floor, or clean
      ctx.globalAlpha = 0.08 + 0.8 * b / 254;
      const [x, y] = cellCenter(g, r, c);
      ctx.fillRect(T.x(x) - w / 2, T.y(y) - w / 2, w, w);
    }
  }
  ctx.globalAlpha = 1;
}

// -- history ---------------------------------------------------------------------------------
async function cellHistoryAt(px) {
  const g = view.map && view.map.grid;
  if (!g) return;
  const [x, y] = toMetres(view.T, px[0], px[1]);
  const col = Math.floor((x - g.origin[0]) / g.cell_size);
  const row = g.rows - 1 - Math.floor((y - g.origin[1]) / g.cell_size);
  if (row < 0 || row >= g.rows || col < 0 || col >= g.cols) return;
  const box = $("#cell-history");
  try {
    const h = await getJSON("/api/cellhistory?row=" + row + "&col=" + col);
    box.hidden = false;
    box.dataset.row = row; box.dataset.col = col;
    box.replaceChildren();
    const head = document.createElement("div");
    head.textContent = "cell (" + row + ", " + col + ") at " + x.toFixed(2) + ", " + y.toFixed(2) +
      " m: dirt read per mission, last " + h.missions.length;
    box.appendChild(head);
    box.appendChild(historyBars(h.missions));
  } catch (e) { box.hidden = false; box.textContent = "cell history: " + e.message; }
}

function historyBars(ms) {
  const W = 300, H = 70, n = Math.max(ms.length, 1), bw = W / n;
  const top = Math.max(1e-9, ...ms.map((m) => m.dirt));
  const svg = document.createElementNS(SVGNS, "svg");
  svg.setAttribute("width", W); svg.setAttribute("height", H + 14);
  ms.forEach((m, i) => {
    const h = m.passes ? Math.max(1, H * m.dirt / top) : 0;
    const r = document.createElementNS(SVGNS, "rect");
    r.setAttribute("x", i * bw + 2); r.setAttribute("width", Math.max(1, bw - 4));
    r.setAttribute("y", H - h); r.setAttribute("height", h);
    r.setAttribute("fill", m.passes ? "#8b4513" : "#ccc");
    const t = document.createElementNS(SVGNS, "title");
    t.textContent = "mission " + m.id + ": " + m.dirt.toFixed(2) + " in " + m.passes + " passes";
    r.appendChild(t);
    const lab = document.createElementNS(SVGNS, "text");
    lab.setAttribute("x", i * bw + bw / 2); lab.setAttribute("y", H + 12);
    lab.setAttribute("text-anchor", "middle"); lab.setAttribute("font-size", 10);
    lab.textContent = m.passes ? String(m.id) : m.id + "·";
    svg.append(r, lab);
  });
  return svg;
}

async function loadHistory() {
  try {
    const h = await getJSON("/api/history");
    const body = $("#missions tbody");
    body.replaceChildren();
    for (const m of h.missions.slice().reverse()) {
      const tr = document.createElement("tr");
      tr.dataset.mission = m.id;
      cell(tr, "", String(m.id));
      cell(tr, "", m.started_t ? new Date(m.started_t * 1000).toLocaleString() : "");
      cell(tr, "", m.status);
      cell(tr, "num", m.ended_t ? ((m.ended_t - m.started_t) / 60).toFixed(1) : "");
      body.appendChild(tr);
    }
    const list = $("#runs");
    list.replaceChildren();
    view.runs = {};
    for (const r of h.runs) {
      view.runs[r.id] = r;
      const li = document.createElement("li");
      const a = document.createElement("a");
      a.dataset.run = r.id;
      a.textContent = r.id;
      li.appendChild(a);
      li.appendChild(document.createTextNode(" " + (r.status || "?") +
        (r.coverage != null ? ", coverage " + (100 * r.coverage).toFixed(1) + " %" : "") +
        (r.dirt_remaining_frac != null ? ", dirt left " + (100 * r.dirt_remaining_frac).toFixed(1) + " %" : "")));
      list.appendChild(li);
    }
    if (!h.runs.length) list.textContent = h.runs_dir ? "no run reports in " + h.runs_dir : "no run directory for this fleet";
  } catch (e) { $("#runs").textContent = "history: " + e.message; }
}

function withToken(path) {
  return view.token ? path + "?token=" + encodeURIComponent(view.token) : path;
}

async function showRun(id) {
  const box = $("#run-view");
  try {
    const rep = await getJSON("/api/runs/" + encodeURIComponent(id) + "/report.json");
    box.hidden = false;
    box.dataset.run = id;
    box.replaceChildren();
    const h = document.createElement("h3");
    h.textContent = id;
    const dl = document.createElement("dl");
    for (const k of ["status", "duration_s", "coverage", "dirt_remaining_frac", "wall_s", "seed"]) {
      if (rep[k] == null) continue;
      const dt = document.createElement("dt"); dt.textContent = k;
      const dd = document.createElement("dd"); dd.textContent = typeof rep[k] === "number" ? String(Math.round(rep[k] * 1000) / 1000) : String(rep[k]);
      dl.append(dt, dd);
    }
    const raw = document.createElement("a");
    raw.href = withToken("/api/runs/" + encodeURIComponent(id) + "/report.json");
    raw.textContent = "report.json";
    raw.target = "_blank";
    box.append(h, dl, raw);
    for (const pic of (view.runs[id] || {}).pictures || []) {
      const img = document.createElement("img");
      img.alt = pic;
      img.src = withToken("/api/runs/" + encodeURIComponent(id) + "/" + encodeURIComponent(pic));
      box.appendChild(img);
    }
  } catch (e) { box.hidden = false; box.textContent = "report " + id + ": " + e.message; }
}

// -- the stream ------------------------------------------------------------------------------
let source = null;

function connect() {
  if (source) source.close();
  const q = view.token ? "?token=" + encodeURIComponent(view.token) : "";
  source = new EventSource("/api/events" + q);
  source.onopen = () => { setLink(true); };
  source.onerror = () => {
    setLink(false);
    // A 401 closes the stream for good: ask for the token instead of retrying blindly.
    if (source.readyState === EventSource.CLOSED) getJSON("/api/state").catch(() => {});
  };
  source.addEventListener("hello", (e) => {
    const hello = JSON.parse(e.data);
    hello.fleet.forEach((name, i) => { view.colors[name] = COLORS[i % COLORS.length]; });
  });
  source.addEventListener("state", (e) => onState(JSON.parse(e.data)));
  source.addEventListener("fleet", (e) => onEvent(JSON.parse(e.data)));
  source.addEventListener("dropped", (e) => {
    addEvent({ event: "dropped", detail: JSON.parse(e.data).events + " events dropped (slow link)" }, "warn");
  });
}

function setLink(up) {
  const el = $("#link");
  el.className = "link " + (up ? "up" : "down");
  el.textContent = up ? "live" : "reconnecting";
}

function onState(s) {
  view.state = s;
  view.offset = s.wall - s.t;
  if (s.map_version !== view.mapVersion) loadMap(s.map_version);
  if (s.plan_version !== view.planVersion) loadPlan(s.plan_version);
  if (view.dirtLayer && s.dirt_version !== view.dirtVersion &&
      performance.now() - view.dirtFetched > DIRT_EVERY_MS) loadDirt(s.dirt_version);
  for (const r of s.robots) {
    if (!(r.name in view.colors)) view.colors[r.name] = COLORS[Object.keys(view.colors).length % COLORS.length];
    const have = (view.done[r.name] || []).length;
    if (r.cells_done !== have) loadCells(r.name, r.cells_done < have ? 0 : have);
  }
  renderMission(s);
  renderRobots(s);
  draw();
}

async function loadMap(version) {
  if (view.fetching.has("map")) return;
  view.fetching.add("map");
  try {
    const m = await getJSON("/api/map");
    view.map = m;
    view.mapVersion = version;
    view.mapImage = m.occupancy ? occupancyImage(m.occupancy) : null;
    draw();
  } catch (e) { /* the next state retries */ } finally { view.fetching.delete("map"); }
}

async function loadPlan(version) {
  if (view.fetching.has("plan")) return;
  view.fetching.add("plan");
  try {
    view.plan = await getJSON("/api/plan");
    view.planVersion = version;
  } catch (e) { /* the next state retries */ } finally { view.fetching.delete("plan"); }
}

async function loadCells(name, from) {
  const key = "cells:" + name;
  if (view.fetching.has(key)) return;
  view.fetching.add(key);
  try {
    const c = await getJSON("/api/cells/" + encodeURIComponent(name) + "?from=" + from);
    const list = from === 0 ? [] : (view.done[name] || []).slice(0, c.from);
    view.done[name] = list.concat(c.cells);
  } catch (e) { /* the next state retries */ } finally { view.fetching.delete(key); }
}

// -- panels ----------------------------------------------------------------------------------
function fmtSeconds(s) {
  if (s == null) return "";
  const m = Math.floor(s / 60);
  return "~" + (m > 0 ? m + " min " : "") + Math.round(s % 60) + " s to go";
}

function localTime(t) {
  if (view.offset == null || t == null) return "";
  return new Date((t + view.offset) * 1000).toLocaleTimeString();
}

// One phase's progress: done of total (or a count when the total is not known ahead, as the
// frontiers of a mapping run), and its ETA (a bound for a time-boxed phase).
function renderMission(s) {
  const m = s.mission;
  const p = s.phase_progress || {};
  $("#phase").textContent = m ? m.name + ": " + m.phase + (s.running ? "" : " (" + m.status + ")") : "no mission";
  $("#phase").dataset.phase = m ? m.phase : "";
  const bar = $("#progress");
  if (p.fraction != null) bar.value = p.fraction; else if (m && s.running && p.unit) bar.removeAttribute("value"); else bar.value = 0;
  $("#cells").textContent = !p.unit ? "" : p.total ? p.done + "/" + p.total + " " + p.unit : p.done + " " + p.unit;
  $("#eta").textContent = m && s.running && p.eta_s != null
    ? (p.eta_is_bound ? "at most " + fmtSeconds(p.eta_s).slice(1) : fmtSeconds(p.eta_s)) : "";
  const lag = s.loop_lag || {};
  $("#clock").textContent = new Date(s.wall * 1000).toLocaleString() +
    (lag.p99_ms != null ? "  loop lag p99 " + Number(lag.p99_ms).toFixed(1) + " ms" : "");
}

function cell(tr, cls, text) {
  const td = document.createElement("td");
  if (cls) td.className = cls;
  td.textContent = text;
  tr.appendChild(td);
  return td;
}

function button(label, method, robot, cls) {
  const b = document.createElement("button");
  b.textContent = label;
  b.dataset.method = method;
  b.dataset.robot = robot;
  if (cls) b.className = cls;
  return b;
}

function renderRobots(s) {
  const body = $("#robots tbody");
  for (const r of s.robots) {
    let tr = body.querySelector('tr[data-robot="' + CSS.escape(r.name) + '"]');
    if (!tr) {
      tr = document.createElement("tr");
      tr.dataset.robot = r.name;
      const name = cell(tr, "name", "");
      const sw = document.createElement("span");
      sw.className = "swatch";
      sw.style.background = view.colors[r.name];
      name.appendChild(sw);
      name.appendChild(document.createTextNode(r.name));
      for (const c of ["state", "battery num", "linkstate", "pose num", "loc", "cells num"]) cell(tr, c, "");
      const actions = cell(tr, "actions", "");
      actions.append(button("dock", "dock", r.name), button("stop", "stop", r.name),
        button("reset", "reset", r.name), button("e-stop", "estop", r.name, "estop"));
      body.appendChild(tr);
    }
    const failed = r.failed ? "failed" : "";
    tr.className = [r.state, failed].join(" ").trim();
    tr.dataset.state = r.state;
    tr.querySelector(".state").textContent = r.state + (r.failed ? " (given up: " + r.failed + ")" : "") + (r.enabled ? "" : " (disabled)");
    tr.querySelector(".battery").textContent = r.battery_pct == null ? "?" : r.battery_pct.toFixed(0) + " %" + (r.recharging ? " (recharging)" : "");
    tr.querySelector(".linkstate").textContent = r.link;
    tr.querySelector(".pose").textContent = r.pose
      ? r.pose[0].toFixed(2) + ", " + r.pose[1].toFixed(2) + ", " + (r.pose[2] * 180 / Math.PI).toFixed(0) + "\u00b0"
      : "unknown";
    tr.querySelector(".loc").textContent = r.pose_quality + " " + Math.round(100 * r.confidence) + " %";
    tr.querySelector(".cells").textContent = r.cells_done + " / " + r.cells_remaining;
  }
}

function onEvent(ev) {
  let level = "";
  if (ALERTS.has(ev.event)) level = "alert";
  else if (ev.event === "state" && ALERT_STATES.has(ev.state)) level = "alert";
  else if (ev.event === "state" && WARN_STATES.has(ev.state)) level = "warn";
  else if (ev.event === "robot" || ev.event === "relocalized") level = "warn";
  addEvent(ev, level);
}

function describe(ev) {
  const skip = new Set(["t", "event", "robot"]);
  const rest = Object.entries(ev).filter(([k]) => !skip.has(k))
    .map(([k, v]) => k + "=" + (typeof v === "object" ? JSON.stringify(v) : v));
  return (ev.robot ? ev.robot + " " : "") + ev.event + (rest.length ? ": " + rest.join(" ") : "");
}

function addEvent(ev, level) {
  const list = $("#events");
  const li = document.createElement("li");
  if (level) li.className = level;
  li.dataset.event = ev.event;
  const tm = document.createElement("time");
  tm.textContent = ev.t != null ? localTime(ev.t) : new Date().toLocaleTimeString();
  li.appendChild(tm);
  li.appendChild(document.createTextNode(ev.detail || describe(ev)));
  list.insertBefore(li, list.firstChild);
  while (list.childElementCount > MAX_EVENTS) list.removeChild(list.lastChild);
}

// -- the map ---------------------------------------------------------------------------------
function b64bytes(s) {
  const bin = atob(s);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

function occupancyImage(o) {
  const data = b64bytes(o.data);
  const c = document.createElement("canvas");
  c.width = o.cols;
  c.height = o.rows;
  const ctx = c.getContext("2d");
  const img = ctx.createImageData(o.cols, o.rows);
  for (let r = 0; r < o.rows; r++) {
    // ROS grids keep row 0 at the bottom; a picture's row 0 is its top.
    const src = (o.rows - 1 - r) * o.cols;
    for (let col = 0; col < o.cols; col++) {
      const v = data[src + col];
      const g = v === 255 ? 205 : v >= 50 ? 40 : 250;
      const i = 4 * (r * o.cols + col);
      img.data[i] = img.data[i + 1] = img.data[i + 2] = g;
      img.data[i + 3] = 255;
    }
  }
  ctx.putImageData(img, 0, 0);
  return c;
}

// The world's extent on the map: the occupancy map, else the grid, else the docks; grown to
// hold every robot, so that one whose pose left the map (lost, or a map still growing) shows.
function extent() {
  const m = view.map;
  let box = null;
  if (m && m.occupancy) {
    const o = m.occupancy;
    box = [o.origin[0], o.origin[1], o.origin[0] + o.cols * o.resolution, o.origin[1] + o.rows * o.resolution];
  } else if (m && m.grid) {
    const g = m.grid;
    box = [g.origin[0], g.origin[1], g.origin[0] + g.cols * g.cell_size, g.origin[1] + g.rows * g.cell_size];
  }
  const robots = view.state ? view.state.robots : [];
  const pts = robots.flatMap((r) => (box ? [r.pose] : [r.dock, r.pose])).filter(Boolean);
  const pad = box ? 2 * ROBOT_RADIUS_M : 5;
  if (!box && !pts.length) return [0, 0, 10, 10];
  if (!box) box = [Infinity, Infinity, -Infinity, -Infinity];
  for (const p of pts) {
    box = [Math.min(box[0], p[0] - pad), Math.min(box[1], p[1] - pad), Math.max(box[2], p[0] + pad), Math.max(box[3], p[1] + pad)];
  }
  return box;
}

// The map picture's own extent (it may be smaller than the view's).
function mapBox() {
  const o = view.map && view.map.occupancy;
  return o ? [o.origin[0], o.origin[1], o.origin[0] + o.cols * o.resolution, o.origin[1] + o.rows * o.resolution] : null;
}

function transform(W, H) {
  const [x0, y0, x1, y1] = extent();
  const pad = 10;
  const s = Math.min((W - 2 * pad) / Math.max(x1 - x0, 1e-6), (H - 2 * pad) / Math.max(y1 - y0, 1e-6));
  const ox = (W - s * (x1 - x0)) / 2, oy = (H - s * (y1 - y0)) / 2;
  return { s, x: (x) => ox + (x - x0) * s, y: (y) => H - oy - (y - y0) * s, x0, y0, x1, y1, ox, oy, H };
}

function cellCenter(g, r, c) {
  return [g.origin[0] + (c + 0.5) * g.cell_size, g.origin[1] + (g.rows - r - 0.5) * g.cell_size];
}

function fillCells(ctx, T, g, cells, color, alpha) {
  ctx.globalAlpha = alpha;
  ctx.fillStyle = color;
  const w = g.cell_size * T.s;
  for (const [r, c] of cells) {
    if (r < 0 || r >= g.rows || c < 0 || c >= g.cols) continue; // from an older grid
    const [x, y] = cellCenter(g, r, c);
    ctx.fillRect(T.x(x) - w / 2, T.y(y) - w / 2, w, w);
  }
  ctx.globalAlpha = 1;
}

function draw() {
  const canvas = $("#map");
  const W = canvas.clientWidth, H = canvas.clientHeight;
  if (!W || !H) return;
  const dpr = window.devicePixelRatio || 1;
  if (canvas.width !== Math.round(W * dpr)) { canvas.width = Math.round(W * dpr); canvas.height = Math.round(H * dpr); }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, W, H);
  const T = transform(W, H);
  view.T = T;
  const mb = mapBox();
  if (view.mapImage && mb) {
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(view.mapImage, T.x(mb[0]), T.y(mb[3]), (mb[2] - mb[0]) * T.s, (mb[3] - mb[1]) * T.s);
  }
  const g = view.map && view.map.grid;
  if (g) {
    drawDirt(ctx, T, g);
    if (view.plan && view.layers.regions) {
      for (const rp of view.plan.robots) fillCells(ctx, T, g, rp.region, view.colors[rp.name] || "#888", 0.13);
    }
    if (view.layers.done) {
      for (const [name, cells] of Object.entries(view.done)) fillCells(ctx, T, g, cells, view.colors[name] || "#888", 0.45);
    }
    if (view.layers.nogo) fillCells(ctx, T, g, g.nogo, "#c62828", 0.35);
    if (view.plan && view.layers.tours) {
      ctx.lineWidth = 1;
      for (const rp of view.plan.robots) {
        ctx.strokeStyle = view.colors[rp.name] || "#888";
        ctx.globalAlpha = 0.6;
        ctx.beginPath();
        rp.path.forEach(([r, c], i) => {
          const [x, y] = cellCenter(g, r, c);
          if (i === 0) ctx.moveTo(T.x(x), T.y(y)); else ctx.lineTo(T.x(x), T.y(y));
        });
        ctx.stroke();
        ctx.globalAlpha = 1;
      }
    }
  }
  drawZones(T);
  drawRobots(T, W, H);
}

function drawRobots(T, W, H) {
  const svg = $("#overlay");
  svg.setAttribute("viewBox", "0 0 " + W + " " + H);
  if (!view.state) return;
  const rad = Math.max(4, ROBOT_RADIUS_M * T.s);
  for (const r of view.state.robots) {
    let g = svg.querySelector('g[data-robot="' + CSS.escape(r.name) + '"]');
    if (!g) {
      g = document.createElementNS(SVGNS, "g");
      g.setAttribute("class", "robot");
      g.dataset.robot = r.name;
      const dock = document.createElementNS(SVGNS, "rect");
      dock.setAttribute("class", "dock");
      const body = document.createElementNS(SVGNS, "circle");
      const nose = document.createElementNS(SVGNS, "line");
      const label = document.createElementNS(SVGNS, "text");
      label.textContent = r.name;
      g.append(dock, body, nose, label);
      svg.appendChild(g);
    }
    const color = view.colors[r.name] || "#888";
    const [dock, body, nose, label] = g.children;
    const dx = T.x(r.dock[0]), dy = T.y(r.dock[1]);
    dock.setAttribute("x", dx - 4); dock.setAttribute("y", dy - 4);
    dock.setAttribute("width", 8); dock.setAttribute("height", 8);
    dock.setAttribute("fill", "none"); dock.setAttribute("stroke", color);
    const p = r.pose;
    const shown = p != null;
    for (const el of [body, nose, label]) el.setAttribute("visibility", shown ? "visible" : "hidden");
    if (!shown) continue;
    const px = T.x(p[0]), py = T.y(p[1]);
    g.dataset.x = p[0]; g.dataset.y = p[1];
    body.setAttribute("cx", px); body.setAttribute("cy", py); body.setAttribute("r", rad);
    body.setAttribute("fill", color);
    body.setAttribute("fill-opacity", r.state === "estop" || r.state === "fault" ? 0.3 : 0.85);
    body.setAttribute("stroke", ALERT_STATES.has(r.state) ? "#c62828" : "#000");
    body.setAttribute("stroke-width", ALERT_STATES.has(r.state) ? 3 : 1);
    nose.setAttribute("x1", px); nose.setAttribute("y1", py);
    // Screen y grows downwards: the heading's y flips.
    nose.setAttribute("x2", px + 1.6 * rad * Math.cos(p[2])); nose.setAttribute("y2", py - 1.6 * rad * Math.sin(p[2]));
    nose.setAttribute("stroke", "#000"); nose.setAttribute("stroke-width", 2);
    label.setAttribute("x", px + rad + 2); label.setAttribute("y", py - rad);
  }
}

initToken();
wireButtons();
connect();
loadHistory();
