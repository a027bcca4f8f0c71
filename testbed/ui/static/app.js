// testbed dashboard page: draws what the server pushes on /events (Server-Sent Events).
// The server does the geometry (testbed.model); this page only draws, in the table frame
// (metres, x right, y up), to scale. Redraws are coalesced with requestAnimationFrame, so
// 50 Hz state (or a replay faster than real time) costs one drawing per display frame.
"use strict";

(() => {
  const PHASE_COLORS = {
    init: "#a8a29e", alignment: "#60a5fa", acquisition: "#f59e0b", task: "#34d399",
    hold: "#facc15", abort: "#f87171", done: "#a78bfa",
  };
  const EST = { fill: "#4a6f9c", link: "#2f4b6e", joint: "#1e3a5f", gripper: "#111827", rod: "#b45309" };
  const TRUTH = "#f97316";
  const PANEL_PERIOD_MS = 200; // DOM panels at 5 Hz; the canvases at the display's rate
  const FRAME_SAMPLES = 300;

  const $ = (id) => document.getElementById(id);
  const stats = {
    frames: 0, meanFrameMs: 0, p95FrameMs: 0, messages: 0, lastStateT: null,
    dpPoints: 0, baseX: null, baseY: null, phase: null, step: null, resyncs: 0, meanIntervalMs: 0,
  };
  window.dashboardStats = stats;

  // -- what the page knows ---------------------------------------------------------------
  const S = {
    cfg: null, session: { lab: false, can_command: false }, state: null, truth: null,
    maneuver: null, setpoint: null, phases: [], health: null, alive: {}, status: null,
    target: null, connection: { text: "connecting…", ok: false }, serverStats: null,
  };

  class Series {
    constructor() { this.t = []; this.v = []; }
    push(t, v) { this.t.push(t); this.v.push(v === null || v === undefined ? NaN : v); }
    trim(tmin) {
      let i = 0;
      while (i < this.t.length && this.t[i] < tmin) i++;
      if (i > 256 || (i > 0 && i === this.t.length)) { this.t.splice(0, i); this.v.splice(0, i); }
    }
    clear() { this.t.length = 0; this.v.length = 0; }
  }
  const ERROR_KEYS = ["dp1_m", "dp2_m", "dn_rad", "base_speed_mps", "clearance_m", "gas_Ns"];
  const series = Object.fromEntries(ERROR_KEYS.map((k) => [k, new Series()]));
  let lastErrorT = -Infinity;

  const PLOTS = [
    { id: "plot-dp", lines: [{ key: "dp1_m", label: "Δp1", color: "#2563eb", scale: 1e3 },
      { key: "dp2_m", label: "Δp2", color: "#dc2626", scale: 1e3 }], zero: true },
    { id: "plot-dn", lines: [{ key: "dn_rad", label: "Δn", color: "#7c3aed", scale: 180 / Math.PI }] },
    { id: "plot-speed", lines: [{ key: "base_speed_mps", label: "speed", color: "#0891b2", scale: 1e3 }],
      zero: true, limit: () => S.cfg && S.cfg.limits.base_speed * 1e3 },
    { id: "plot-clearance", lines: [{ key: "clearance_m", label: "clearance", color: "#059669", scale: 1e3 }],
      zero: true, limit: () => S.cfg && S.cfg.boundary_layer * 1e3 },
    { id: "plot-gas", lines: [{ key: "gas_Ns", label: "gas", color: "#92400e", scale: 1 }], zero: true },
  ];

  function resetRun() {
    S.state = null; S.truth = null; S.maneuver = null; S.setpoint = null; S.phases = []; S.health = null;
    for (const s of Object.values(series)) s.clear();
    lastErrorT = -Infinity;
    $("events").replaceChildren();
  }

  // -- messages ----------------------------------------------------------------------------
  function onError(p) {
    if (p.t < lastErrorT - 1.0) { for (const s of Object.values(series)) s.clear(); }
    lastErrorT = p.t;
    for (const k of ERROR_KEYS) series[k].push(p.t, p.errors[k]);
  }

  function onEvent(p) {
    const li = document.createElement("li");
    li.className = p.kind;
    const detail = p.detail && Object.keys(p.detail).length ? " " + JSON.stringify(p.detail) : "";
    li.textContent = `${p.t.toFixed(3)}  ${p.kind}: ${p.reason}${detail}`;
    const list = $("events");
    list.prepend(li);
    while (list.childElementCount > 200) list.lastElementChild.remove();
  }

  function handle(it) {
    const p = it.p;
    stats.messages += 1;
    switch (it.k) {
      case "snapshot": {
        resetRun();
        S.cfg = p.config;
        S.target = p.config.target ? { pose: p.config.target, rod: p.config.target_rod } : null;
        S.alive = p.alive; S.status = p.status; S.connection = p.connection;
        const last = p.last || {};
        S.state = last.state || null; S.truth = last.truth || null; S.health = last.health || null;
        if (last["control/setpoint"]) onSetpoint(last["control/setpoint"]);
        S.phases = p.phases.slice();
        for (const e of p.errors) onError(e);
        for (const e of p.events) onEvent(e);
        if (S.state) stats.lastStateT = S.state.t;
        $("robot").textContent = S.cfg.robot;
        stats.resyncs += 1;
        break;
      }
      case "state":
        if (S.state && p.t < S.state.t - 1.0) resetRun(); // a new run, or a replay started over
        S.state = p; stats.lastStateT = p.t; break;
      case "truth": S.truth = p; break;
      case "control/setpoint": onSetpoint(p); break;
      case "control/errors": onError(p); break;
      case "control/phase": S.phases.push(p); break;
      case "events": onEvent(p); break;
      case "health": S.health = p; break;
      case "alive": S.alive = p; break;
      case "status": S.status = p; break;
      case "target": S.target = p.pose ? p : null; break;
      case "connection": S.connection = p; break;
      case "stats": S.serverStats = p; break;
      default: break;
    }
  }

  function onSetpoint(p) { S.setpoint = p; S.maneuver = p.maneuver || null; }

  function connect() {
    const es = new EventSource("/events");
    es.onmessage = (e) => {
      let doc;
      try { doc = JSON.parse(e.data); } catch (err) { return; }
      for (const it of doc.items) handle(it);
      schedule();
    };
    es.onerror = () => { S.connection = { text: "stream lost, reconnecting…", ok: false }; schedule(); };
  }

  // -- drawing: coalesced ------------------------------------------------------------------
  let pending = false;
  let lastPanels = 0;
  let lastFrameAt = null;
  const frameMs = [];
  const intervals = [];
  function schedule() { if (!pending) { pending = true; requestAnimationFrame(frame); } }

  function frame(now) {
    pending = false;
    const t0 = performance.now();
    if (S.cfg) {
      drawView();
      for (const pl of PLOTS) drawPlot(pl);
    }
    if (t0 - lastPanels >= PANEL_PERIOD_MS) { lastPanels = t0; updatePanels(); }
    const dt = performance.now() - t0;
    stats.frames += 1;
    push(frameMs, dt);
    if (lastFrameAt !== null) push(intervals, now - lastFrameAt);
    lastFrameAt = now;
    stats.meanFrameMs = mean(frameMs);
    stats.p95FrameMs = quantile(frameMs, 0.95);
    stats.meanIntervalMs = mean(intervals);
  }
  function push(a, v) { a.push(v); if (a.length > FRAME_SAMPLES) a.shift(); }
  function mean(a) { return a.length ? a.reduce((x, y) => x + y, 0) / a.length : 0; }
  function quantile(a, q) {
    if (!a.length) return 0;
    const s = a.slice().sort((x, y) => x - y);
    return s[Math.min(s.length - 1, Math.floor(q * s.length))];
  }

  function fit(canvas) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
    const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    return { w, h, dpr };
  }

  function poly(ctx, pts) {
    ctx.beginPath();
    ctx.moveTo(pts[0][0], pts[0][1]);
    for (let i = 1; i < pts.length; i++) ctx.lineTo(pts[i][0], pts[i][1]);
    ctx.closePath();
  }
  function seg(ctx, a, b) { ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke(); }
  function disc(ctx, c, r) { ctx.beginPath(); ctx.arc(c[0], c[1], r, 0, 2 * Math.PI); ctx.fill(); }

  function drawView() {
    const canvas = $("view");
    const { w, h } = fit(canvas);
    const ctx = canvas.getContext("2d");
    const cfg = S.cfg;
    const [sx, sy] = cfg.table.size;
    const margin = 0.2;
    const k = Math.min(w / (sx + 2 * margin), h / (sy + 2 * margin)); // px per metre
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, w, h);
    ctx.setTransform(k, 0, 0, -k, w / 2, h / 2); // table frame: metres, y up
    ctx.lineJoin = "round"; ctx.lineCap = "round";
    const px = 1 / k;

    // table and keep-out margin
    ctx.fillStyle = "#fca5a5";
    ctx.fillRect(-sx / 2, -sy / 2, sx, sy);
    const ko = cfg.table.keep_out;
    ctx.fillStyle = "#d1d5db";
    ctx.fillRect(-sx / 2 + ko, -sy / 2 + ko, sx - 2 * ko, sy - 2 * ko);
    ctx.strokeStyle = "#9ca3af"; ctx.lineWidth = px;
    ctx.setLineDash([]);
    for (let x = Math.ceil(-sx / 2); x <= sx / 2; x += 0.5) seg(ctx, [x, -sy / 2], [x, sy / 2]);
    for (let y = Math.ceil(-sy / 2); y <= sy / 2; y += 0.5) seg(ctx, [-sx / 2, y], [sx / 2, y]);

    const st = S.state;
    const view = st && st.view;
    // clearance boundary layer around the rod (before the grasp the robot stays outside it)
    if (view && view.rod && !st.grasped && cfg.boundary_layer > 0) {
      ctx.fillStyle = "#fde68a"; ctx.strokeStyle = "#fde68a"; ctx.lineWidth = 2 * cfg.boundary_layer;
      poly(ctx, view.rod); ctx.fill(); ctx.stroke();
    }
    // target pose of the rod
    if (S.target && S.target.rod) {
      ctx.strokeStyle = "#16a34a"; ctx.lineWidth = 2 * px; ctx.setLineDash([6 * px, 4 * px]);
      poly(ctx, S.target.rod); ctx.stroke();
      ctx.setLineDash([]);
    }
    // planned straight line of the base centroid (the maneuver under way)
    const path = S.setpoint && S.setpoint.view && S.setpoint.view.path;
    if (path) {
      const [a, b] = path;
      ctx.strokeStyle = "#c026d3"; ctx.lineWidth = 2 * px; ctx.setLineDash([8 * px, 5 * px]);
      seg(ctx, a, b);
      ctx.setLineDash([]);
      ctx.fillStyle = "#c026d3"; disc(ctx, b, 4 * px);
      const th = S.maneuver.goal[2]; // heading tick along e_x at the goal
      if (th !== null) seg(ctx, b, [b[0] + 0.08 * Math.cos(th), b[1] + 0.08 * Math.sin(th)]);
    }
    if (view) drawRobot(ctx, view, px, cfg);
    if (S.truth && S.truth.view) drawTruth(ctx, S.truth.view, px, cfg);
    if (S.setpoint && S.setpoint.centroid && S.setpoint.centroid[0] !== null) {
      ctx.fillStyle = "#c026d3"; disc(ctx, S.setpoint.centroid, 3 * px);
    }
    if (view) {
      stats.baseX = view.centroid[0]; stats.baseY = view.centroid[1];
      canvas.dataset.baseX = view.centroid[0].toFixed(4);
      canvas.dataset.baseY = view.centroid[1].toFixed(4);
    }
    // scale bar
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.fillStyle = "#374151"; ctx.font = `${Math.round(12 * (window.devicePixelRatio || 1))}px sans-serif`;
    ctx.fillRect(10, h - 14, k * 0.5, 3);
    ctx.fillText("0.5 m", 10, h - 18);
  }

  function drawRobot(ctx, v, px, cfg) {
    const L = cfg.links;
    if (v.rod) {
      ctx.fillStyle = EST.rod; poly(ctx, v.rod); ctx.fill();
      ctx.strokeStyle = "#78350f"; ctx.lineWidth = px; ctx.stroke();
    }
    ctx.fillStyle = EST.fill; poly(ctx, v.base); ctx.fill();
    ctx.strokeStyle = EST.link; ctx.lineWidth = 1.5 * px; ctx.stroke();
    const J = v.joints;
    ctx.strokeStyle = EST.link; ctx.lineWidth = 2 * L.link_radius;
    for (const [a, b] of [[0, 1], [1, 2], [3, 4], [4, 5]]) seg(ctx, J[a], J[b]);
    ctx.strokeStyle = EST.gripper; ctx.lineWidth = 2.4 * L.link_radius;
    for (const g of v.grippers) seg(ctx, g[0], g[1]);
    ctx.fillStyle = EST.joint;
    for (const i of [0, 1, 3, 4]) disc(ctx, J[i], L.joint_radius);
    ctx.strokeStyle = "#f9fafb"; ctx.lineWidth = 1.5 * px; // centroid cross
    const c = v.centroid, r = 6 * px;
    seg(ctx, [c[0] - r, c[1]], [c[0] + r, c[1]]); seg(ctx, [c[0], c[1] - r], [c[0], c[1] + r]);
  }

  function drawTruth(ctx, v, px) {
    ctx.strokeStyle = TRUTH; ctx.lineWidth = 1.5 * px; ctx.setLineDash([5 * px, 3 * px]);
    poly(ctx, v.base); ctx.stroke();
    if (v.rod) { poly(ctx, v.rod); ctx.stroke(); }
    const J = v.joints;
    for (const [a, b] of [[0, 1], [1, 2], [3, 4], [4, 5]]) seg(ctx, J[a], J[b]);
    ctx.setLineDash([]);
  }

  function drawPlot(pl) {
    const canvas = $(pl.id);
    const { w, h, dpr } = fit(canvas);
    const ctx = canvas.getContext("2d");
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, w, h);
    const ref = series[pl.lines[0].key];
    const tmax = ref.t.length ? ref.t[ref.t.length - 1] : (S.state ? S.state.t : 0);
    // the last window_s of run time; until that much has run, the run so far
    const t0 = ref.t.length ? ref.t[0] : tmax;
    const win = Math.max(5, Math.min(S.cfg.window_s, tmax - t0));
    const tmin = tmax - win;
    for (const ln of pl.lines) series[ln.key].trim(tmax - S.cfg.window_s - 1);
    const left = 44 * dpr, right = 6 * dpr, top = 6 * dpr, bottom = 16 * dpr;
    const pw = w - left - right, ph = h - top - bottom;
    const X = (t) => left + ((t - tmin) / win) * pw;
    // phase bands
    const ph_ = S.phases;
    for (let i = 0; i < ph_.length; i++) {
      const a = Math.max(ph_[i].t, tmin), b = i + 1 < ph_.length ? ph_[i + 1].t : tmax;
      if (b <= tmin || a >= tmax) continue;
      ctx.fillStyle = (PHASE_COLORS[ph_[i].phase] || "#e5e7eb") + "33";
      ctx.fillRect(X(a), top, X(b) - X(a), ph);
    }
    // range of the visible values
    let lo = Infinity, hi = -Infinity, n = 0;
    for (const ln of pl.lines) {
      const s = series[ln.key];
      for (let i = 0; i < s.t.length; i++) {
        if (s.t[i] < tmin) continue;
        const y = s.v[i] * ln.scale;
        if (Number.isFinite(y)) { lo = Math.min(lo, y); hi = Math.max(hi, y); n++; }
      }
    }
    const lim = pl.limit ? pl.limit() : null;
    if (lim) { lo = Math.min(lo, lim); hi = Math.max(hi, lim); }
    if (pl.zero) lo = Math.min(lo, 0);
    if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
    if (hi - lo < 1e-9) { hi = lo + 1; }
    const pad = 0.05 * (hi - lo); lo -= pad; hi += pad;
    const Y = (v) => top + (1 - (v - lo) / (hi - lo)) * ph;
    // axes and labels
    ctx.strokeStyle = "#9ca3af"; ctx.lineWidth = dpr;
    ctx.strokeRect(left, top, pw, ph);
    ctx.fillStyle = "#6b7280"; ctx.font = `${Math.round(10 * dpr)}px sans-serif`;
    ctx.textAlign = "right";
    ctx.fillText(fmt(hi), left - 3 * dpr, top + 9 * dpr);
    ctx.fillText(fmt(lo), left - 3 * dpr, top + ph);
    ctx.textAlign = "left";
    ctx.fillText(`t ${tmin.toFixed(0)}…${tmax.toFixed(1)} s`, left, h - 3 * dpr);
    if (lim) {
      ctx.strokeStyle = "#ef4444"; ctx.setLineDash([4 * dpr, 3 * dpr]);
      ctx.beginPath(); ctx.moveTo(left, Y(lim)); ctx.lineTo(left + pw, Y(lim)); ctx.stroke();
      ctx.setLineDash([]);
    }
    // lines (at most ~2 points per pixel column)
    let lx = left + pw - 4 * dpr;
    ctx.textAlign = "right";
    let width = 1.5 * pl.lines.length; // the first line widest: Δp1 stays visible under an equal Δp2
    for (const ln of pl.lines) {
      ctx.lineWidth = width * dpr; width -= 1.5;
      const s = series[ln.key];
      const stride = Math.max(1, Math.floor(s.t.length / (2 * pw)));
      ctx.strokeStyle = ln.color;
      ctx.beginPath();
      let pen = false;
      for (let i = 0; i < s.t.length; i += stride) {
        if (s.t[i] < tmin) continue;
        const y = s.v[i] * ln.scale;
        if (!Number.isFinite(y)) { pen = false; continue; }
        if (pen) ctx.lineTo(X(s.t[i]), Y(y)); else { ctx.moveTo(X(s.t[i]), Y(y)); pen = true; }
      }
      ctx.stroke();
      ctx.fillStyle = ln.color;
      ctx.fillText(ln.label, lx, top + 10 * dpr);
      lx -= 40 * dpr;
    }
    canvas.dataset.points = String(n);
    if (pl.id === "plot-dp") stats.dpPoints = n;
  }
  function fmt(v) { return Math.abs(v) >= 100 ? v.toFixed(0) : Math.abs(v) >= 1 ? v.toFixed(1) : v.toFixed(3); }

  // -- DOM panels (5 Hz) ---------------------------------------------------------------------
  function updatePanels() {
    const c = $("connection");
    c.textContent = S.connection.text; c.className = "pill " + (S.connection.ok ? "ok" : "bad");
    const rs = $("run-state");
    const state = S.status ? S.status.state : (S.alive.replay ? "replay" : "no node");
    rs.textContent = state; document.body.dataset.runState = state;
    $("clock").textContent = S.state ? `t ${S.state.t.toFixed(2)} s` : "t —";
    const last = S.phases[S.phases.length - 1];
    const now = last ? `${last.phase} · ${last.step}` : "—";
    if ($("phase-now").textContent !== now) $("phase-now").textContent = now;
    stats.phase = last ? last.phase : null; stats.step = last ? last.step : null;
    updatePhaseList(); drawTimeline(); updateNodes(); updateHealth();
    const ss = S.serverStats;
    $("footer").textContent = `messages ${stats.messages} · frame ${stats.meanFrameMs.toFixed(2)} ms ` +
      `(p95 ${stats.p95FrameMs.toFixed(2)} ms)` + (ss ? ` · server received ${ss.received}, malformed ` +
      `${ss.malformed}${ss.last_malformed ? " (" + ss.last_malformed + ")" : ""}` +
      (ss.refused ? ` · refused ${ss.refused} foreign request(s): ${ss.last_refused}` : "") : "");
    $("insecure").hidden = !((S.cfg && S.cfg.insecure_listen) || (ss && ss.insecure_listen));
  }

  let phaseListN = -1;
  function updatePhaseList() {
    if (phaseListN === S.phases.length) return;
    phaseListN = S.phases.length;
    const ol = $("phase-list");
    ol.replaceChildren(...S.phases.slice(-30).reverse().map((p) => {
      const li = document.createElement("li");
      li.textContent = `${p.t.toFixed(2)}  ${p.phase} · ${p.step}${p.reason ? " (" + p.reason + ")" : ""}`;
      li.style.borderLeft = `6px solid ${PHASE_COLORS[p.phase] || "#e5e7eb"}`;
      return li;
    }));
  }

  function drawTimeline() {
    const canvas = $("timeline");
    const { w, h } = fit(canvas);
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, w, h);
    const ph = S.phases;
    if (!ph.length) return;
    const t0 = ph[0].t, t1 = Math.max(S.state ? S.state.t : t0, ph[ph.length - 1].t) + 1e-6;
    for (let i = 0; i < ph.length; i++) {
      const a = ph[i].t, b = i + 1 < ph.length ? ph[i + 1].t : t1;
      ctx.fillStyle = PHASE_COLORS[ph[i].phase] || "#e5e7eb";
      ctx.fillRect(((a - t0) / (t1 - t0)) * w, 0, Math.max(1, ((b - a) / (t1 - t0)) * w), h);
    }
  }

  function updateNodes() {
    const names = Object.keys(S.alive).sort();
    const ul = $("nodes");
    const text = names.map((n) => n + (S.alive[n] ? "" : " (gone)")).join("|");
    if (ul.dataset.text === text) return;
    ul.dataset.text = text;
    ul.replaceChildren(...(names.length ? names : ["none seen"]).map((n) => {
      const li = document.createElement("li");
      li.textContent = names.length ? n : n;
      if (names.length && !S.alive[n]) li.className = "dead";
      return li;
    }));
  }

  const BAD_WHEN_TRUE = new Set(["bus_off", "estop_hardware", "insecure_listen"]);
  function updateHealth() {
    const hl = S.health;
    const box = $("health");
    if (!hl) return;
    const rows = [["node", hl.node, ""], ["status", hl.status, hl.status === "ok" ? "ok" : "bad"],
      ["loop period p99", ms(hl.loop.period_s), ""], ["loop max", ms(hl.loop.max_s), ""],
      ["overruns", String(hl.loop.overruns), hl.loop.overruns ? "bad" : "ok"],
      ["telemetry dropped", String(hl.telemetry_dropped), hl.telemetry_dropped ? "bad" : ""]];
    for (const [k, v] of Object.entries(hl.checks || {})) {
      let text, cls = "";
      if (v === null || v === undefined) { text = "—"; if (/faults|lost/.test(k)) cls = "ok"; }
      else if (typeof v === "boolean") { text = v ? "yes" : "no"; cls = BAD_WHEN_TRUE.has(k) === v ? "bad" : ""; }
      else if (typeof v === "number") {
        text = k.endsWith("_s") ? ms(v) : k === "bus_load" ? (100 * v).toFixed(1) + " %" : v.toFixed(2);
      } else { text = String(v); if (/faults|lost/.test(k)) cls = "bad"; }
      if (k === "safety") cls = v === "ok" || v === "armed" ? "ok" : "bad";
      rows.push([k, text, cls]);
    }
    const table = document.createElement("table");
    for (const [k, v, cls] of rows) {
      const tr = table.insertRow();
      tr.insertCell().textContent = k;
      const td = tr.insertCell(); td.textContent = v; if (cls) td.className = cls;
    }
    box.replaceChildren(table);
  }
  function ms(s) { return s === null || s === undefined ? "—" : (s * 1e3).toFixed(2) + " ms"; }

  // -- operator ------------------------------------------------------------------------------
  // Every POST carries this page's CSRF token and a JSON body: the server takes commands only
  // from its own page (testbed/ui/same_origin.py).
  const CSRF = (document.querySelector('meta[name="testbed-csrf"]') || {}).content || "";
  function post(path, payload) {
    return fetch(path, {
      method: "POST", body: JSON.stringify(payload || {}),
      headers: { "Content-Type": "application/json", "X-Testbed-CSRF": CSRF },
    });
  }

  async function command(name, payload) {
    const reply = $("reply");
    reply.textContent = `${name}: sending…`; reply.className = "panel";
    let doc;
    try {
      doc = await (await post(`/api/cmd/${name}`, payload)).json();
    } catch (err) {
      doc = { command: name, accepted: false, reason: `the dashboard did not answer: ${err}` };
    }
    if (doc.error) doc = { command: name, accepted: false, reason: doc.error };
    const span = document.createElement("span");
    span.className = doc.accepted ? "accepted" : "refused";
    span.textContent = doc.accepted ? "accepted" : "refused";
    reply.replaceChildren(document.createTextNode(`${doc.command}: `), span,
      document.createTextNode(` — ${doc.reason}`));
    reply.dataset.command = doc.command; reply.dataset.accepted = String(doc.accepted);
    return doc;
  }
  window.dashboardCommand = command;

  function showSession(sess) {
    S.session = sess;
    const can = !!sess.can_command;
    $("controls").hidden = !can;
    $("btn-estop").disabled = !can;
    $("login").hidden = !sess.lab || !!sess.user;
    $("whoami").hidden = !sess.user;
    $("logout").hidden = !sess.user;
    $("whoami").textContent = sess.user ? `${sess.user} (${sess.role})` : "";
    document.body.dataset.role = sess.role || "none";
  }

  async function refreshSession() {
    try { showSession(await (await fetch("/api/session")).json()); } catch (err) { /* retried on use */ }
  }

  function wire() {
    $("btn-start").onclick = () => command("start", { reason: "dashboard" });
    $("btn-abort").onclick = () => command("abort", { reason: "dashboard" });
    $("btn-estop").onclick = () => command("estop", { reason: "dashboard e-stop" });
    $("target-form").onsubmit = (e) => {
      e.preventDefault();
      command("target", { x: Number($("target-x").value), y: Number($("target-y").value),
        theta: Number($("target-theta").value) * Math.PI / 180 });
    };
    $("login").onsubmit = async (e) => {
      e.preventDefault();
      $("login-error").textContent = "logging in…";
      const r = await post("/api/login", { user: $("login-user").value, password: $("login-password").value });
      const doc = await r.json();
      $("login-error").textContent = r.ok ? "" : doc.error;
      $("login-password").value = "";
      if (r.ok) showSession(doc);
    };
    $("logout").onclick = async () => {
      showSession(await (await post("/api/logout")).json());
    };
    window.addEventListener("resize", schedule);
  }

  wire();
  refreshSession();
  connect();
  setInterval(schedule, 500); // panels keep their clock and liveliness fresh when nothing arrives
})();
