// swarm-companion operator view: plain JS, no library, nothing fetched but this server's API.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const token = new URLSearchParams(location.search).get("token") || "";
  const withToken = (path) => token ? path + (path.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : path;
  const S = {
    cfg: null, mission: null, drones: [], tracks: {}, points: [], log: [], lastSeq: 0,
    progress: {}, bus: {}, t: 0, frames: 0, view: null, replay: null, rt: 0, playing: false,
    tiles: new Map(), tileLoads: 0, onDrawn: [], dirty: true, connected: false,
  };
  window.swarmView = S; // for the tests and the benchmark: state and draw hooks

  // ---- projection: Web Mercator world units [0, 1) ----------------------------------
  const mx = (lon) => (lon + 180) / 360;
  const my = (lat) => (1 - Math.asinh(Math.tan(lat * Math.PI / 180)) / Math.PI) / 2;
  const canvas = $("map");
  let ctx = canvas.getContext("2d");
  function px(lat, lon) {
    const v = S.view, w = canvas.width, h = canvas.height;
    return [w / 2 + (mx(lon) - v.x) * v.s, h / 2 + (my(lat) - v.y) * v.s];
  }
  function cellLatLon(m, r, c) { // cell corner (r, c); centre at (r + .5, c + .5)
    return [m.origin[0] + c * m.col_step[0] + r * m.row_step[0], m.origin[1] + c * m.col_step[1] + r * m.row_step[1]];
  }
  function bounds() {
    const pts = [];
    const m = S.mission;
    if (m) {
      for (const [r, c] of [[0, 0], [0, m.cols], [m.rows, m.cols], [m.rows, 0]]) pts.push(cellLatLon(m, r, c));
      for (const ring of m.rings) pts.push(...ring);
    }
    for (const d of S.drones) if (d.lat != null) pts.push([d.lat, d.lon]);
    return pts;
  }
  function fit() {
    const pts = bounds();
    if (!pts.length) { S.view = null; return; }
    const xs = pts.map((p) => mx(p[1])), ys = pts.map((p) => my(p[0]));
    const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
    const s = Math.min(canvas.width / Math.max(x1 - x0, 1e-9), canvas.height / Math.max(y1 - y0, 1e-9)) * 0.85;
    S.view = { x: (x0 + x1) / 2, y: (y0 + y1) / 2, s: Math.min(s, 2 ** 32) };
    S.dirty = true;
  }
  function resize() {
    const dpr = window.devicePixelRatio || 1;
    canvas.width = Math.round(canvas.clientWidth * dpr);
    canvas.height = Math.round(canvas.clientHeight * dpr);
    if (S.view) S.dirty = true; else fit();
  }

  // ---- drawing ------------------------------------------------------------------------
  const colour = (i, a = 1) => `hsla(${(i * 137.5) % 360}, 70%, 42%, ${a})`;
  function drawTiles() {
    if (!S.cfg || !S.cfg.tiles) return;
    const v = S.view, z = Math.max(0, Math.min(20, Math.round(Math.log2(v.s / 256))));
    const n = 2 ** z, size = v.s / n;
    const left = v.x - canvas.width / 2 / v.s, top = v.y - canvas.height / 2 / v.s;
    for (let tx = Math.floor(left * n); tx < (left + canvas.width / v.s) * n; tx++) {
      for (let ty = Math.floor(top * n); ty < (top + canvas.height / v.s) * n; ty++) {
        if (ty < 0 || ty >= n) continue;
        const url = S.cfg.tiles.replace("{z}", z).replace("{x}", ((tx % n) + n) % n).replace("{y}", ty);
        let img = S.tiles.get(url);
        if (!img) {
          img = new Image(); img.onload = () => { S.tileLoads++; S.dirty = true; }; img.src = url;
          S.tiles.set(url, img);
          if (S.tiles.size > 400) S.tiles.delete(S.tiles.keys().next().value);
        }
        if (img.complete && img.naturalWidth) {
          ctx.drawImage(img, canvas.width / 2 + (tx / n - v.x) * v.s, canvas.height / 2 + (ty / n - v.y) * v.s, size + 1, size + 1);
        }
      }
    }
  }
  function cellPath(m, r, c) {
    const a = px(...cellLatLon(m, r, c)), b = px(...cellLatLon(m, r, c + 1));
    const d = px(...cellLatLon(m, r + 1, c + 1)), e = px(...cellLatLon(m, r + 1, c));
    ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.lineTo(d[0], d[1]); ctx.lineTo(e[0], e[1]); ctx.closePath();
  }
  function centre(m, cell) { return px(...cellLatLon(m, cell[0] + 0.5, cell[1] + 0.5)); }
  // The basemap, grid, no-go cells and area outline change only with the view or the
  // mission: drawn once into an offscreen canvas, copied each frame.
  const layer = document.createElement("canvas");
  function staticLayer(dpr, m) {
    const key = [S.view.x, S.view.y, S.view.s, canvas.width, canvas.height, m && m.id, m && m.rows, S.tileLoads].join();
    if (S.layerKey === key) return layer;
    S.layerKey = key;
    layer.width = canvas.width; layer.height = canvas.height;
    const main = ctx;
    ctx = layer.getContext("2d");
    try { drawStatic(dpr, m); } finally { ctx = main; }
    return layer;
  }
  function drawStatic(dpr, m) {
    drawTiles();
    if (m) {
      ctx.lineWidth = 1 * dpr; ctx.strokeStyle = "rgba(60,70,90,.28)";
      ctx.beginPath();
      for (let r = 0; r <= m.rows; r++) { const a = px(...cellLatLon(m, r, 0)), b = px(...cellLatLon(m, r, m.cols)); ctx.moveTo(...a); ctx.lineTo(...b); }
      for (let c = 0; c <= m.cols; c++) { const a = px(...cellLatLon(m, 0, c)), b = px(...cellLatLon(m, m.rows, c)); ctx.moveTo(...a); ctx.lineTo(...b); }
      ctx.stroke();
      ctx.fillStyle = "rgba(90,90,100,.35)";
      ctx.beginPath(); for (const [r, c] of m.nogo) cellPath(m, r, c); ctx.fill();
      ctx.strokeStyle = "#2b5fb4"; ctx.lineWidth = 2 * dpr;
      for (const ring of m.rings) {
        ctx.beginPath(); ring.forEach((p, i) => { const q = px(p[0], p[1]); i ? ctx.lineTo(...q) : ctx.moveTo(...q); }); ctx.stroke();
      }
    }
  }
  function draw() {
    const t0 = performance.now();
    S.dirty = false;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (!S.view) fit();
    if (!S.view) return;
    const dpr = window.devicePixelRatio || 1, m = S.mission;
    ctx.drawImage(staticLayer(dpr, m), 0, 0);
    if (m) {
      const rad = Math.max(3 * dpr, Math.min(12 * dpr, m.cell_size * S.view.s / 40075000 / 3));
      for (const p of S.points) {
        const [x, y] = centre(m, p.cell);
        ctx.beginPath(); ctx.arc(x, y, rad, 0, 2 * Math.PI);
        ctx.fillStyle = p.visited_by ? "#2f9a4c" : "#f08a00"; ctx.fill();
        ctx.strokeStyle = "#fff"; ctx.lineWidth = 1.5 * dpr; ctx.stroke();
      }
    }
    S.drones.forEach((d, i) => {
      const tr = S.tracks[d.id];
      if (tr && tr.length > 1) {
        const v = S.view, w2 = canvas.width / 2, h2 = canvas.height / 2;
        ctx.strokeStyle = colour(i, 0.55); ctx.lineWidth = 1.5 * dpr; ctx.beginPath();
        for (let k = 0; k < tr.length; k++) {
          const p = tr[k];
          if (p.x === undefined) { p.x = mx(p[2]); p.y = my(p[1]); } // projected once
          const X = w2 + (p.x - v.x) * v.s, Y = h2 + (p.y - v.y) * v.s;
          k ? ctx.lineTo(X, Y) : ctx.moveTo(X, Y);
        }
        ctx.stroke();
      }
    });
    S.drones.forEach((d, i) => {
      if (d.lat == null) return;
      const [x, y] = px(d.lat, d.lon);
      if (m && d.target) {
        const [tx, ty] = centre(m, d.target);
        ctx.setLineDash([4 * dpr, 4 * dpr]); ctx.strokeStyle = colour(i); ctx.lineWidth = 1 * dpr;
        ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(tx, ty); ctx.stroke(); ctx.setLineDash([]);
      }
      const a = ((d.heading == null ? 0 : d.heading) * Math.PI) / 180, k = 7 * dpr;
      ctx.save(); ctx.translate(x, y); ctx.rotate(a);
      ctx.beginPath(); ctx.moveTo(0, -k * 1.4); ctx.lineTo(k, k); ctx.lineTo(0, k * 0.4); ctx.lineTo(-k, k); ctx.closePath();
      ctx.fillStyle = stale(d) ? "#888" : colour(i); ctx.fill(); ctx.strokeStyle = "#fff"; ctx.lineWidth = 1 * dpr; ctx.stroke();
      ctx.restore();
      ctx.fillStyle = "#1d2430"; ctx.font = `${11 * dpr}px system-ui`;
      ctx.fillText(`${d.id}${d.alt != null ? " " + Math.round(d.alt) + "m" : ""}`, x + 9 * dpr, y - 6 * dpr);
    });
    const mpp = 40075000 * Math.cos((S.mission ? S.mission.origin[0] : 0) * Math.PI / 180) / S.view.s * dpr;
    $("scale").textContent = `${(mpp * 100).toFixed(0)} m / 100 px`;
    S.drawnAt = Date.now();
    S.drawMs = performance.now() - t0;
    for (const f of S.onDrawn) f(S);
  }
  const stale = (d) => d.age == null || d.age > 12; // drones report on change and at least every 5 s
  function loop() { if (S.dirty) draw(); requestAnimationFrame(loop); }

  // ---- panels -------------------------------------------------------------------------
  const esc = (s) => String(s == null ? "-" : s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
  const fmt = (x, n = 0) => (x == null ? "-" : Number(x).toFixed(n));
  const when = (t) => (t == null ? "-" : new Date(t * 1000).toISOString().slice(11, 19));
  function pointsTable() {
    $("points").tBodies[0].innerHTML = S.points.map((p) =>
      `<tr><td>${p.cell.join(",")}</td><td>${esc(p.by)}</td><td>${when(p.t)}</td><td>${fmt(p.conf, 2)}</td>` +
      `<td>${p.visited_by ? esc(p.visited_by) + " " + when(p.visited_t) : "-"}</td></tr>`).join("");
  }
  function panels() {
    // rows are updated in place (not rebuilt), so a click on a row's button always lands
    const control = S.cfg && S.cfg.control, body = $("drones").tBodies[0];
    const rows = S.rows || (S.rows = new Map());
    S.drones.forEach((d, i) => {
      let tr = rows.get(d.id);
      if (!tr) {
        tr = document.createElement("tr"); tr.dataset.drone = d.id;
        for (let k = 0; k < 8; k++) tr.appendChild(document.createElement("td"));
        const sw = document.createElement("span"); // styled through the CSSOM: the CSP forbids inline style attributes
        sw.className = "swatch"; sw.style.background = colour(i);
        tr.cells[0].append(sw, d.id);
        if (control) tr.cells[7].innerHTML = `<button type="button" class="danger abort-one" data-drone="${esc(d.id)}">abort</button>`;
        rows.set(d.id, tr); body.appendChild(tr);
      }
      const cells = [
        null,
        [`${d.state || "-"}${d.mode ? " · " + d.mode : ""}`, String(d.state || "").startsWith("failed") ? "bad" : ""],
        [fmt(d.alt), ""],
        [fmt(d.battery), d.battery == null ? "" : d.battery < 20 ? "bad" : d.battery < 35 ? "warn" : ""],
        [fmt(d.link_age, 1), d.link_age == null ? "" : d.link_age > 3 ? "bad" : d.link_age > 1 ? "warn" : ""],
        [`${fmt(d.age, 1)}${d.online === false ? " · left bus" : ""}`, stale(d) ? "bad" : ""],
        [`${d.cell ? d.cell.join(",") : "-"} → ${d.target ? d.target.join(",") : "-"}`, ""],
      ];
      for (let k = 1; k < cells.length; k++) {
        const td = tr.cells[k];
        if (td.textContent !== cells[k][0]) td.textContent = cells[k][0];
        if (td.className !== cells[k][1]) td.className = cells[k][1];
      }
    });
    $("drone-count").textContent = `(${S.drones.length})`;
    if (S.pointsShown !== S.points) { S.pointsShown = S.points; pointsTable(); }
    const pr = S.progress || {}, found = Math.max(pr.found || 0, S.points.length), visited = Math.max(pr.visited || 0, S.points.filter((p) => p.visited_by).length);
    $("point-count").textContent = `(${S.points.filter((p) => p.visited_by).length}/${S.points.length} visited)`;
    $("progress-bar").style.width = `${found ? (100 * visited) / found : 0}%`;
    let text = `${visited} of ${found} points visited`;
    if (pr.optimum != null) text += ` · exact optimum ${pr.optimum} steps`;
    if (pr.bound != null) text += ` · max-min bound ${pr.bound} steps`;
    if (S.mission && (pr.optimum != null || pr.bound != null)) {
      const steps = pr.optimum != null ? pr.optimum : pr.bound;
      text += ` (≈ ${fmt(steps * S.mission.cell_size / S.mission.cover_speed)} s at cover speed)`;
    }
    if (pr.cover_steps != null) text += ` · flown ${pr.cover_steps} steps`;
    $("progress-text").textContent = text;
    const conn = $("conn");
    if (S.replay) {
      const rep = S.replay.report || {};
      conn.textContent = rep.ok == null ? "run: no report" : rep.ok ? "run OK" : "run FAILED";
      conn.className = "badge " + (rep.ok ? "ok" : "bad");
      conn.title = rep.reason || "";
    }
    else {
      const ok = S.connected && S.bus.connected;
      conn.textContent = !S.connected ? "server lost" : S.bus.connected ? `bus ok · ${S.bus.rejected || 0} dropped` : S.bus.attached === false ? "no bus" : "bus down";
      conn.className = "badge " + (ok ? "ok" : "bad");
    }
  }
  function addLog(entries) {
    const ol = $("log");
    for (const e of entries) {
      if (e.seq != null) { if (e.seq <= S.lastSeq) continue; S.lastSeq = e.seq; }
      const li = document.createElement("li");
      li.className = e.level; li.textContent = `${when(e.t)} ${e.text}`;
      ol.prepend(li);
    }
    while (ol.children.length > 300) ol.lastChild.remove();
  }

  // ---- errors, confirmations, commands ---------------------------------------------
  function showError(text) { const e = $("error"); e.textContent = text; e.hidden = !text; if (text) $("notice").hidden = true; }
  function showNotice(text) { const e = $("notice"); e.textContent = text; e.hidden = !text; }
  function confirmStep(text) {
    return new Promise((resolve) => {
      $("modal-text").textContent = text; $("modal").hidden = false;
      const done = (ok) => { $("modal").hidden = true; $("modal-ok").onclick = $("modal-cancel").onclick = null; resolve(ok); };
      $("modal-ok").onclick = () => done(true); $("modal-cancel").onclick = () => done(false);
    });
  }
  async function post(path, body) {
    const headers = { "Content-Type": "application/json" };
    if (token) headers.Authorization = "Bearer " + token;
    let res;
    try { res = await fetch(path, { method: "POST", headers, body: JSON.stringify(body) }); }
    catch (e) { throw new Error("the server cannot be reached"); }
    const doc = await res.json().catch(() => ({ error: `HTTP ${res.status}` }));
    if (!res.ok) throw new Error(doc.error || `HTTP ${res.status}`);
    return doc;
  }
  async function start() {
    showError(""); showNotice("");
    const file = $("mission-file").files[0];
    if (!file) { showError("choose a mission file first"); return; }
    try {
      const text = await file.text();
      const { summary } = await post("/api/check", { mission: text, name: file.name });
      const ok = await confirmStep(`Start mission ${summary.id} (${summary.grid[0]} x ${summary.grid[1]} cells, drones ${summary.drones.join(", ")}) on every drone?`);
      if (!ok) return;
      const r = await post("/api/start", { mission: text, name: file.name });
      showNotice(r.message);
    } catch (e) { showError(e.message); }
  }
  async function abort(drone) {
    showError(""); showNotice("");
    const action = $("abort-action").value;
    const ok = await confirmStep(`Abort (${action}) ${drone ? "drone " + drone : "EVERY drone"}?`);
    if (!ok) return;
    try { const r = await post("/api/abort", { action, drone: drone || "" }); showNotice(r.message); }
    catch (e) { showError(e.message); }
  }

  // ---- live -------------------------------------------------------------------------
  function apply(doc) {
    S.t = doc.t; S.frames++;
    if ("mission" in doc && doc.mission) { const first = !S.mission; S.mission = doc.mission; if (first) fit(); }
    if (doc.tracks) S.tracks = doc.tracks;
    if (doc.drones) {
      S.drones = doc.drones;
      for (const d of doc.drones) {
        if (d.lat == null) continue;
        const tr = S.tracks[d.id] || (S.tracks[d.id] = []);
        const last = tr[tr.length - 1];
        if (!last || last[1] !== d.lat || last[2] !== d.lon) { tr.push([doc.t, d.lat, d.lon, d.alt]); if (tr.length > 600) tr.shift(); }
      }
      if (!S.view) fit();
    }
    if (doc.points) S.points = doc.points;
    if (doc.progress) S.progress = doc.progress;
    if (doc.bus) S.bus = doc.bus;
    if (doc.log) addLog(doc.log);
    S.dirty = true;
    panels();
  }
  function live() {
    const es = new EventSource(withToken("/api/stream"));
    es.addEventListener("init", (ev) => { S.connected = true; S.tracks = {}; apply(JSON.parse(ev.data)); });
    es.addEventListener("frame", (ev) => { S.connected = true; apply(JSON.parse(ev.data)); });
    es.onerror = () => { S.connected = false; panels(); };
  }

  // ---- replay -----------------------------------------------------------------------
  function at(series, t) { // the last [t, ...] sample at or before t (binary search)
    let lo = 0, hi = series.length - 1, best = -1;
    while (lo <= hi) { const mid = (lo + hi) >> 1; if (series[mid][0] <= t) { best = mid; lo = mid + 1; } else hi = mid - 1; }
    return best;
  }
  function replayAt(t) {
    const R = S.replay;
    S.rt = t;
    const drones = [], tracks = {};
    for (const [id, d] of Object.entries(R.drones)) {
      const k = at(d.track, t), s = at(d.states, t), mo = at(d.modes, t), b = at(d.battery, t);
      const p = k >= 0 ? d.track[k] : null;
      drones.push({ id, lat: p ? p[1] : null, lon: p ? p[2] : null, alt: p ? p[3] : null, heading: p ? p[4] : null,
        state: s >= 0 ? d.states[s][1] : "-", mode: mo >= 0 ? d.modes[mo][1] : "", battery: b >= 0 ? d.battery[b][1] : null,
        age: p ? Math.max(0, t - p[0]) : null, online: true });
      tracks[id] = d.track.slice(0, k + 1);
    }
    const known = (R.mission.known || []).map((c) => ({ cell: c, by: "mission", t: null, conf: 1 }));
    const found = R.points.filter((p) => p.t <= t);
    const visits = new Map(R.visits.filter((v) => v.t <= t).map((v) => [v.cell.join(","), v]));
    const points = new Map();
    for (const p of known.concat(found)) if (!points.has(p.cell.join(","))) points.set(p.cell.join(","), { ...p });
    for (const p of points.values()) { const v = visits.get(p.cell.join(",")); p.visited_by = v ? v.by : null; p.visited_t = v ? v.t : null; }
    S.drones = drones; S.tracks = tracks; S.points = [...points.values()];
    const rep = R.report || {};
    S.progress = { optimum: rep.optimum, bound: rep.maxmin_bound, cover_steps: t >= R.t1 ? rep.cover_steps : null };
    $("log").innerHTML = ""; S.lastSeq = 0;
    addLog(R.log.filter((e) => e.t <= t));
    $("slider").value = t; $("replay-time").textContent = `${when(t)} (+${(t - R.t0).toFixed(1)} s)`;
    S.dirty = true; panels();
  }
  async function replay() {
    const res = await fetch(withToken("/api/replay"));
    const R = await res.json();
    if (!res.ok) { showError(R.error || "cannot load the replay"); return; }
    S.replay = R; S.mission = R.mission;
    $("replay-bar").hidden = false;
    const sl = $("slider"); sl.min = R.t0; sl.max = R.t1; sl.step = 0.05;
    sl.oninput = () => replayAt(Number(sl.value));
    $("play").onclick = () => { S.playing = !S.playing; $("play").textContent = S.playing ? "pause" : "play"; };
    let prev = performance.now();
    setInterval(() => {
      const now = performance.now(), dt = (now - prev) / 1000; prev = now;
      if (!S.playing) return;
      const t = Math.min(R.t1, S.rt + dt * Number($("speed").value));
      replayAt(t);
      if (t >= R.t1) { S.playing = false; $("play").textContent = "play"; }
    }, 100);
    fit(); replayAt(R.t0);
  }

  // ---- map interaction ----------------------------------------------------------------
  let drag = null;
  canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (e) => {
    if (!drag || !S.view) return;
    const dpr = window.devicePixelRatio || 1;
    S.view.x -= ((e.clientX - drag[0]) * dpr) / S.view.s; S.view.y -= ((e.clientY - drag[1]) * dpr) / S.view.s;
    drag = [e.clientX, e.clientY]; S.dirty = true;
  });
  canvas.addEventListener("wheel", (e) => {
    if (!S.view) return;
    e.preventDefault();
    const f = Math.exp(-e.deltaY / 500), dpr = window.devicePixelRatio || 1, r = canvas.getBoundingClientRect();
    const ox = ((e.clientX - r.left) * dpr - canvas.width / 2) / S.view.s, oy = ((e.clientY - r.top) * dpr - canvas.height / 2) / S.view.s;
    S.view.x += ox - ox / f; S.view.y += oy - oy / f; S.view.s *= f; S.dirty = true;
  }, { passive: false });
  $("fit").onclick = fit;
  $("start").onclick = start;
  $("abort-all").onclick = () => abort("");
  $("drones").addEventListener("click", (e) => { const b = e.target.closest("button.abort-one"); if (b) abort(b.dataset.drone); });
  window.addEventListener("resize", resize);

  async function main() {
    resize(); requestAnimationFrame(loop);
    try {
      const res = await fetch(withToken("/api/config"));
      S.cfg = await res.json();
      if (!res.ok) { showError(S.cfg.error || `HTTP ${res.status}`); return; }
    } catch (e) { showError("the server cannot be reached"); return; }
    $("controls").hidden = !S.cfg.control;
    const badge = $("mode-badge");
    badge.textContent = S.cfg.mode === "replay" ? "replay" : S.cfg.control ? "control enabled" : "read-only";
    badge.className = "badge" + (S.cfg.control ? " control" : "");
    $("title").textContent = S.cfg.prefix ? `swarm-companion · ${S.cfg.prefix}` : "swarm-companion";
    if (S.cfg.mode === "replay") await replay(); else live();
  }
  main();
})();
