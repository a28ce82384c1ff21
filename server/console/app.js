// objloc operator console. Plain JavaScript, no dependencies, no network
// beyond this server: the map is drawn in SVG in a local metric frame
// (east/north metres from the first tile's centre), every tile a <g
// data-tile="{key}">, every shown localisation a row and a glyph with
// data-localisation="{request_id}". The map's reads need no token unless
// the server says so; what follows vehicles (the live localisations, the
// mapped trajectory) needs a viewer's or an operator's token, deleting and
// uploading an operator's. The token stays in this page's memory only.
"use strict";

const EARTH_RADIUS_M = 6378137;
const POLL_RECENT_MS = 1000;
const POLL_HEALTH_MS = 3000;
// Tiles whose content (landmarks, keyframes) is loaded and drawn at once: those
// in view nearest its centre; the rest of the map is outlines from the list.
const MAX_TILES_DRAWN = 600;
const SHOWN_LOCALISATIONS = 50;
const MAX_TRAJECTORY_STEP_M = 15;
const SVG_NS = "http://www.w3.org/2000/svg";

// SemanticKITTI ids → colour, as the README's figures use them.
const CLASS_COLOURS = {
  10: "#1f77b4", 11: "#17becf", 13: "#9467bd", 15: "#aec7e8", 18: "#393b79", 20: "#6b6ecf",
  30: "#e377c2", 31: "#f7b6d2", 32: "#c5b0d5", 50: "#7f7f7f", 51: "#bcbd22", 52: "#c49c94",
  70: "#2ca02c", 71: "#8c564b", 72: "#98df8a", 80: "#ff7f0e", 81: "#d62728", 99: "#c7c7c7",
};

const state = {
  token: "",
  origin: null,            // {lat, lon}: the local frame's origin
  tiles: new Map(),        // key → {info, view}
  selected: null,
  recentSeq: 0,
  recentGen: 0,            // bumped by a token change: polls asked before it are dropped
  recent: [],              // newest last
  mapVersion: null,
  lastCounts: null,        // {t, total} for requests/s
  view: { x: 0, y: 0, scale: 1 }, // screen = (world - (x, y)) * scale, y flipped
  classesSeen: new Map(),
};

const $ = (id) => document.getElementById(id);

function headers() {
  return state.token ? { Authorization: `Bearer ${state.token}` } : {};
}

async function getJson(path) {
  const r = await fetch(path, { headers: headers() });
  if (!r.ok) {
    let message = `${r.status}`;
    try { const e = await r.json(); message = `${e.error}: ${e.message}`; } catch (_) { /* not JSON */ }
    throw new Error(`${path}: ${message}`);
  }
  return r.json();
}

function showError(e) {
  const box = $("error");
  if (!e) { box.hidden = true; return; }
  box.textContent = String(e.message || e);
  box.hidden = false;
}

// ---- geometry -------------------------------------------------------------

function local(lat, lon) {
  const o = state.origin;
  const k = Math.PI / 180 * EARTH_RADIUS_M;
  return [(lon - o.lon) * k * Math.cos(o.lat * Math.PI / 180), (lat - o.lat) * k];
}

function tileCorners(key) {
  const [z, x, y] = key.split("-").map(Number);
  const n = 2 ** z;
  const lon = (tx) => tx / n * 360 - 180;
  const lat = (ty) => Math.atan(Math.sinh(Math.PI * (1 - 2 * ty / n))) * 180 / Math.PI;
  return { north: lat(y), south: lat(y + 1), west: lon(x), east: lon(x + 1) };
}

function el(name, attrs, parent) {
  const e = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function applyView() {
  const v = state.view;
  // World y is north; the screen's y grows down.
  $("viewport").setAttribute("transform", `scale(${v.scale} ${-v.scale}) translate(${-v.x} ${-v.y})`);
  const metres = 100 / v.scale;
  const nice = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000].find((m) => m >= metres) || metres;
  $("scale").textContent = `100 px ≈ ${nice >= 1000 ? nice / 1000 + " km" : nice + " m"}`;
  sizeGlyphs();
  // What is drawn follows the view.
  scheduleVisible();
}

/** Glyphs and labels keep their size on screen. */
function sizeGlyphs() {
  const v = state.view;
  document.querySelectorAll("#viewport .glyph").forEach((g) => g.setAttribute("r", 2.2 / v.scale));
  document.querySelectorAll("#viewport .loc").forEach((g) => {
    const [x, y, h] = g.dataset.at.split(",").map(Number);
    g.setAttribute("transform", `translate(${x} ${y}) rotate(${-h}) scale(${1 / v.scale})`);
  });
  document.querySelectorAll("#viewport .tile text").forEach((t) => {
    t.setAttribute("transform", `translate(${t.dataset.x} ${t.dataset.y}) scale(${1 / v.scale} ${-1 / v.scale})`);
  });
}

function fit() {
  const box = $("map").getBoundingClientRect();
  let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
  for (const { info } of state.tiles.values()) {
    const c = tileCorners(info.key);
    for (const [x, y] of [local(c.north, c.west), local(c.south, c.east)]) {
      [x0, x1, y0, y1] = [Math.min(x0, x), Math.max(x1, x), Math.min(y0, y), Math.max(y1, y)];
    }
  }
  if (!state.tiles.size || !box.width) return;
  const scale = 0.92 * Math.min(box.width / (x1 - x0 || 1), box.height / (y1 - y0 || 1));
  state.view = { scale, x: (x0 + x1) / 2 - box.width / 2 / scale, y: (y0 + y1) / 2 + box.height / 2 / scale };
  applyView();
}

function zoomAt(factor, sx, sy) {
  const v = state.view;
  const wx = v.x + sx / v.scale, wy = v.y - sy / v.scale;
  v.scale *= factor;
  v.x = wx - sx / v.scale;
  v.y = wy + sy / v.scale;
  applyView();
}

function installPanZoom() {
  const svg = $("map");
  let drag = null;
  svg.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, moved: false };
    svg.setPointerCapture(e.pointerId);
  });
  svg.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    if (Math.abs(dx) + Math.abs(dy) > 2) { drag.moved = true; svg.classList.add("dragging"); }
    state.view.x -= dx / state.view.scale;
    state.view.y += dy / state.view.scale;
    drag.x = e.clientX; drag.y = e.clientY;
    applyView();
  });
  svg.addEventListener("pointerup", (e) => {
    svg.classList.remove("dragging");
    const clicked = drag && !drag.moved;
    drag = null;
    if (clicked) {
      const hit = document.elementsFromPoint(e.clientX, e.clientY).find((n) => n.closest && n.closest("[data-tile]"));
      if (hit) selectTile(hit.closest("[data-tile]").dataset.tile);
    }
  });
  svg.addEventListener("wheel", (e) => {
    e.preventDefault();
    const r = svg.getBoundingClientRect();
    zoomAt(e.deltaY < 0 ? 1.25 : 0.8, e.clientX - r.left, e.clientY - r.top);
  }, { passive: false });
  const centre = () => { const r = svg.getBoundingClientRect(); return [r.width / 2, r.height / 2]; };
  $("zoom-in").onclick = () => zoomAt(1.5, ...centre());
  $("zoom-out").onclick = () => zoomAt(1 / 1.5, ...centre());
  $("zoom-fit").onclick = fit;
}

// ---- the map --------------------------------------------------------------

function drawTile(key) {
  const t = state.tiles.get(key);
  const layer = $("layer-tiles");
  layer.querySelector(`[data-tile="${CSS.escape(key)}"]`)?.remove();
  const g = el("g", { class: t.view ? "tile loaded" : "tile", "data-tile": key }, layer);
  if (state.selected === key) g.classList.add("selected");
  const c = tileCorners(key);
  const [x0, y1] = local(c.north, c.west), [x1, y0] = local(c.south, c.east);
  el("rect", { x: x0, y: y0, width: x1 - x0, height: y1 - y0 }, g);
  // An outline only until its content is loaded (it is in view).
  if (!t.view) return;
  const label = el("text", { "data-x": x0 + 3 / state.view.scale, "data-y": y1 }, g);
  label.textContent = key;
  label.setAttribute("dy", "1em");
  const [cx, cy] = local(t.info.lat, t.info.lon);
  for (const k of t.view.keyframes) el("circle", { class: "glyph keyframe", cx: cx + k[0], cy: cy + k[1], r: 1 }, g);
  for (const o of t.view.glyphs) {
    const colour = CLASS_COLOURS[o.class] || "#444";
    state.classesSeen.set(o.name, colour);
    el("circle", { class: "glyph", cx: cx + o.x, cy: cy + o.y, r: 1, fill: colour }, g);
  }
}

function drawLegend() {
  const ul = $("legend");
  ul.replaceChildren();
  for (const [name, colour] of [...state.classesSeen].sort()) {
    const li = document.createElement("li");
    const dot = document.createElement("i");
    dot.style.background = colour;
    li.append(dot, name);
    ul.appendChild(li);
  }
}

/** The tile list (every tile's key and totals: outlines), then the content
 *  of the tiles in the viewport (loadVisible). */
async function loadTiles() {
  const list = await getJson("/v1/tiles");
  if (!state.origin && list.tiles.length) state.origin = { lat: list.tiles[0].lat, lon: list.tiles[0].lon };
  const keep = new Set(list.tiles.map((t) => t.key));
  for (const key of [...state.tiles.keys()]) {
    if (!keep.has(key)) {
      state.tiles.delete(key);
      $("layer-tiles").querySelector(`[data-tile="${CSS.escape(key)}"]`)?.remove();
    }
  }
  const first = state.tiles.size === 0;
  // The map changed (or first load): every tile's content is read again.
  for (const info of list.tiles) {
    state.tiles.set(info.key, { info, view: null });
    drawTile(info.key);
  }
  if (state.selected && !state.tiles.has(state.selected)) selectTile(null);
  await loadTrajectory();
  if (first) fit(); else applyView();
  await loadVisible();
}

/** The tiles whose square meets the viewport (world coordinates). */
function visibleTiles() {
  const box = $("map").getBoundingClientRect();
  const v = state.view;
  const [x0, x1, y0, y1] = [v.x, v.x + box.width / v.scale, v.y - box.height / v.scale, v.y];
  const out = [];
  for (const [key] of state.tiles) {
    const c = tileCorners(key);
    const [tx0, ty1] = local(c.north, c.west), [tx1, ty0] = local(c.south, c.east);
    if (tx1 >= x0 && tx0 <= x1 && ty1 >= y0 && ty0 <= y1) out.push(key);
  }
  return out;
}

/** Loads the content of the tiles in view — at most MAX_TILES_DRAWN, the
 *  nearest the centre first — and drops the content of tiles out of view,
 *  so what the page holds follows the viewport, not the map's size. */
async function loadVisible() {
  if (!state.origin) return;
  const box = $("map").getBoundingClientRect();
  const v = state.view;
  const [cx, cy] = [v.x + box.width / 2 / v.scale, v.y - box.height / 2 / v.scale];
  const centre = (key) => {
    const t = state.tiles.get(key).info;
    const [x, y] = local(t.lat, t.lon);
    return Math.hypot(x - cx, y - cy);
  };
  const inView = visibleTiles().sort((a, b) => centre(a) - centre(b));
  const wanted = new Set(inView.slice(0, MAX_TILES_DRAWN));
  for (const [key, t] of state.tiles) {
    if (t.view && !wanted.has(key)) {
      t.view = null;
      drawTile(key);
    }
  }
  await Promise.all([...wanted].filter((k) => !state.tiles.get(k).view).map(async (key) => {
    let view = null;
    try { view = await getJson(`/v1/tiles/${key}/view`); } catch (e) { showError(e); }
    const t = state.tiles.get(key);
    if (!t || !wanted.has(key)) return;
    t.view = view;
    drawTile(key);
  }));
  const total = state.tiles.size;
  $("map-note").textContent = inView.length > MAX_TILES_DRAWN
    ? `${total} tiles; ${inView.length} in view, the ${MAX_TILES_DRAWN} nearest the centre drawn: zoom in for the rest`
    : `${total} tiles; ${inView.length} in view, drawn`;
  drawLegend();
  if (state.selected) selectTile(state.selected);
  sizeGlyphs();
}

let visibleTimer = null;
/** loadVisible once the view has been still for a moment (pan, zoom). */
function scheduleVisible() {
  clearTimeout(visibleTimer);
  visibleTimer = setTimeout(() => loadVisible().catch(showError), 150);
}

async function loadTrajectory() {
  const layer = $("layer-trajectory");
  layer.replaceChildren();
  // Where the mapping vehicles drove is theirs: shown with a token only.
  if (!state.origin || !state.token) return;
  const { points } = await getJson("/v1/trajectory");
  if (points.length < 2) return;
  // The store lists positions tile by tile, not in drive order: a jump of
  // more than MAX_TRAJECTORY_STEP_M starts a new piece instead of a line.
  let last = null;
  const d = points.map((p) => {
    const q = local(p[0], p[1]);
    const jump = !last || Math.hypot(q[0] - last[0], q[1] - last[1]) > MAX_TRAJECTORY_STEP_M;
    last = q;
    return `${jump ? "M" : "L"}${q[0].toFixed(2)} ${q[1].toFixed(2)}`;
  }).join("");
  el("path", { class: "trajectory", d }, layer);
}

function selectTile(key) {
  state.selected = key;
  document.querySelectorAll(".tile.selected").forEach((g) => g.classList.remove("selected"));
  const t = key && state.tiles.get(key);
  $("tile-detail").hidden = !t;
  $("tile-empty").hidden = !!t;
  $("tile-delete").disabled = !t || !state.token;
  if (!t) return;
  document.querySelector(`[data-tile="${CSS.escape(key)}"]`)?.classList.add("selected");
  const u = t.view && t.view.updated;
  $("t-key").textContent = key;
  $("t-keyframes").textContent = t.info.keyframes;
  $("t-landmarks").textContent = t.info.landmarks;
  $("t-bytes").textContent = t.info.bytes.toLocaleString();
  $("t-updated").textContent = u ? new Date(u.unix_ms).toLocaleString() : "before this server recorded it";
  $("t-version").textContent = u ? u.map_version : "–";
}

async function deleteSelected() {
  const key = state.selected;
  if (!key || !state.token) return;
  const r = await fetch(`/v1/tiles/${key}`, { method: "DELETE", headers: headers() });
  if (!r.ok) {
    const e = await r.json().catch(() => ({ error: r.status, message: "" }));
    showError(new Error(`delete ${key}: ${e.error}: ${e.message}`));
    return;
  }
  showError(null);
  selectTile(null);
  await loadTiles();
  await refreshHealth();
}

// ---- localisations --------------------------------------------------------

function drawLocalisations() {
  const layer = $("layer-localisations");
  layer.replaceChildren();
  const tbody = $("recent");
  tbody.replaceChildren();
  const shown = state.recent.slice(-SHOWN_LOCALISATIONS);
  shown.forEach((r, i) => {
    const tr = document.createElement("tr");
    tr.dataset.localisation = r.request_id;
    tr.className = r.localised ? "localised" : "refused";
    const result = r.localised ? `${r.heading_deg.toFixed(0)}°` : (r.reason_code || "refused");
    const cells = [new Date(r.at_unix_ms).toLocaleTimeString(), r.request_id, result, r.latency_ms.toFixed(1)];
    cells.forEach((text, j) => {
      const td = document.createElement("td");
      td.textContent = text;
      td.className = ["time", "request", "result", "ms"][j];
      if (j === 2 && r.reason) td.title = r.reason;
      tr.appendChild(td);
    });
    tbody.prepend(tr);
    if (!state.origin || !Number.isFinite(r.fix_lat)) return;
    const [x, y] = r.localised ? local(r.lat, r.lon) : local(r.fix_lat, r.fix_lon);
    const g = el("g", {
      class: `loc ${r.localised ? "localised" : "refused"}${i === shown.length - 1 ? " latest" : ""}`,
      "data-localisation": r.request_id,
      "data-at": `${x},${y},${r.localised ? r.heading_deg : 0}`,
    }, layer);
    // An arrow along the heading, or a cross. The layer's y is north, so a
    // compass heading (clockwise from north) is a rotation by −heading.
    el("path", { d: r.localised ? "M0 9 L5 -6 L0 -3 L-5 -6 Z" : "M-5 -5 L5 5 M-5 5 L5 -5" }, g);
    el("title", {}, g).textContent = r.localised ? `${r.request_id}: localised` : `${r.request_id}: ${r.reason}`;
  });
  applyView();
}

async function pollRecent() {
  // Where vehicles were is theirs: the server answers it with a token only.
  $("recent-hint").hidden = !!state.token;
  if (!state.token) return;
  try {
    const gen = state.recentGen, after = state.recentSeq;
    const page = await getJson(`/v1/recent?after=${after}`);
    // A token changed meanwhile: this page was asked for by the old one.
    if (gen !== state.recentGen) return;
    if (page.latest_seq < state.recentSeq) { state.recent = []; state.recentSeq = 0; } // the server restarted
    // Two polls can be in flight (the timer's and a token change's) and ask
    // from the same place: keep only what the other has not shown yet.
    const fresh = Math.min(page.localisations.length, Math.max(0, page.latest_seq - state.recentSeq));
    state.recentSeq = Math.max(state.recentSeq, page.latest_seq);
    if (fresh > 0) {
      state.recent = state.recent.concat(page.localisations.slice(-fresh)).slice(-page.capacity);
      drawLocalisations();
    }
  } catch (e) { showError(e); }
}

// ---- health ---------------------------------------------------------------

function parseMetrics(text) {
  let total = 0, p99 = null;
  for (const line of text.split("\n")) {
    if (line.startsWith("objloc_requests_total{")) total += Number(line.slice(line.lastIndexOf(" ") + 1));
    if (line.startsWith("objloc_request_seconds{") && line.includes('quantile="0.99"')
        && /locali[sz]e/i.test(line) && !/stream/i.test(line)) {
      const v = Number(line.slice(line.lastIndexOf(" ") + 1));
      if (Number.isFinite(v)) p99 = Math.max(p99 ?? 0, v);
    }
  }
  return { total, p99 };
}

async function refreshHealth() {
  try {
    const r = await fetch("/readyz");
    const ready = await r.json();
    $("h-version").textContent = `${ready.version}${ready.ready ? "" : " (not ready: " + ready.reason + ")"}`;
    $("h-map").textContent = `${ready.map_kind}: ${ready.tiles} tiles, ${ready.map_kind === "landmarks"
      ? ready.landmarks + " landmarks" : ready.keyframes + " keyframes"}`;
    $("h-matcher").textContent = ready.matcher;
    $("h-store").textContent = `${(ready.map_bytes / 1024).toFixed(1)} KiB (${(ready.map_bytes_per_km / 1024).toFixed(1)} KiB/km)`;
    $("h-map-version").textContent = ready.map_version;
    if (state.mapVersion !== null && ready.map_version !== state.mapVersion) await loadTiles();
    state.mapVersion = ready.map_version;
    const m = parseMetrics(await (await fetch("/metrics")).text());
    const now = performance.now();
    if (state.lastCounts) {
      const rate = (m.total - state.lastCounts.total) / ((now - state.lastCounts.t) / 1000);
      $("h-rps").textContent = rate.toFixed(1);
    }
    state.lastCounts = { t: now, total: m.total };
    $("h-p99").textContent = m.p99 === null ? "–" : `${(m.p99 * 1000).toFixed(1)} ms`;
  } catch (e) { showError(e); }
}

// ---- operator actions -----------------------------------------------------

function setToken(token) {
  state.token = token.trim();
  const on = !!state.token;
  $("token-state").textContent = on ? "token set" : "read-only";
  $("token-state").className = on ? "operator" : "";
  $("upload-file").disabled = !on;
  $("recent-hint").hidden = on; // at once, not after the next poll
  state.recent = [];
  state.recentSeq = 0;
  state.recentGen += 1;
  drawLocalisations();
  selectTile(state.selected);
  loadTiles().then(() => showError(null)).then(pollRecent).catch(showError);
}

/** The upload body of a file: an upload body (`{"keyframes": […]}`), a JSON
 *  array of keyframes, or a `map build` .jsonl (one keyframe per line). A
 *  file is whole drives: the upload ends every drive it names (a landmark
 *  map fuses each then), unless the body says which it ends. */
function uploadBody(name, text) {
  let whole = null;
  try { whole = JSON.parse(text); } catch (_) { /* JSON lines, or broken */ }
  let keyframes;
  if (Array.isArray(whole)) keyframes = whole;
  else if (whole && Array.isArray(whole.keyframes)) {
    if (whole.close_drives) return text;
    keyframes = whole.keyframes;
  } else {
    keyframes = text.split("\n").filter((l) => l.trim()).map((l, i) => {
      try { return JSON.parse(l); } catch (e) { throw new Error(`${name} line ${i + 1}: ${e.message}`); }
    });
  }
  const drives = [...new Set(keyframes.map((k) => k.drive).filter((d) => d))];
  return JSON.stringify({ keyframes, close_drives: drives });
}

function upload(file) {
  const status = $("upload-state"), bar = $("upload-progress");
  status.textContent = `reading ${file.name}…`;
  bar.value = 0;
  file.text().then((text) => {
    const body = uploadBody(file.name, text);
    const xhr = new XMLHttpRequest();
    xhr.open("POST", "/v1/keyframes");
    xhr.setRequestHeader("Content-Type", "application/json");
    xhr.setRequestHeader("Authorization", `Bearer ${state.token}`);
    xhr.upload.onprogress = (e) => {
      if (e.lengthComputable) {
        bar.value = e.loaded / e.total;
        status.textContent = `sending ${(e.loaded / 1e6).toFixed(1)} of ${(e.total / 1e6).toFixed(1)} MB`;
      }
    };
    xhr.upload.onload = () => { status.textContent = "sent; the server is storing it…"; };
    xhr.onload = async () => {
      let answer = {};
      try { answer = JSON.parse(xhr.responseText); } catch (_) { /* not JSON */ }
      if (xhr.status === 200) {
        bar.value = 1;
        status.textContent = `stored ${answer.stored}, unchanged ${answer.unchanged}, fused ${answer.fused}`;
        await loadTiles();
        await refreshHealth();
      } else {
        status.textContent = `refused (${xhr.status}): ${answer.error || ""} ${answer.message || xhr.responseText}`;
      }
    };
    xhr.onerror = () => { status.textContent = "the upload failed (connection closed)"; };
    xhr.send(body);
  }).catch((e) => { status.textContent = `cannot read ${file.name}: ${e.message}`; });
}

// ---- start ----------------------------------------------------------------

window.addEventListener("DOMContentLoaded", () => {
  installPanZoom();
  $("token-form").addEventListener("submit", (e) => { e.preventDefault(); setToken($("token").value); });
  $("tile-delete").onclick = () => deleteSelected().catch(showError);
  $("upload-file").onchange = (e) => { if (e.target.files[0]) upload(e.target.files[0]); };
  window.addEventListener("resize", applyView);
  refreshHealth();
  loadTiles().catch(showError);
  setInterval(pollRecent, POLL_RECENT_MS);
  setInterval(refreshHealth, POLL_HEALTH_MS);
  pollRecent();
});
