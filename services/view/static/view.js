// swarm view: the page. Plain JavaScript, no build step. The server (services/view/server.py) streams
// frames over /ws at most 20 per second; this page merges them into `model` and draws on the next
// animation frame. window.swarmView is a read-only snapshot of what was drawn last (for tests and
// the curious): every robot with the world coordinates it was drawn from and the canvas coordinates
// (CSS pixels) it was drawn at, the transform between the two, the RMSE curve's length, the number of
// belief ellipses drawn, the processes alive, and frame rates.
(function () {
  "use strict";

  const params = new URLSearchParams(location.search);
  const CONTINUOUS = params.get("render") === "continuous"; // benchmarks: draw every animation frame
  const ROBOT_RADIUS = 0.065; // [m] a Khepera III
  const CONVERGED = 0.2; // [m] the summaries' threshold
  const RMSE_KEEP = 6000;
  const COLORS = { sim: "#2563eb", tracker: "#ea580c", replay: "#6b7280", dead: "#dc2626", stale: "#d97706", grid: "#e5e7eb", axis: "#c7ccd4", ink: "#1d2330", muted: "#6b7280" };

  const $ = (id) => document.getElementById(id);
  const arena = $("arena");
  const rmseCanvas = $("rmse");
  const allBox = $("all-beliefs");
  const trailBox = $("trails");
  const pauseButton = $("pause");

  const model = {
    swarm: "", t: null, rtf: null, clock: false,
    robots: [], // the latest frame's: {name, source, t, x, y, theta, agent, stale, silent}
    trails: new Map(), // name -> [[t, x, y], ...]
    beliefs: new Map(), // observer -> [[neighbour, cx, cy, major, minor, angle], ...] in the arena frame
    rmse: [], // [[t, rmse], ...]
    health: null, ellipses: 0, trailSeconds: 10,
  };
  let shown = model; // what is drawn: the live model, or a copy of it taken when paused
  const ui = { connected: false, paused: false, selected: null, bounds: null, dirty: true };
  const stats = { framesIn: 0, framesAt: [], drawsAt: [], drawMs: [], draws: 0 };
  const rendered = new Map(); // "robot/role" -> {alive, changedAt}: what the health panel shows, and since when
  let drawn = { robots: [], transform: null, ellipses: 0 };
  let snapshot = Object.freeze({ connected: false, robots: Object.freeze([]) });

  Object.defineProperty(window, "swarmView", { get: () => snapshot, enumerable: true, configurable: false });

  // ------------------------------------------------------------------ the stream

  function connect() {
    const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws");
    ws.onopen = () => { ui.connected = true; ui.dirty = true; };
    ws.onmessage = (ev) => { merge(JSON.parse(ev.data)); };
    ws.onclose = () => { ui.connected = false; ui.dirty = true; setTimeout(connect, 1000); };
    ws.onerror = () => ws.close();
  }

  function merge(m) {
    const now = performance.now();
    stats.framesIn += 1;
    stats.framesAt.push(now);
    perSecond(stats.framesAt, now); // bounded even while nothing is drawn (a hidden tab)
    if (m.reset) { // a new connection, or a new run: everything comes again
      model.beliefs.clear();
      model.trails = new Map();
    }
    model.trailSeconds = m.trail_seconds || 10;
    if (m.rmse_reset) model.rmse = [];
    for (const p of m.rmse) model.rmse.push(p);
    if (model.rmse.length > RMSE_KEEP) model.rmse.splice(0, model.rmse.length - RMSE_KEEP);
    for (const [obs, list] of Object.entries(m.beliefs)) {
      if (list.length) model.beliefs.set(obs, list); else model.beliefs.delete(obs);
    }
    for (const [name, [whole, pts]] of Object.entries(m.trails)) { // the server's trail points, a point every 0.1 s
      const tr = whole ? [] : model.trails.get(name) || [];
      for (const p of pts) tr.push(p);
      model.trails.set(name, tr);
    }
    model.robots = m.robots.map((r) => ({ name: r[0], source: r[1], t: r[2], x: r[3], y: r[4], theta: r[5], agent: r[6], stale: !!r[7], silent: !!r[8] }));
    for (const r of model.robots) {
      const tr = model.trails.get(r.name);
      if (!tr) continue;
      let cut = 0;
      while (cut < tr.length && tr[cut][0] < r.t - model.trailSeconds) cut++;
      if (cut) tr.splice(0, cut);
    }
    model.swarm = m.swarm; model.t = m.t; model.rtf = m.rtf; model.clock = m.clock;
    model.health = m.health; model.ellipses = m.ellipses;
    ui.dirty = true;
  }

  // ------------------------------------------------------------------ geometry

  function worldBounds() {
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    const add = (x, y) => { if (x < x0) x0 = x; if (x > x1) x1 = x; if (y < y0) y0 = y; if (y > y1) y1 = y; };
    for (const r of shown.robots) add(r.x, r.y);
    for (const tr of shown.trails.values()) for (const p of tr) add(p[1], p[2]);
    if (!isFinite(x0)) return null;
    const pad = 0.4;
    return { x0: x0 - pad, x1: x1 + pad, y0: y0 - pad, y1: y1 + pad };
  }

  function growBounds() {
    const b = worldBounds();
    if (!b) return;
    if (!ui.bounds) {
      // at least 2 m across, centred on the robots
      const cx = (b.x0 + b.x1) / 2, cy = (b.y0 + b.y1) / 2;
      const hw = Math.max(1, (b.x1 - b.x0) / 2), hh = Math.max(1, (b.y1 - b.y0) / 2);
      ui.bounds = { x0: cx - hw, x1: cx + hw, y0: cy - hh, y1: cy + hh };
      return;
    }
    const u = ui.bounds; // grows only, so the view does not jump while robots move; "fit" starts again
    ui.bounds = { x0: Math.min(u.x0, b.x0), x1: Math.max(u.x1, b.x1), y0: Math.min(u.y0, b.y0), y1: Math.max(u.y1, b.y1) };
  }

  function sizeCanvas(c) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, c.clientWidth), h = Math.max(1, c.clientHeight);
    if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
      c.width = Math.round(w * dpr);
      c.height = Math.round(h * dpr);
    }
    const ctx = c.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return { ctx, w, h };
  }

  function hue(name) {
    const i = shown.robots.findIndex((r) => r.name === name);
    return `hsl(${((i < 0 ? 0 : i) * 137.508) % 360}, 70%, 42%)`;
  }

  // ------------------------------------------------------------------ drawing

  function drawArena() {
    const { ctx, w, h } = sizeCanvas(arena);
    ctx.clearRect(0, 0, w, h);
    growBounds();
    const b = ui.bounds || { x0: -1.5, x1: 1.5, y0: -1.5, y1: 1.5 };
    const pad = 18;
    const scale = Math.min((w - 2 * pad) / (b.x1 - b.x0), (h - 2 * pad) / (b.y1 - b.y0));
    const ox = w / 2 - scale * (b.x0 + b.x1) / 2;
    const oy = h / 2 + scale * (b.y0 + b.y1) / 2;
    const X = (x) => ox + x * scale;
    const Y = (y) => oy - y * scale;

    // the metre grid over the whole canvas
    const step = scale >= 25 ? 1 : scale >= 5 ? 5 : 10;
    const gx0 = Math.floor((0 - ox) / scale / step) * step, gx1 = Math.ceil((w - ox) / scale / step) * step;
    const gy0 = Math.floor((oy - h) / scale / step) * step, gy1 = Math.ceil(oy / scale / step) * step;
    ctx.lineWidth = 1;
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = COLORS.muted;
    for (let gx = gx0; gx <= gx1; gx += step) {
      ctx.strokeStyle = gx === 0 ? COLORS.axis : COLORS.grid;
      ctx.beginPath(); ctx.moveTo(X(gx), 0); ctx.lineTo(X(gx), h); ctx.stroke();
      ctx.fillText(`${gx} m`, X(gx) + 3, h - 4);
    }
    for (let gy = gy0; gy <= gy1; gy += step) {
      ctx.strokeStyle = gy === 0 ? COLORS.axis : COLORS.grid;
      ctx.beginPath(); ctx.moveTo(0, Y(gy)); ctx.lineTo(w, Y(gy)); ctx.stroke();
      ctx.fillText(`${gy} m`, 3, Y(gy) - 3);
    }

    // trails, fading with age in five bands
    if (trailBox.checked) {
      ctx.lineWidth = 1.5;
      for (const r of shown.robots) {
        const tr = shown.trails.get(r.name);
        if (!tr || !tr.length) continue;
        ctx.strokeStyle = COLORS[r.source] || COLORS.replay;
        for (let band = 0; band < 5; band++) {
          ctx.globalAlpha = 0.12 + 0.14 * band;
          ctx.beginPath();
          let open = false;
          for (let k = 1; k < tr.length; k++) {
            const age = r.t - tr[k][0];
            const inBand = Math.min(4, Math.floor((1 - age / shown.trailSeconds) * 5)) === band;
            if (!inBand) { open = false; continue; }
            if (!open) { ctx.moveTo(X(tr[k - 1][1]), Y(tr[k - 1][2])); open = true; }
            ctx.lineTo(X(tr[k][1]), Y(tr[k][2]));
          }
          if (band === 4) { ctx.moveTo(X(tr[tr.length - 1][1]), Y(tr[tr.length - 1][2])); ctx.lineTo(X(r.x), Y(r.y)); }
          ctx.stroke();
        }
      }
      ctx.globalAlpha = 1;
    }

    // beliefs: the 2-sigma ellipse and the mean of each neighbour, in the observer's colour
    let ellipses = 0;
    const observers = ui.selected ? [ui.selected] : allBox.checked ? [...shown.beliefs.keys()] : [];
    const byName = new Map(shown.robots.map((r) => [r.name, r]));
    for (const obs of observers) {
      const list = shown.beliefs.get(obs);
      if (!list) continue;
      const color = hue(obs);
      ctx.strokeStyle = color;
      ctx.fillStyle = color;
      ctx.lineWidth = 1;
      ctx.globalAlpha = ui.selected ? 0.9 : 0.55;
      ctx.beginPath();
      for (const e of list) {
        const cx = X(e[1]), cy = Y(e[2]);
        ctx.moveTo(cx + Math.max(0.5, e[3] * scale) * Math.cos(-e[5]), cy + Math.max(0.5, e[3] * scale) * Math.sin(-e[5]));
        ctx.ellipse(cx, cy, Math.max(0.5, e[3] * scale), Math.max(0.5, e[4] * scale), -e[5], 0, 2 * Math.PI);
        ctx.moveTo(cx - 3, cy); ctx.lineTo(cx + 3, cy); ctx.moveTo(cx, cy - 3); ctx.lineTo(cx, cy + 3);
        ellipses += 1;
      }
      ctx.stroke();
      const o = byName.get(obs);
      if (ui.selected && o) { // who believes what: a line from the observer to each mean
        ctx.setLineDash([3, 4]);
        ctx.beginPath();
        for (const e of list) { ctx.moveTo(X(o.x), Y(o.y)); ctx.lineTo(X(e[1]), Y(e[2])); }
        ctx.stroke();
        ctx.setLineDash([]);
      }
    }
    ctx.globalAlpha = 1;

    // robots
    const robots = [];
    const rad = Math.max(5, ROBOT_RADIUS * scale);
    for (const r of shown.robots) {
      const px = X(r.x), py = Y(r.y);
      ctx.globalAlpha = r.silent ? 0.35 : 1;
      ctx.beginPath();
      ctx.arc(px, py, rad, 0, 2 * Math.PI);
      if (r.source === "tracker") {
        ctx.fillStyle = "#fff"; ctx.fill();
        ctx.lineWidth = 3; ctx.strokeStyle = COLORS.tracker; ctx.stroke();
      } else {
        ctx.fillStyle = COLORS[r.source] || COLORS.replay; ctx.fill();
      }
      ctx.lineWidth = 2;
      ctx.strokeStyle = r.source === "tracker" ? COLORS.tracker : "#fff";
      ctx.beginPath(); // the heading
      ctx.moveTo(px, py);
      ctx.lineTo(px + Math.cos(-r.theta) * rad * 1.0, py + Math.sin(-r.theta) * rad * 1.0);
      ctx.stroke();
      ctx.strokeStyle = COLORS.ink; ctx.lineWidth = 1.5;
      ctx.beginPath();
      ctx.moveTo(px + Math.cos(-r.theta) * rad, py + Math.sin(-r.theta) * rad);
      ctx.lineTo(px + Math.cos(-r.theta) * rad * 1.7, py + Math.sin(-r.theta) * rad * 1.7);
      ctx.stroke();
      if (r.stale) {
        ctx.setLineDash([3, 3]); ctx.strokeStyle = COLORS.stale; ctx.lineWidth = 2;
        ctx.beginPath(); ctx.arc(px, py, rad + 5, 0, 2 * Math.PI); ctx.stroke(); ctx.setLineDash([]);
      }
      if (r.name === ui.selected) {
        ctx.strokeStyle = COLORS.ink; ctx.lineWidth = 2;
        ctx.beginPath(); ctx.arc(px, py, rad + 9, 0, 2 * Math.PI); ctx.stroke();
      }
      if (r.agent === 0) { // its agent's token is gone
        ctx.strokeStyle = COLORS.dead; ctx.lineWidth = 3;
        const d = rad * 0.9;
        ctx.beginPath(); ctx.moveTo(px - d, py - d); ctx.lineTo(px + d, py + d); ctx.moveTo(px + d, py - d); ctx.lineTo(px - d, py + d); ctx.stroke();
      }
      ctx.globalAlpha = 1;
      ctx.fillStyle = hue(r.name);
      ctx.font = "600 12px system-ui, sans-serif";
      ctx.fillText(r.name, px + rad + 4, py - rad - 2);
      robots.push(Object.freeze({ name: r.name, source: r.source, t: r.t, x: r.x, y: r.y, theta: r.theta, px, py, agent: r.agent, stale: r.stale, silent: r.silent }));
    }
    if (!shown.robots.length) {
      ctx.fillStyle = COLORS.muted; ctx.font = "14px system-ui, sans-serif";
      ctx.fillText(ui.connected ? "waiting for poses on the bus…" : "connecting to the viewer…", 20, 30);
    }
    drawn = { robots, transform: Object.freeze({ scale, ox, oy }), ellipses, radius: rad };
  }

  function drawRmse() {
    const { ctx, w, h } = sizeCanvas(rmseCanvas);
    ctx.clearRect(0, 0, w, h);
    const pts = shown.rmse;
    const l = 38, r = 8, t = 8, bm = 18;
    ctx.strokeStyle = COLORS.axis; ctx.lineWidth = 1;
    ctx.strokeRect(l, t, w - l - r, h - t - bm);
    ctx.font = "11px system-ui, sans-serif"; ctx.fillStyle = COLORS.muted;
    if (!pts.length) { ctx.fillText("no RMSE yet", l + 8, t + 16); $("rmse-now").textContent = ""; return; }
    const ta = pts[0][0], tb = Math.max(pts[pts.length - 1][0], ta + 1);
    let vmax = CONVERGED * 1.5;
    for (const p of pts) if (p[1] > vmax) vmax = p[1];
    vmax *= 1.08;
    const X = (x) => l + (x - ta) / (tb - ta) * (w - l - r);
    const Y = (v) => h - bm - v / vmax * (h - t - bm);
    ctx.setLineDash([4, 4]); ctx.strokeStyle = COLORS.stale;
    ctx.beginPath(); ctx.moveTo(l, Y(CONVERGED)); ctx.lineTo(w - r, Y(CONVERGED)); ctx.stroke(); ctx.setLineDash([]);
    ctx.fillText(`${vmax.toFixed(2)} m`, 2, t + 9);
    ctx.fillText("0", l - 10, h - bm);
    ctx.fillText(`${CONVERGED} m`, 2, Y(CONVERGED) + 4);
    ctx.fillText(fmtTime(ta), l, h - 4);
    const right = fmtTime(tb);
    ctx.fillText(right, w - r - ctx.measureText(right).width, h - 4);
    ctx.strokeStyle = COLORS.sim; ctx.lineWidth = 1.5;
    ctx.beginPath();
    const stride = Math.max(1, Math.floor(pts.length / Math.max(1, w - l - r))); // about a point per pixel
    for (let k = 0; k < pts.length; k += stride) {
      if (k === 0) ctx.moveTo(X(pts[k][0]), Y(pts[k][1])); else ctx.lineTo(X(pts[k][0]), Y(pts[k][1]));
    }
    const last = pts[pts.length - 1];
    ctx.lineTo(X(last[0]), Y(last[1]));
    ctx.stroke();
    $("rmse-now").textContent = `${last[1].toFixed(3)} m at ${fmtTime(last[0])}`;
  }

  function fmtTime(t) {
    if (t === null || t === undefined) return "–";
    if (t > 1e6) return new Date(t * 1000).toLocaleTimeString(); // a tracker's Unix time
    return `${t.toFixed(1)} s`;
  }

  function text(el, s) { if (el.textContent !== s) el.textContent = s; }

  function drawHealth() {
    const hl = shown.health;
    text($("swarm"), shown.swarm || "…");
    text($("time"), fmtTime(shown.t) + (shown.clock ? " (lockstep)" : ""));
    text($("rtf"), shown.rtf === null || shown.rtf === undefined ? "–" : `${shown.rtf.toFixed(2)}×`);
    const conn = $("conn");
    const state = !ui.connected ? "down" : ui.paused ? "paused" : "up";
    conn.className = `conn ${state}`;
    text(conn, { down: "disconnected", paused: "paused", up: "live" }[state]);
    text($("selection"), ui.selected ? `showing ${ui.selected}'s beliefs (click it again for all)` : "");
    if (!hl) return;
    const roles = Object.entries(hl.roles);
    const rolesEl = $("roles");
    text(rolesEl, roles.length ? roles.map(([k, v]) => `${k} ${v}`).join(" · ") : "none");
    rolesEl.dataset.agents = String(hl.roles.agent || 0);
    text($("rates"), Object.entries(hl.rates).map(([k, v]) => `${k} ${v.toFixed(1)}/s`).join(" · ") || "–");
    const rej = $("rejected");
    text(rej, hl.rejected ? `${hl.rejected} (${Object.entries(hl.rejected_by).map(([k, v]) => `${k} ${v}`).join(", ")})` : "0");
    rej.dataset.count = String(hl.rejected); rej.className = hl.rejected ? "bad" : "";
    const gaps = $("gaps");
    text(gaps, hl.gaps ? `${hl.gaps} (${Object.entries(hl.gaps_by).filter(([, v]) => v).map(([k, v]) => `${k} ${v}`).join(", ")})` : "0");
    gaps.dataset.count = String(hl.gaps); gaps.className = hl.gaps ? "warn" : "";
    const stale = $("stale");
    text(stale, hl.stale.length ? hl.stale.join(", ") : "none");
    stale.dataset.count = String(hl.stale.length); stale.className = hl.stale.length ? "warn" : "";
    const now = Date.now();
    const body = $("procs").tBodies[0];
    const rows = [];
    for (const [robot, role, alive, age] of hl.procs) {
      const key = `${robot}/${role}`;
      const prev = rendered.get(key);
      if (!prev || prev.alive !== alive) rendered.set(key, { alive, changedAt: now });
      let tr = body.querySelector(`tr[data-key="${CSS.escape(key)}"]`);
      if (!tr) {
        tr = document.createElement("tr");
        tr.dataset.key = key; tr.dataset.robot = robot; tr.dataset.role = role;
        for (const cls of ["name", "state", "age"]) { const td = document.createElement("td"); td.className = cls; tr.appendChild(td); }
        tr.cells[0].textContent = key;
      }
      tr.className = alive ? "alive" : "dead";
      tr.dataset.alive = String(alive);
      text(tr.cells[1], alive ? "alive" : "dead");
      text(tr.cells[2], `${age < 60 ? age.toFixed(0) + " s" : (age / 60).toFixed(0) + " min"}`);
      rows.push(tr);
    }
    rows.forEach((tr, i) => { if (body.children[i] !== tr) body.insertBefore(tr, body.children[i] || null); });
    while (body.children.length > rows.length) body.removeChild(body.lastChild);
    $("no-tokens").hidden = hl.procs.length > 0 || !shown.robots.length;
  }

  function render() {
    const t0 = performance.now();
    drawArena();
    drawRmse();
    drawHealth();
    const dt = performance.now() - t0;
    stats.draws += 1;
    stats.drawsAt.push(t0);
    stats.drawMs.push(dt);
    if (stats.drawMs.length > 120) stats.drawMs.shift();
    publish();
  }

  function perSecond(list, now) {
    while (list.length && list[0] < now - 1000) list.shift();
    return list.length;
  }

  function publish() {
    const now = performance.now();
    const ms = [...stats.drawMs].sort((a, b) => a - b);
    const hl = shown.health || { roles: {}, procs: [], rejected: 0, gaps: 0, stale: [], rates: {} };
    const procs = hl.procs.map(([robot, role, alive]) => Object.freeze({ robot, role, alive, changedAt: (rendered.get(`${robot}/${role}`) || {}).changedAt }));
    snapshot = Object.freeze({
      connected: ui.connected,
      paused: ui.paused,
      swarm: shown.swarm,
      t: shown.t,
      rtf: shown.rtf,
      selected: ui.selected,
      showAll: allBox.checked,
      robots: Object.freeze(drawn.robots),
      transform: drawn.transform, // CSS pixels: px = ox + x * scale, py = oy - y * scale
      robotRadiusPx: drawn.radius,
      rmseLength: shown.rmse.length,
      rmseLast: shown.rmse.length ? Object.freeze(shown.rmse[shown.rmse.length - 1].slice()) : null,
      ellipseCount: drawn.ellipses,
      ellipsesReceived: shown.ellipses,
      alive: Object.freeze({ ...hl.roles }),
      procs: Object.freeze(procs),
      health: Object.freeze({ rejected: hl.rejected, gaps: hl.gaps, stale: Object.freeze([...hl.stale]), rates: Object.freeze({ ...hl.rates }) }),
      framesReceived: stats.framesIn,
      framesPerSecond: perSecond(stats.framesAt, now),
      draws: stats.draws,
      drawsPerSecond: perSecond(stats.drawsAt, now),
      drawMs: ms.length ? ms.reduce((a, b) => a + b, 0) / ms.length : null,
      drawMsP95: ms.length ? ms[Math.min(ms.length - 1, Math.floor(ms.length * 0.95))] : null,
    });
    const d = document.body.dataset;
    d.connected = String(ui.connected);
    d.paused = String(ui.paused);
    d.robots = String(drawn.robots.length);
    d.aliveAgents = String(hl.roles.agent || 0);
    d.ellipses = String(drawn.ellipses);
    d.rmsePoints = String(shown.rmse.length);
  }

  function loop() {
    if (CONTINUOUS || (ui.dirty && !ui.paused)) {
      ui.dirty = false;
      render();
    } else if (ui.dirty && ui.paused) {
      // paused: the arena and the plot stay as they are; the header says so
      ui.dirty = false;
      drawHealthHeaderOnly();
    }
    requestAnimationFrame(loop);
  }

  function drawHealthHeaderOnly() {
    const conn = $("conn");
    const state = !ui.connected ? "down" : "paused";
    conn.className = `conn ${state}`;
    text(conn, state === "down" ? "disconnected" : "paused");
    snapshot = Object.freeze({ ...snapshot, paused: ui.paused, connected: ui.connected, framesReceived: stats.framesIn });
    document.body.dataset.paused = String(ui.paused);
  }

  // ------------------------------------------------------------------ interaction

  arena.addEventListener("click", (ev) => {
    const box = arena.getBoundingClientRect();
    const x = ev.clientX - box.left, y = ev.clientY - box.top;
    let best = null, bestD = Infinity;
    for (const r of drawn.robots) {
      const d = Math.hypot(r.px - x, r.py - y);
      if (d < bestD) { best = r; bestD = d; }
    }
    if (best && bestD <= (drawn.radius || 5) + 8 && best.name !== ui.selected) {
      ui.selected = best.name;
      allBox.checked = false;
    } else {
      ui.selected = null;
      allBox.checked = true;
    }
    ui.dirty = true;
    if (ui.paused) render(); // a paused view still answers clicks
  });
  allBox.addEventListener("change", () => { if (allBox.checked) ui.selected = null; ui.dirty = true; if (ui.paused) render(); });
  trailBox.addEventListener("change", () => { ui.dirty = true; if (ui.paused) render(); });
  function frozenCopy(m) {
    const trails = new Map();
    for (const [k, v] of m.trails) trails.set(k, v.slice());
    return { ...m, robots: m.robots.slice(), trails, beliefs: new Map(m.beliefs), rmse: m.rmse.slice() };
  }
  pauseButton.addEventListener("click", () => {
    ui.paused = !ui.paused;
    shown = ui.paused ? frozenCopy(model) : model;
    pauseButton.textContent = ui.paused ? "resume" : "pause";
    pauseButton.setAttribute("aria-pressed", String(ui.paused));
    ui.dirty = true;
  });
  $("fit").addEventListener("click", () => { ui.bounds = null; ui.dirty = true; if (ui.paused) render(); });
  window.addEventListener("keydown", (ev) => { if (ev.key === " " && ev.target === document.body) { ev.preventDefault(); pauseButton.click(); } });
  new ResizeObserver(() => { ui.dirty = true; }).observe(arena);

  connect();
  requestAnimationFrame(loop);
})();
