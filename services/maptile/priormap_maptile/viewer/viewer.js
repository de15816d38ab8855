"use strict";
// The coverage viewer: the city's tiles from /v1/coverage and /v1/catalog, one tile's traversals from
// /v1/tiles/{city}/{tx}/{ty} and its picture from .../bev.png. Every call carries the read token, which
// comes from the field or the page's #token= fragment (a fragment never reaches the server).

const $ = (id) => document.getElementById(id);
const CELL_PX = 28;
const state = { token: "", city: "", tiles: [], selected: null };

function say(text, error = false) {
  $("status").textContent = text;
  $("status").className = error ? "error" : "";
}

async function api(path) {
  const headers = state.token ? { Authorization: `Bearer ${state.token}` } : {};
  const answer = await fetch(path, { headers });
  if (!answer.ok) {
    const body = await answer.json().catch(() => ({}));
    throw new Error(`${answer.status}: ${body.message || answer.statusText}`);
  }
  return answer;
}

function colourOf(t) {
  // t in [0, 1] -> light to dark blue
  const c = (a, b) => Math.round(a + (b - a) * t);
  return `rgb(${c(222, 8)}, ${c(235, 48)}, ${c(247, 107)})`;
}

function valueOf(tile) {
  const mode = $("mode").value;
  if (mode === "freshness") return tile.last_seen_ns;
  return mode === "changes" ? tile.change_score : tile.traversal_count;
}

function label(tile) {
  const day = (ns) => new Date(ns / 1e6).toISOString().slice(0, 16).replace("T", " ");
  const changed = tile.last_changed_ns
    ? `, changed ${(100 * tile.change_score).toFixed(1)} % on ${day(tile.last_changed_ns)}` : "";
  return `tile (${tile.tx}, ${tile.ty}): ${tile.traversal_count} traversals, ${tile.point_count} points, ` +
    `last ${day(tile.last_seen_ns)}${changed}`;
}

function legendOf(value) {
  const mode = $("mode").value;
  if (mode === "freshness") return new Date(value / 1e6).toISOString().slice(0, 10);
  return mode === "changes" ? `${(100 * value).toFixed(1)} %` : value;
}

function drawTiles() {
  const box = $("tiles");
  box.replaceChildren();
  if (!state.tiles.length) return;
  const xs = state.tiles.map((t) => t.tx), ys = state.tiles.map((t) => t.ty);
  const x0 = Math.min(...xs), y1 = Math.max(...ys);
  box.style.width = `${(Math.max(...xs) - x0 + 1) * CELL_PX}px`;
  box.style.height = `${(y1 - Math.min(...ys) + 1) * CELL_PX}px`;
  const values = state.tiles.map(valueOf);
  const changes = $("mode").value === "changes";  // from no change up: an unchanged map stays light
  const lo = changes ? 0 : Math.min(...values), hi = Math.max(...values);
  for (const tile of state.tiles) {
    const cell = document.createElement("div");
    cell.className = "tile";
    cell.dataset.tx = tile.tx;
    cell.dataset.ty = tile.ty;
    cell.dataset.value = valueOf(tile);
    cell.title = label(tile);
    Object.assign(cell.style, {
      left: `${(tile.tx - x0) * CELL_PX}px`, top: `${(y1 - tile.ty) * CELL_PX}px`,
      width: `${CELL_PX}px`, height: `${CELL_PX}px`,
      background: colourOf(hi > lo ? (valueOf(tile) - lo) / (hi - lo) : changes ? 0 : 1),
    });
    cell.addEventListener("click", () => showTile(tile.tx, tile.ty));
    box.appendChild(cell);
  }
  const name = { freshness: "last drive", changes: "changed" }[$("mode").value] || "traversals";
  $("legend").innerHTML = `<span style="background:${colourOf(0)}"></span> ${legendOf(lo)} &nbsp; ` +
    `<span style="background:${colourOf(1)}"></span> ${legendOf(hi)} ${name}`;
}

async function loadCities() {
  const status = await (await api("/v1/status")).json();
  $("city").replaceChildren(...status.cities.map((c) => new Option(c, c)));
  return status.cities;
}

async function loadTiles() {
  state.city = $("city").value;
  const q = encodeURIComponent(state.city);
  const [coverage, catalog] = await Promise.all([
    api(`/v1/coverage?city=${q}`).then((r) => r.json()),
    api(`/v1/catalog?city=${q}`).then((r) => r.json()),
  ]);
  const last = new Map();  // tile -> end of the latest traversal over it
  for (const trav of catalog) {
    for (const t of trav.tiles) {
      const key = `${t.tx},${t.ty}`;
      last.set(key, Math.max(last.get(key) || 0, trav.end_time_ns));
    }
  }
  state.tiles = coverage.map((c) => ({ ...c, last_seen_ns: last.get(`${c.tx},${c.ty}`) || 0 }));
  drawTiles();
  say(`${state.tiles.length} tiles, ${catalog.length} traversals in ${state.city}`);
}

function row(cells, header = false) {
  const tr = document.createElement("tr");
  for (const text of cells) {
    const cell = document.createElement(header ? "th" : "td");
    cell.textContent = text;
    tr.appendChild(cell);
  }
  return tr;
}

async function showTile(tx, ty) {
  state.selected = { tx, ty };
  for (const cell of document.querySelectorAll(".tile")) {
    cell.classList.toggle("selected", Number(cell.dataset.tx) === tx && Number(cell.dataset.ty) === ty);
  }
  const path = `/v1/tiles/${encodeURIComponent(state.city)}/${tx}/${ty}`;
  try {
    const tile = await (await api(path)).json();
    const panel = $("details");
    panel.replaceChildren();
    const title = document.createElement("h2");
    title.textContent = `tile (${tx}, ${ty}) of ${tile.city}`;
    const facts = document.createElement("p");
    facts.id = "tile-facts";
    facts.textContent = `${tile.traversal_count} traversals, ${tile.point_count} points, version ${tile.version}` +
      (tile.merged ? `; merged layer of ${tile.merged.point_count} voxels over ${tile.merged.covered_traversal_ids.length} traversals` : "");
    const table = document.createElement("table");
    table.appendChild(row(["traversal", "log", "from", "to", "points"], true));
    const iso = (ns) => new Date(ns / 1e6).toISOString().slice(0, 19).replace("T", " ");
    for (const layer of tile.layers) {
      const tr = row([layer.traversal_id, layer.log_id, iso(layer.start_time_ns), iso(layer.end_time_ns), layer.point_count]);
      tr.className = "traversal";
      table.appendChild(tr);
    }
    const image = document.createElement("img");
    image.id = "bev";
    image.alt = `tile (${tx}, ${ty}) from above`;
    const blob = await (await api(`${path}/bev.png?color=${$("colour").value}&size=256`)).blob();
    image.src = URL.createObjectURL(blob);
    panel.append(title, facts, table, image);
  } catch (error) {
    say(String(error.message || error), true);
  }
}

async function start() {
  state.token = $("token").value || sessionStorage.getItem("priormap-token") ||
    new URLSearchParams(location.hash.slice(1)).get("token") || "";
  if (state.token) sessionStorage.setItem("priormap-token", state.token);
  try {
    const cities = await loadCities();
    if (!cities.length) return say("the map is empty");
    await loadTiles();
  } catch (error) {
    say(`${error.message || error}${state.token ? "" : " (a read token may be needed)"}`, true);
  }
}

$("load").addEventListener("click", start);
$("city").addEventListener("change", () => loadTiles().catch((e) => say(e.message, true)));
$("mode").addEventListener("change", drawTiles);
$("colour").addEventListener("change", () => state.selected && showTile(state.selected.tx, state.selected.ty));
start();
