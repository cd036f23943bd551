// The daisyd dashboard: one WebSocket for telemetry and events, REST for commands. No build step.
"use strict";

const $ = (id) => document.getElementById(id);
const state = {
  token: "",
  area: { x_min: -10, x_max: 10, y_min: -10, y_max: 10 },
  trail: [],          // [x, y] of the body, newest last
  last: null,         // the latest telemetry frame
  frames: 0,
  curve: [],          // [samples, return] of the training run shown
  modelsVersion: null,
  motorsKey: "",      // what the motors table shows (redrawn only when it changes)
  obstacles: [],      // keep-out zones, as GET /api/obstacles lists them
  clearance: 0,       // the least distance (m) from the body centre to a zone a plan allows
};

// -- token --------------------------------------------------------------------------------------
// The token lives in this tab's sessionStorage (it survives a reload, not the tab, and is never written to
// disk as localStorage is); the WebSocket gets a one-use ticket for it, so the token never travels in a URL.
function loadToken() {
  localStorage.removeItem("daisyd-token");  // where earlier versions of this page kept it
  const m = location.hash.match(/token=([^&]+)/);
  if (m) {
    sessionStorage.setItem("daisyd-token", decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname);
  }
  state.token = sessionStorage.getItem("daisyd-token") || "";
  $("token").value = state.token;
  $("token").addEventListener("change", () => {
    state.token = $("token").value.trim();
    sessionStorage.setItem("daisyd-token", state.token);
    loadAll();
    connect();
  });
}

function authHeaders() {
  return state.token ? { "Authorization": "Bearer " + state.token } : {};
}

// A read: with the token, for daemons whose reads need it ([daemon] read_requires_token).
async function get(path) {
  const res = await fetch(path, { headers: authHeaders() });
  if (!res.ok) throw new Error(`GET ${path}: ${res.status}`);
  return res.json();
}

function say(text, ok = false) {
  const el = $("message");
  el.textContent = text;
  el.className = ok ? "ok" : "";
}

async function api(method, path, body) {
  const headers = authHeaders();
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  try { data = await res.json(); } catch (e) { data = null; }
  if (!res.ok) {
    let detail = data && data.detail !== undefined ? data.detail : res.statusText;
    if (Array.isArray(detail)) detail = detail.map((d) => (d.loc || []).join(".") + ": " + d.msg).join("; ");
    say(`${method} ${path}: ${res.status} ${detail}`);
    throw new Error(detail);
  }
  return data;
}

// -- map ----------------------------------------------------------------------------------------
function mapTransform() {
  const c = $("map");
  const a = state.area;
  const s = Math.min(c.width / (a.x_max - a.x_min), c.height / (a.y_max - a.y_min));
  // World x to the right, world y up.
  return {
    s,
    toPx: (x, y) => [(x - a.x_min) * s, c.height - (y - a.y_min) * s],
    toWorld: (px, py) => [a.x_min + px / s, a.y_min + (c.height - py) / s],
  };
}

function drawMap() {
  const c = $("map");
  const g = c.getContext("2d");
  const t = mapTransform();
  const a = state.area;
  g.clearRect(0, 0, c.width, c.height);
  g.strokeStyle = "#e3e6ea";
  g.lineWidth = 1;
  for (let x = Math.ceil(a.x_min); x <= a.x_max; x++) {
    const [px] = t.toPx(x, 0);
    g.beginPath(); g.moveTo(px, 0); g.lineTo(px, c.height); g.stroke();
  }
  for (let y = Math.ceil(a.y_min); y <= a.y_max; y++) {
    const [, py] = t.toPx(0, y);
    g.beginPath(); g.moveTo(0, py); g.lineTo(c.width, py); g.stroke();
  }
  g.strokeStyle = "#b8bec6";
  const [ox, oy] = t.toPx(0, 0);
  g.beginPath(); g.moveTo(ox, 0); g.lineTo(ox, c.height); g.moveTo(0, oy); g.lineTo(c.width, oy); g.stroke();

  // Trail of the body.
  if (state.trail.length > 1) {
    g.strokeStyle = "#4c6ef5";
    g.lineWidth = 2;
    g.beginPath();
    state.trail.forEach(([x, y], i) => { const [px, py] = t.toPx(x, y); i ? g.lineTo(px, py) : g.moveTo(px, py); });
    g.stroke();
  }
  // Keep-out zones: the solid, and (dashed) how near the body centre may come.
  state.obstacles.forEach((o) => {
    g.fillStyle = "#c9482b"; g.strokeStyle = "#c9482b"; g.lineWidth = 1.5;
    if (o.kind === "circle") {
      const [px, py] = t.toPx(o.x, o.y);
      g.beginPath(); g.arc(px, py, o.radius * t.s, 0, 2 * Math.PI); g.fill();
      g.setLineDash([4, 4]); g.beginPath(); g.arc(px, py, (o.radius + state.clearance) * t.s, 0, 2 * Math.PI);
      g.stroke(); g.setLineDash([]);
    } else {
      g.beginPath();
      o.vertices.forEach(([x, y], i) => { const [px, py] = t.toPx(x, y); i ? g.lineTo(px, py) : g.moveTo(px, py); });
      g.closePath(); g.fill();
    }
  });
  const plan = state.last && state.last.plan;
  if (plan) {
    // Waypoints, the current one filled.
    plan.waypoints.forEach(([x, y], i) => {
      const [px, py] = t.toPx(x, y);
      g.beginPath(); g.arc(px, py, 7, 0, 2 * Math.PI);
      g.fillStyle = i === plan.index && plan.state !== "arrived" ? "#f59f00" : "#ffffff";
      g.strokeStyle = "#e67700"; g.lineWidth = 2; g.fill(); g.stroke();
      g.fillStyle = "#222"; g.font = "11px sans-serif"; g.fillText(String(i + 1), px + 9, py - 9);
    });
    // The planned sequence: predicted poses after each primitive.
    if (plan.predicted && plan.predicted.length > 1 && plan.state === "running") {
      g.setLineDash([5, 4]); g.strokeStyle = "#2b8a3e"; g.lineWidth = 2; g.beginPath();
      plan.predicted.forEach(([x, y], i) => { const [px, py] = t.toPx(x, y); i ? g.lineTo(px, py) : g.moveTo(px, py); });
      g.stroke(); g.setLineDash([]);
      plan.predicted.slice(1).forEach(([x, y, yaw], i) => {
        drawArrow(g, t, x, y, yaw, 0.15, "#2b8a3e");
        const [px, py] = t.toPx(x, y);
        g.fillStyle = "#2b8a3e"; g.font = "10px sans-serif"; g.fillText(plan.sequence[i] || "", px + 6, py + 12);
      });
    }
  }
  const f = state.last;
  if (f && f.pose) drawRobot(g, t, f.pose.x, f.pose.y, f.pose.yaw, f.pose_valid);
}

function drawArrow(g, t, x, y, yaw, len, color) {
  const [px, py] = t.toPx(x, y);
  const [qx, qy] = t.toPx(x + len * Math.cos(yaw), y + len * Math.sin(yaw));
  g.strokeStyle = color; g.lineWidth = 2; g.beginPath(); g.moveTo(px, py); g.lineTo(qx, qy); g.stroke();
}

function drawRobot(g, t, x, y, yaw, valid) {
  const r = 0.3;  // body radius drawn (m), about the legs' reach
  const pts = [[r, 0], [-0.6 * r, 0.55 * r], [-0.6 * r, -0.55 * r]].map(([bx, by]) =>
    t.toPx(x + bx * Math.cos(yaw) - by * Math.sin(yaw), y + bx * Math.sin(yaw) + by * Math.cos(yaw)));
  g.beginPath(); g.moveTo(...pts[0]); g.lineTo(...pts[1]); g.lineTo(...pts[2]); g.closePath();
  g.fillStyle = valid ? "#364fc7" : "#adb5bd"; g.fill();
}

// -- panels -------------------------------------------------------------------------------------
function fmt(v, d = 2) { return v === null || v === undefined ? "-" : Number(v).toFixed(d); }

function showFrame(f) {
  state.last = f;
  state.frames++;
  $("frames").textContent = state.frames;
  if (f.pose) {
    $("pose-x").textContent = fmt(f.pose.x);
    $("pose-y").textContent = fmt(f.pose.y);
    $("pose-yaw").textContent = fmt(f.pose.yaw);
    const tr = state.trail;
    const last = tr[tr.length - 1];
    if (f.pose_valid && (!last || Math.hypot(last[0] - f.pose.x, last[1] - f.pose.y) > 0.01)) {
      tr.push([f.pose.x, f.pose.y]);
      if (tr.length > 3000) tr.shift();
    }
  }
  const vb = $("pose-valid");
  vb.className = "badge " + (f.pose_valid ? "on" : "bad");
  vb.textContent = f.pose_valid ? "tracked" : "tracking lost";
  const rs = $("robot-state");
  rs.className = "badge " + (f.estop ? "bad" : f.enabled ? "on" : "off");
  rs.textContent = f.estop ? "E-STOP" : f.enabled ? "enabled" : "disabled";
  $("primitive").textContent = f.primitive || "-";
  $("phase").textContent = fmt(f.phase);
  const l = f.loop || {};
  $("loop-healthy").textContent = l.healthy ? "healthy" : "UNHEALTHY: " + l.reason;
  $("loop-rate").textContent = `${fmt(l.rate_hz, 0)} Hz, mean period ${fmt(l.mean_period_ms, 3)} ms`;
  $("loop-err").textContent = `${fmt(l.p50_error_ms, 3)} / ${fmt(l.p99_error_ms, 3)} / ${fmt(l.max_error_ms, 3)} ms`;
  $("loop-overruns").textContent = fmt(l.overruns, 0);
  $("loop-sched").textContent = l.scheduling || "-";
  if (f.replay) {  // daisyd replay FILE.mcap --serve: a recording, not a robot
    $("conn").className = "badge off";
    $("conn").textContent = `replay of ${f.replay.file}: ${fmt(f.replay.position_s, 1)} / ${fmt(f.replay.duration_s, 1)} s`;
  }
  const cl = f.clients || {};
  $("loop-clients").textContent = `${cl.clients} (${cl.dropped_clients})`;
  const plan = f.plan;
  const gs = $("goal-status");
  gs.textContent = plan
    ? `${plan.state.replace("_", " ")} ${plan.index < plan.waypoints.length ? "to waypoint " + (plan.index + 1) : ""} ` +
      `(${fmt(plan.distance_m)} m, ${plan.cycles} cycles)` : "none";
  // Why a goal stopped short (cap, stuck, diverging: the coarse models do not match the robot).
  gs.className = plan && plan.state === "diverging" ? "bad" : "";
  $("goal-reason").textContent = plan && plan.reason ? plan.reason : "";
  $("plan-seq").textContent = plan && plan.sequence.length ? plan.sequence.join(" → ") : "-";
  showDrift(plan && plan.adapted);
  showJob(f.job);
  if (f.library_version !== state.modelsVersion) loadModels();
}

// How far the goal run's adapted coarse models have moved from the fitted ones (daisyd.planner.adapt).
function showDrift(adapted) {
  const models = (adapted && adapted.models) || {};
  for (const [name, m] of Object.entries(models)) {
    const cell = $(`drift-${name}`);
    if (cell) cell.textContent = `${fmt(m.drift[0], 3)} ${fmt(m.drift[1], 3)} ${fmt(m.drift[2], 3)} (${m.cycles})`;
  }
  $("adapted-info").textContent = adapted ? `${adapted.updates} cycles adapted` : "";
}

function showJob(job) {
  if (!job) return;
  const p = job.progress || {};
  if (job.kind === "train") {
    const its = p.iterations || 1;
    $("train-progress").max = its;
    $("train-progress").value = Math.min(p.iteration || 0, its);
    $("train-info").textContent = `run ${job.run_id} (${p.primitive || ""}): ${p.state}, iteration ` +
      `${p.iteration || 0}/${its}, ${p.samples || 0} samples, return ${fmt(p.last_return, 3)}` +
      (job.error ? ` — ${job.error}` : "");
    if (Array.isArray(p.curve)) { state.curve = p.curve; drawCurve(); }
    // A run that nothing teleports waits for the operator where the reset gait cannot bring the robot back.
    const waiting = job.active !== false && typeof p.waiting_for === "string" && p.waiting_for.startsWith("operator");
    $("train-wait").hidden = !waiting;
    $("train-wait-text").textContent = waiting ? `Waiting for you: ${p.waiting_for.slice("operator: ".length)}` : "";
    // A run rests its motors (the robot standing) while one is too hot, and goes on by itself.
    const cooling = job.active !== false && typeof p.waiting_for === "string" && p.waiting_for.startsWith("cooling");
    $("train-cooling").hidden = !cooling;
    $("train-cooling").textContent = cooling ? `Resting the motors: ${p.waiting_for.slice("cooling: ".length)}` : "";
    showMotors(p.motors, p.cooling);
  } else if (job.kind === "fit") {
    $("fit-info").textContent = `run ${job.run_id}: ${p.state}, ${p.played}/${p.of} cycles` +
      (p.library_version ? `, saved as version ${p.library_version}` : "");
  }
}

// Per motor: the latest and peak temperature the motor reported, the run's work on it, and a bar of the
// peak against the pause limit (red once past it).
function showMotors(m, cooling) {
  if (!m || !Array.isArray(m.joints)) return;
  const key = JSON.stringify([m.temperature_c, m.peak_c, m.work_j, cooling]);
  if (key === state.motorsKey) return;
  state.motorsKey = key;
  const rests = cooling && cooling.pauses ? `, ${cooling.pauses} rest(s), ${fmt(cooling.seconds, 0)} s` : "";
  $("motors-note").textContent = `pause above ${m.pause_above_c} °C, resume below ${m.resume_below_c} °C${rests}`;
  const body = $("motors").querySelector("tbody");
  body.innerHTML = "";
  m.joints.forEach((name, i) => {
    const peak = m.peak_c[i];
    const width = peak === null ? 0 : Math.max(0, Math.min(100, 100 * peak / m.pause_above_c));
    const tr = document.createElement("tr");
    tr.innerHTML = `<td>${name}</td><td>${fmt(m.temperature_c[i], 0)}</td><td>${fmt(peak, 0)}</td>` +
      `<td>${fmt(m.work_j[i], 0)}</td><td><span class="bar${peak !== null && peak > m.pause_above_c ? " hot" : ""}" ` +
      `style="width:${width.toFixed(0)}px"></span></td>`;
    body.appendChild(tr);
  });
}

function drawCurve() {
  const c = $("curve");
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  g.strokeStyle = "#ccd"; g.strokeRect(0.5, 0.5, c.width - 1, c.height - 1);
  const pts = state.curve;
  if (pts.length < 1) return;
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs, x0 + 1);
  let y0 = Math.min(...ys), y1 = Math.max(...ys);
  if (y1 - y0 < 1e-9) { y0 -= 1; y1 += 1; }
  const px = (x) => 30 + (x - x0) / (x1 - x0) * (c.width - 40);
  const py = (y) => c.height - 15 - (y - y0) / (y1 - y0) * (c.height - 30);
  g.strokeStyle = "#d9480f"; g.lineWidth = 2; g.beginPath();
  pts.forEach(([x, y], i) => (i ? g.lineTo(px(x), py(y)) : g.moveTo(px(x), py(y))));
  g.stroke();
  pts.forEach(([x, y]) => { g.fillStyle = "#d9480f"; g.fillRect(px(x) - 2, py(y) - 2, 4, 4); });
  g.fillStyle = "#555"; g.font = "10px sans-serif";
  g.fillText(fmt(y1, 2), 2, 12); g.fillText(fmt(y0, 2), 2, c.height - 15);
  g.fillText(`${x1} samples`, c.width - 80, c.height - 3);
}

async function loadModels() {
  try {
    const data = await get("/api/models");
    state.modelsVersion = data.library_version;
    $("models-version").textContent = data.library_version ? `library v${data.library_version}` : "";
    const body = $("models").querySelector("tbody");
    body.innerHTML = "";
    const models = data.models || {};
    const leftOut = data.left_out || [];
    for (const [name, m] of Object.entries(models)) {
      const tr = document.createElement("tr");
      if (leftOut.includes(name)) tr.className = "left-out";
      tr.innerHTML = `<td>${name}${leftOut.includes(name) ? " (not planned)" : ""}</td><td>${fmt(m.mean[0], 3)}</td><td>${fmt(m.mean[1], 3)}</td>` +
        `<td>${fmt(m.mean[2], 3)}</td><td>${m.cycles}</td><td id="drift-${name}">-</td>`;
      body.appendChild(tr);
    }
    if (!data.models) body.innerHTML = "<tr><td colspan=6>no coarse models yet: fit them</td></tr>";
    $("models-stale").textContent = data.stale || "";
    $("models-left-out").textContent = leftOut.length ? `goals do not plan with ${leftOut.join(", ")}: ` +
      "on the damaged robot it drives a healthy joint past the overspeed trip" : "";
    const lib = await get("/api/library");
    const cur = lib.versions.find((v) => v.version === lib.current);
    const sel = $("play-primitive");
    sel.innerHTML = "";
    (cur ? cur.primitives : []).forEach((n) => { const o = document.createElement("option"); o.textContent = n; sel.appendChild(o); });
  } catch (e) { /* the next frame tries again */ }
}

// A run's MCAP recording (open it in Foxglove): fetched with the token, since reads may need it, then saved.
async function downloadRecording(id) {
  const res = await fetch(`/api/runs/${id}/recording`, { headers: authHeaders() });
  if (!res.ok) {
    let detail = res.statusText;
    try { detail = (await res.json()).detail; } catch (e) { /* no body */ }
    say(`recording of run ${id}: ${res.status} ${detail}`);
    return;
  }
  const url = URL.createObjectURL(await res.blob());
  const a = document.createElement("a");
  a.href = url;
  a.download = `daisyd-run-${String(id).padStart(5, "0")}.mcap`;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

async function loadRuns() {
  try {
    const runs = await get("/api/runs?limit=8");
    const body = $("runs").querySelector("tbody");
    body.innerHTML = "";
    for (const r of runs) {
      const tr = document.createElement("tr");
      tr.innerHTML = `<td>${r.id}</td><td>${r.kind}</td><td class="run-status">${r.status}</td><td></td>`;
      if (r.status !== "running") {
        const rec = document.createElement("a");
        rec.textContent = "MCAP";
        rec.className = "recording";
        rec.href = `/api/runs/${r.id}/recording`;
        rec.title = "this run's recording, for Foxglove (daisyd replay summarises it)";
        rec.addEventListener("click", (ev) => { ev.preventDefault(); downloadRecording(r.id); });
        tr.lastChild.appendChild(rec);
      }
      if ((r.status === "interrupted" || r.status === "stopped") && (r.kind === "train" || r.kind === "fit")) {
        const b = document.createElement("button");
        b.textContent = "Resume";
        b.className = "resume";
        b.dataset.run = r.id;
        b.addEventListener("click", async () => {
          try { const n = await api("POST", `/api/runs/${r.id}/resume`); say(`run ${r.id} resumed as run ${n.run_id}`, true); }
          catch (e) { /* said already */ }
          loadRuns();
        });
        tr.lastChild.appendChild(b);
      }
      body.appendChild(tr);
    }
  } catch (e) { /* the next event tries again */ }
}

function addEvent(ev) {
  const li = document.createElement("li");
  li.className = ev.level;
  li.textContent = `${new Date(ev.t * 1000).toLocaleTimeString()} ${ev.message}`;
  const ul = $("events");
  ul.insertBefore(li, ul.firstChild);
  while (ul.children.length > 100) ul.removeChild(ul.lastChild);
  if (ev.kind && ev.kind.startsWith("run_")) loadRuns();
}

// -- WebSocket ----------------------------------------------------------------------------------
let ws = null;
let reconnect = null;
function disconnected() {
  $("conn").className = "badge bad"; $("conn").textContent = "disconnected";
  clearTimeout(reconnect);
  reconnect = setTimeout(connect, 1000);
}

async function connect() {
  if (ws) { ws.onclose = null; ws.close(); ws = null; }
  clearTimeout(reconnect);
  // A one-use ticket for this connection (browsers cannot send the Authorization header on a WebSocket).
  let ticket;
  try {
    const res = await fetch("/api/ws/ticket", { method: "POST", headers: authHeaders() });
    if (res.status === 401) say("the daemon needs its token: paste it into the token box (DATA_DIR/token)");
    if (!res.ok) { disconnected(); return; }
    ticket = (await res.json()).ticket;
  } catch (e) { disconnected(); return; }
  const proto = location.protocol === "https:" ? "wss" : "ws";
  ws = new WebSocket(`${proto}://${location.host}/ws?ticket=${encodeURIComponent(ticket)}`);
  ws.onopen = () => { $("conn").className = "badge on"; $("conn").textContent = "connected"; };
  ws.onclose = disconnected;
  ws.onmessage = (m) => {
    const msg = JSON.parse(m.data);
    if (msg.type === "telemetry") showFrame(msg);
    else if (msg.type === "event") {
      addEvent(msg);
      if (String(msg.kind || "").startsWith("obstacle")) loadObstacles();  // added or removed by any client
    }
  };
}

// -- commands -----------------------------------------------------------------------------------
function bind(id, fn) {
  $(id).addEventListener("click", async () => {
    try { const r = await fn(); if (r !== undefined) say(r, true); } catch (e) { /* said already */ }
  });
}

// What the page reads once (again when the token changes): the area, recent events, models, runs.
function loadAll() {
  get("/api/status").then((s) => {
    state.area = s.area;
    if (!s.camera) $("camera").alt = "camera view off";
  }).catch(() => {});
  get("/api/events?limit=30").then((evs) => { $("events").innerHTML = ""; evs.reverse().forEach(addEvent); })
    .catch(() => {});
  loadModels();
  loadRuns();
  loadObstacles();
}

async function loadObstacles() {
  try {
    const r = await get("/api/obstacles");
    state.obstacles = r.obstacles; state.clearance = r.clearance_m;
    $("obstacle-count").textContent = String(r.obstacles.length);
  } catch (e) { /* said already */ }
}

function setup() {
  loadToken();
  bind("enable", async () => { await api("POST", "/api/enable"); return "enabled"; });
  bind("disable", async () => { await api("POST", "/api/disable"); return "disabled"; });
  // The e-stop needs no token and must work even when everything else is failing.
  $("estop").addEventListener("click", async () => {
    try { await fetch("/api/estop", { method: "POST" }); say("E-STOP latched"); } catch (e) { say("e-stop request failed!"); }
  });
  bind("estop-reset", async () => { await api("POST", "/api/estop/reset"); return "e-stop reset; enable to move"; });
  bind("goal-cancel", async () => { await api("POST", "/api/goals/cancel"); return "goal cancelled"; });
  bind("obstacles-clear", async () => {
    const r = await api("DELETE", "/api/obstacles"); await loadObstacles(); return `${r.removed} obstacle(s) removed`;
  });
  bind("run-stop", async () => { await api("POST", "/api/train/stop"); return "run stopped"; });
  bind("train-continue", async () => { await api("POST", "/api/train/continue"); return "training continues"; });
  bind("train-start", async () => {
    const r = await api("POST", "/api/train", {
      primitive: $("train-primitive").value, controller: $("train-controller").value,
      iterations: parseInt($("train-iterations").value, 10),
    });
    state.curve = []; drawCurve();
    return `training run ${r.run_id} started`;
  });
  bind("fit-start", async () => {
    const r = await api("POST", "/api/fit", { cycles: parseInt($("fit-cycles").value, 10) });
    return `fit run ${r.run_id} started`;
  });
  bind("adapted-save", async () => {
    const r = await api("POST", "/api/models/adapted");
    return `adapted models saved as library v${r.library_version}`;
  });
  bind("play-start", async () => {
    const r = await api("POST", "/api/play", { primitive: $("play-primitive").value,
                                               cycles: parseInt($("play-cycles").value, 10) });
    return `playing ${r.params.primitive} (run ${r.run_id})`;
  });
  $("map").addEventListener("click", async (e) => {
    const rect = e.target.getBoundingClientRect();
    const c = $("map");
    const px = (e.clientX - rect.left) * c.width / rect.width, py = (e.clientY - rect.top) * c.height / rect.height;
    const [x, y] = mapTransform().toWorld(px, py);
    if ($("map-mode").value === "obstacle") {
      try {
        const o = await api("POST", "/api/obstacles", { kind: "circle", x: Math.round(x * 100) / 100,
                                                        y: Math.round(y * 100) / 100,
                                                        radius: parseFloat($("obstacle-radius").value) });
        say(`obstacle ${o.id} added at (${o.x.toFixed(2)}, ${o.y.toFixed(2)}), radius ${o.radius} m`, true);
        await loadObstacles();
      } catch (err) { /* said already */ }
      return;
    }
    try {
      const r = await api("POST", "/api/goals", { x: Math.round(x * 100) / 100, y: Math.round(y * 100) / 100 });
      say(`goal (${x.toFixed(2)}, ${y.toFixed(2)}) sent: run ${r.run_id}`, true);
    } catch (err) { /* said already */ }
  });
  loadAll();
  connect();
  // The camera view: a fresh JPEG a few times a second, fetched with the token, once the previous one is shown.
  const cam = $("camera");
  const nextFrame = (delay) => setTimeout(async () => {
    try {
      const res = await fetch("/api/camera.jpg", { headers: authHeaders(), cache: "no-store" });
      if (res.status === 404) { cam.alt = "camera view off"; return; }
      if (!res.ok) { nextFrame(800); return; }
      const old = cam.src;
      cam.src = URL.createObjectURL(await res.blob());
      if (old.startsWith("blob:")) URL.revokeObjectURL(old);
    } catch (e) { nextFrame(800); }
  }, delay);
  cam.onload = () => nextFrame(200);
  cam.onerror = () => nextFrame(800);
  nextFrame(0);
  const frame = () => { drawMap(); requestAnimationFrame(frame); };
  requestAnimationFrame(frame);
}

setup();
