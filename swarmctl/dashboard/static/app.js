// swarmctl dashboard: the flight live from MQTT, in the browser, no framework.
//
// The page fetches config.json (the broker's WebSockets URL, the topic prefix, the
// user), connects with the vendored MQTT.js (window.mqtt, MQTT 5) and folds every
// message into one state object: the same picture `swarmctl monitor` builds, from either
// payload schema (1: a swarm message plus vehicles/<id>; 2: arrays in the swarm message).
// Commands go out at QoS 1, so a broker ACL denial comes back as a PUBACK reason code
// ("rejected by the broker"), and the bridge's own answer arrives on <prefix>/ack.
//
// Frame: positions are [north, east, up] metres about the mission origin; the plan view
// is north up (+y on screen) and east right (+x).
"use strict";

// --- state ------------------------------------------------------------------------------

/** Everything the page knows, rebuilt only from MQTT (and the mission's plan, if served). */
const state = {
  config: null,
  connection: "connecting", // connecting | connected | reconnecting | offline | refused | error
  bridge: "unknown", // online | offline | unknown (the retained <prefix>/status)
  swarm: {}, // the last swarm message's swarm fields
  vehicles: new Map(), // id (string) -> vehicle record
  leaderTrail: [],
  events: [],
  acks: new Map(), // command id -> {id, command, state, text, sent}
  interfaces: {}, // status/swarm "interfaces": {name: {key: value}}
  plan: { obstacles: [], geofence: null, route: [], formation: null },
  route: null, // the leader's route: [[n, e], ...] (the page's own accepted move, or the plan's)
  bad: 0, // payloads that could not be read
  messages: 0,
};

const TRAIL_POINTS = 400; // per vehicle: ~80 s at 5 Hz
/** Trail points kept per vehicle: shorter for a big swarm, so a frame stays cheap. */
const trailLimit = () => (state.vehicles.size > 50 ? 50 : TRAIL_POINTS);
const MAX_EVENTS = 300;
let client = null;
let commandCount = 0;
let dirty = true; // the map needs a redraw
let tableDirty = true;

/** A vehicle's record, created on first sight. `id` is the payload's id (7 or "b:7"). */
function vehicle(id) {
  const key = String(id);
  let v = state.vehicles.get(key);
  if (!v) {
    v = { id, key, slot: null, trail: [], heading: null, updated: 0 };
    state.vehicles.set(key, v);
  }
  return v;
}

/** Horizontal speed (m/s) of a NED velocity, or null. */
function groundSpeed(vel) {
  if (!vel || vel[0] == null || vel[1] == null) return null;
  return Math.hypot(vel[0], vel[1]);
}

/** Fold one vehicle's fields in (schema 1's object, or one column entry of schema 2). */
function updateVehicle(id, f) {
  const v = vehicle(id);
  // The page's own bookkeeping is never overwritten by a payload field of the same name.
  const { id: _id, key, trail, updated, heading, speed, ...fields } = f;
  Object.assign(v, fields);
  v.speed = groundSpeed(v.velocity);
  // Heading: the payload's own (degrees from north, clockwise) when it has one; otherwise
  // the course over ground while moving, kept when the vehicle stops.
  if (typeof f.heading === "number") {
    v.heading = f.heading;
  } else if (v.speed != null && v.speed > 0.3) {
    v.heading = (Math.atan2(v.velocity[1], v.velocity[0]) * 180) / Math.PI;
  }
  const p = v.position;
  if (p && p[0] != null && p[1] != null) {
    const last = v.trail[v.trail.length - 1];
    if (!last || Math.hypot(p[0] - last[0], p[1] - last[1]) > 0.05) {
      v.trail.push([p[0], p[1]]);
      while (v.trail.length > trailLimit()) v.trail.shift();
    }
  }
  v.updated = Date.now();
  dirty = tableDirty = true;
}

// Schema 2's per-vehicle arrays: payload key -> the schema 1 field it holds.
const V2_COLUMNS = {
  slots: "slot", autopilots: "autopilot", states: "state", modes: "mode", armed: "armed",
  waiting: "waiting", link_quality: "link_quality", battery: "battery", errors: "error",
  positions: "position", velocities: "velocity", setpoints: "setpoint", geodetic: "geodetic",
  // Since issue 13: the heading and the slot each vehicle is measured to.
  headings: "heading", targets: "target",
};

/** Plan-view extras that a status or swarm message may carry; drawn when present. */
function takePlanFields(data) {
  if (Array.isArray(data.obstacles)) state.plan.obstacles = data.obstacles;
  if (data.geofence !== undefined) state.plan.geofence = data.geofence;
  if (Array.isArray(data.route)) state.route = data.route;
  if (data.interfaces && typeof data.interfaces === "object") state.interfaces = data.interfaces;
}

/** Issue 24's swarm fields, present only in flights with spares or rejoins: which
 * vehicles are spares, and each vehicle's rejoins so far (shown in the state column). */
function takeHealFields(data) {
  const spares = new Set((Array.isArray(data.spares) ? data.spares : []).map(String));
  const rejoins = data.rejoins && typeof data.rejoins === "object" ? data.rejoins : {};
  if (!spares.size && !Object.keys(rejoins).length) return;
  for (const [key, v] of state.vehicles) {
    v.spare = spares.has(key);
    v.rejoins = rejoins[key] || 0;
  }
}

/** The state column: the state, "(spare)" for a spare, and the rejoins so far. */
function stateText(v) {
  let text = v.state || "—";
  if (v.spare && v.state !== "spare") text += " (spare)";
  if (v.rejoins) text += ` · rejoined ${v.rejoins}×`;
  return text;
}

function onStatus(data) {
  state.bridge = data.state || "unknown";
  state.bridgeReason = data.reason || ""; // offline: "ended" or "connection lost" (last will)
  if (data.mission) state.swarm.mission = state.swarm.mission || data.mission;
  takePlanFields(data);
}

function onSwarm(data) {
  const keep = ["mission", "phase", "t", "formation_error", "min_separation", "leader",
    "vehicles", "commanded", "ticks", "wall", "schema"];
  for (const k of keep) if (k in data) state.swarm[k] = data[k];
  takePlanFields(data);
  takeHealFields(data);
  const L = data.leader;
  if (L && L[0] != null) {
    const last = state.leaderTrail[state.leaderTrail.length - 1];
    if (!last || Math.hypot(L[0] - last[0], L[1] - last[1]) > 0.05) {
      state.leaderTrail.push([L[0], L[1]]);
      if (state.leaderTrail.length > TRAIL_POINTS) state.leaderTrail.shift();
    }
  }
  const ids = Array.isArray(data.vehicles) ? data.vehicles : [];
  if ((data.schema || 1) >= 2) {
    // The whole swarm's telemetry, entry i being vehicle ids[i].
    ids.forEach((id, i) => {
      const f = {};
      for (const [key, field] of Object.entries(V2_COLUMNS)) {
        if (Array.isArray(data[key])) f[field] = data[key][i];
      }
      if (f.slot == null) f.slot = i;
      updateVehicle(id, f);
    });
  }
  if (ids.length) {
    // The swarm's list is the whole fleet: forget vehicles no longer in it.
    const wanted = new Set(ids.map(String));
    for (const key of [...state.vehicles.keys()]) if (!wanted.has(key)) state.vehicles.delete(key);
  }
  dirty = tableDirty = true;
}

function onVehicle(data) {
  const { schema, sysid, t, wall, ...fields } = data;
  updateVehicle(sysid, fields);
}

function onEvent(data) {
  state.events.push(data);
  if (state.events.length > MAX_EVENTS) state.events.shift();
  renderEvent(data);
}

function onAck(data) {
  const entry = state.acks.get(data.id);
  if (!entry) return; // another operator's command: their page shows it
  clearTimeout(entry.timer);
  entry.ack = data;
  if (data.accepted) {
    setAck(entry, "accepted", `accepted by the bridge: ${data.reason}`);
    if (entry.command === "move_leader" && entry.waypoints) state.route = entry.waypoints;
    if (entry.command === "move_leader") state.pendingPoint = null;
  } else {
    setAck(entry, "refused", `refused by the bridge: ${data.reason}`);
    if (entry.command === "move_leader") state.pendingPoint = null;
  }
  dirty = true;
}

/** One MQTT message in; an unreadable payload is counted, never fatal. */
function onMessage(topic, payload) {
  const prefix = state.config.prefix;
  state.messages++;
  if (state.silent) { // the "nothing yet" hint: something came after all
    state.silent = false;
    if (state.connection === "connected") setConnection("connected");
  }
  let data;
  try {
    data = JSON.parse(new TextDecoder().decode(payload));
    if (!data || typeof data !== "object") throw new Error("not an object");
    if (topic === `${prefix}/status`) onStatus(data);
    else if (topic === `${prefix}/swarm`) onSwarm(data);
    else if (topic.startsWith(`${prefix}/vehicles/`)) onVehicle(data);
    else if (topic === `${prefix}/events`) onEvent(data);
    else if (topic === `${prefix}/ack`) onAck(data);
  } catch (err) {
    state.bad++;
    console.warn("unreadable message on", topic, err);
  }
  tableDirty = true;
}

// --- MQTT -------------------------------------------------------------------------------

/** MQTT 5 reason codes a page may meet, for people (the broker's numbers otherwise). */
const REASONS = {
  0x80: "unspecified error", 0x83: "implementation specific error",
  0x86: "bad user name or password", 0x87: "not authorized", 0x8a: "server unavailable",
  0x90: "topic name invalid", 0x97: "quota exceeded", 0x99: "payload format invalid",
};

function reasonText(code, fallback) {
  return REASONS[code] || fallback || `reason code 0x${Number(code).toString(16)}`;
}

function setConnection(s, detail) {
  state.connection = s;
  const el = document.getElementById("conn");
  el.dataset.state = s;
  el.textContent = detail ? `${s}: ${detail}` : s;
  for (const b of document.querySelectorAll("#commands .buttons button")) {
    b.disabled = s !== "connected";
  }
}

function connect(username, password) {
  const cfg = state.config;
  if (client) client.end(true);
  setConnection("connecting");
  const options = {
    protocolVersion: 5,
    clean: true,
    clientId: `swarmctl-dashboard-${Math.random().toString(16).slice(2, 10)}`,
    reconnectPeriod: 2000,
    connectTimeout: 10000,
  };
  if (username) options.username = username;
  if (password) options.password = password;
  client = window.mqtt.connect(cfg.ws_url, options);
  client.on("connect", () => {
    setConnection("connected");
    document.getElementById("login").hidden = true;
    const p = cfg.prefix;
    const topics = [`${p}/status`, `${p}/swarm`, `${p}/vehicles/+`, `${p}/events`, `${p}/ack`];
    client.subscribe(topics, { qos: 1 }, (err, granted) => {
      if (err) return setConnection("error", `subscribe: ${err.message}`);
      const denied = (granted || []).filter((g) => g.qos >= 0x80);
      if (denied.length) {
        setConnection("refused", `the broker does not let ${username || "anonymous"} read ${denied.map((g) => g.topic).join(", ")}`);
      }
    });
    // mosquitto 2.0 grants a subscription the ACL forbids and then delivers nothing, and
    // the bridge's status is retained: silence after a few seconds means something.
    const before = state.messages;
    setTimeout(() => {
      if (state.connection === "connected" && state.messages === before) {
        state.silent = true;
        setConnection("connected", `nothing under ${p}/ yet: is the bridge up, the prefix right, and may this user read it?`);
      }
    }, 5000);
  });
  client.on("reconnect", () => setConnection("reconnecting"));
  client.on("offline", () => setConnection("offline"));
  client.on("error", (err) => {
    // A refused CONNECT (bad password, not authorized) would only repeat: stop and ask.
    if (err.code === 0x86 || err.code === 0x87 || err.code === 4 || err.code === 5) {
      setConnection("refused", reasonText(err.code, err.message));
      client.end(true);
      if (cfg.username) showLogin(`the broker refused the connection: ${reasonText(err.code, err.message)}`);
    } else {
      setConnection("error", err.message);
    }
  });
  client.on("message", (topic, payload) => onMessage(topic, payload));
}

// --- commands and their acknowledgements ------------------------------------------------

/** Publish a command (QoS 1) and follow it: broker PUBACK, then the bridge's ack. */
function sendCommand(command, args = {}) {
  const id = `dash-${Date.now().toString(36)}-${++commandCount}`;
  const entry = { id, command, state: "sent", text: "sent", sent: Date.now(), ...args };
  state.acks.set(id, entry);
  renderAck(entry);
  if (!client || !client.connected) {
    setAck(entry, "failed", "not connected to the broker");
    return id;
  }
  const body = JSON.stringify({ id, command, ...args });
  client.publish(`${state.config.prefix}/cmd`, body, { qos: 1 }, (err) => {
    if (err) {
      clearTimeout(entry.timer);
      if (command === "move_leader") state.pendingPoint = null;
      // mqtt.js reports a PUBACK reason code >= 0x80 as an error with that code.
      if (typeof err.code === "number" && err.code >= 0x80) {
        setAck(entry, "rejected", `rejected by the broker: ${reasonText(err.code, err.message)}`);
      } else {
        setAck(entry, "failed", `not sent: ${err.message}`);
      }
    } else if (entry.state === "sent") {
      setAck(entry, "delivered", "delivered to the broker; waiting for the bridge");
    }
  });
  entry.timer = setTimeout(() => {
    if (entry.state === "sent" || entry.state === "delivered") {
      setAck(entry, "timeout", `no answer from the bridge in ${state.config.ack_timeout} s`);
      if (command === "move_leader") state.pendingPoint = null;
      dirty = true;
    }
  }, state.config.ack_timeout * 1000);
  return id;
}

function setAck(entry, s, text) {
  entry.state = s;
  entry.text = text;
  renderAck(entry);
}

function renderAck(entry) {
  const list = document.getElementById("acks");
  let li = list.querySelector(`li[data-id="${entry.id}"]`);
  if (!li) {
    li = document.createElement("li");
    li.dataset.id = entry.id;
    li.dataset.command = entry.command;
    list.prepend(li);
    while (list.children.length > 50) list.lastElementChild.remove();
  }
  li.dataset.state = entry.state;
  const when = new Date(entry.sent).toLocaleTimeString();
  li.innerHTML = "";
  const w = document.createElement("span");
  w.className = "when";
  w.textContent = when;
  li.append(w, `${entry.command}: ${entry.text}`);
}

function setupButtons() {
  for (const b of document.querySelectorAll("#commands button[data-command]")) {
    b.addEventListener("click", () => {
      const command = b.dataset.command;
      if (command === "abort") {
        document.getElementById("confirm-abort").hidden = false; // confirm first
        return;
      }
      sendCommand(command);
    });
  }
  document.getElementById("confirm-abort-yes").addEventListener("click", () => {
    document.getElementById("confirm-abort").hidden = true;
    sendCommand("abort");
  });
  document.getElementById("confirm-abort-no").addEventListener("click", () => {
    document.getElementById("confirm-abort").hidden = true;
  });
  document.getElementById("move-leader").addEventListener("click", () => setPicking(!picking));
}

// "move leader": the next click on the map is the leader's new waypoint.
let picking = false;
function setPicking(on) {
  picking = on;
  document.getElementById("move-leader").setAttribute("aria-pressed", String(on));
  document.getElementById("move-hint").hidden = !on;
  canvas.classList.toggle("picking", on);
}

function moveLeaderTo(n, e) {
  const waypoints = [[round(n, 2), round(e, 2)]];
  state.pendingPoint = waypoints[0];
  sendCommand("move_leader", { waypoints });
  setPicking(false);
  dirty = true;
}

function round(x, d) {
  const k = 10 ** d;
  return Math.round(x * k) / k;
}

// --- tables -----------------------------------------------------------------------------

const fmt = (x, d) => (x == null || Number.isNaN(x) ? "—" : Number(x).toFixed(d));
const COLUMNS = [
  ["id", (v) => String(v.id)],
  ["slot", (v) => (v.slot == null ? "—" : String(v.slot))],
  ["state", stateText],
  ["mode", (v) => v.mode || "—"],
  ["armed", (v) => (v.armed ? "armed" : "disarmed")],
  ["link", (v) => (v.link_quality == null ? "—" : `${Math.round(100 * v.link_quality)} %`)],
  ["battery", (v) => (v.battery == null ? "—" : `${fmt(v.battery, 0)} %`)],
  ["error", (v) => (v.error == null ? "—" : `${fmt(v.error, 2)} m`)],
  ["north", (v) => fmt(v.position && v.position[0], 1)],
  ["east", (v) => fmt(v.position && v.position[1], 1)],
  ["up", (v) => fmt(v.position && v.position[2], 1)],
  ["speed", (v) => fmt(v.speed, 2)],
];

function sortedVehicles() {
  return [...state.vehicles.values()].sort(
    (a, b) => (a.slot ?? 1e9) - (b.slot ?? 1e9) || a.key.localeCompare(b.key));
}

function renderTable() {
  const body = document.querySelector("#vehicles tbody");
  const rows = new Map([...body.rows].map((r) => [r.dataset.id, r]));
  const order = sortedVehicles();
  order.forEach((v, i) => {
    let tr = rows.get(v.key);
    if (!tr) {
      tr = document.createElement("tr");
      tr.dataset.id = v.key;
      for (const [name] of COLUMNS) {
        const td = document.createElement("td");
        td.dataset.field = name;
        tr.append(td);
      }
      // The id cell: a dot in the vehicle's map colour, then the id.
      tr.cells[0].append(Object.assign(document.createElement("i"), { className: "dot" }),
        document.createElement("span"));
    }
    rows.delete(v.key);
    if (body.rows[i] !== tr) body.insertBefore(tr, body.rows[i] || null);
    tr.dataset.state = v.state || "";
    // No news of it for 3 s (its messages stopped, or the bridge did): shown dimmed.
    tr.classList.toggle("stale", Date.now() - v.updated > 3000);
    tr.cells[0].firstChild.style.background = colourOf(v);
    COLUMNS.forEach(([name, get], k) => {
      const text = get(v);
      const target = k === 0 ? tr.cells[0].lastChild : tr.cells[k];
      if (target.textContent !== text) target.textContent = text;
      if (name === "error") tr.cells[k].title = v.waiting || "";
    });
  });
  for (const tr of rows.values()) tr.remove();

  const s = state.swarm;
  setText("mission", s.mission || state.config.mission || state.config.prefix);
  setText("phase", s.phase || "—");
  setText("time", s.t == null ? "—" : `${fmt(s.t, 1)} s`);
  setText("ferror", s.formation_error == null ? "—" : `${fmt(s.formation_error, 2)} m`);
  setText("minsep", s.min_separation == null ? "—" : `${fmt(s.min_separation, 1)} m`);
  const b = document.getElementById("bridge");
  b.dataset.state = state.bridge;
  const bridgeText = state.bridgeReason ? `${state.bridge} (${state.bridgeReason})` : state.bridge;
  if (b.textContent !== bridgeText) b.textContent = bridgeText;
  renderInterfaces();
}

function setText(id, text) {
  const el = document.getElementById(id);
  if (el.textContent !== text) el.textContent = text;
}

function renderEvent(e) {
  const list = document.getElementById("events");
  const li = document.createElement("li");
  li.className = e.level || "info";
  li.dataset.kind = e.kind || "";
  const w = document.createElement("span");
  w.className = "when";
  w.textContent = e.t == null ? "—" : `${Number(e.t).toFixed(1)} s`;
  li.append(w, `${e.kind}: ${e.message}`);
  list.prepend(li);
  while (list.children.length > MAX_EVENTS) list.lastElementChild.remove();
}

/** The interfaces' own counters, generically: one key/value row per leaf. */
function renderInterfaces() {
  const flat = [];
  const walk = (prefix, value) => {
    if (value && typeof value === "object" && !Array.isArray(value)) {
      for (const [k, v] of Object.entries(value)) walk(prefix ? `${prefix}.${k}` : k, v);
    } else {
      flat.push([prefix, Array.isArray(value) ? JSON.stringify(value) : value]);
    }
  };
  walk("", state.interfaces);
  const panel = document.getElementById("interfaces-panel");
  panel.hidden = flat.length === 0;
  const dl = document.getElementById("interfaces");
  const html = flat.map(([k, v]) => [k, typeof v === "number" ? String(round(v, 3)) : String(v)]);
  const key = JSON.stringify(html);
  if (dl.dataset.key === key) return;
  dl.dataset.key = key;
  dl.innerHTML = "";
  for (const [k, v] of html) {
    const dt = document.createElement("dt");
    dt.textContent = k;
    const dd = document.createElement("dd");
    dd.textContent = v;
    dd.dataset.key = k;
    dl.append(dt, dd);
  }
}

// --- the plan view ----------------------------------------------------------------------

const canvas = document.getElementById("map");
const ctx = canvas.getContext("2d");
/** The view: the [north, east] at the canvas centre and pixels per metre. */
const view = { n: 0, e: 0, scale: 8, auto: true };
const COLOURS = {};

function cssColours() {
  const css = getComputedStyle(document.documentElement);
  for (const name of ["controlled", "armed", "disarmed", "lost", "leader", "slot", "obstacle", "fence", "ink", "muted"]) {
    COLOURS[name] = css.getPropertyValue(`--${name}`).trim();
  }
}

/** Mode and armed state by colour (the legend says which). */
function colourOf(v) {
  if (v.state === "lost") return COLOURS.lost;
  if (!v.armed) return COLOURS.disarmed;
  return /OFFBOARD|GUIDED/i.test(v.mode || "") ? COLOURS.controlled : COLOURS.armed;
}

const size = () => ({ w: canvas.clientWidth, h: canvas.clientHeight });
function toScreen(n, e) {
  const { w, h } = size();
  return [w / 2 + (e - view.e) * view.scale, h / 2 - (n - view.n) * view.scale];
}
function toWorld(x, y) {
  const { w, h } = size();
  return [view.n - (y - h / 2) / view.scale, view.e + (x - w / 2) / view.scale];
}

/** The points the view fits: vehicles, leader, route, slots, obstacles (not a far fence). */
function extentPoints() {
  const pts = [];
  for (const v of state.vehicles.values()) if (v.position && v.position[0] != null) pts.push(v.position);
  const L = state.swarm.leader;
  if (L && L[0] != null) pts.push(L);
  for (const w of currentRoute()) pts.push(w);
  for (const o of state.plan.obstacles || []) {
    if (o.center) pts.push([o.center[0] - o.radius, o.center[1] - o.radius], [o.center[0] + o.radius, o.center[1] + o.radius]);
    if (o.lower) pts.push(o.lower, o.upper);
    if (o.vertices) pts.push(...o.vertices);
  }
  return pts;
}

function fit() {
  const pts = extentPoints();
  if (!pts.length) return;
  let [n0, n1, e0, e1] = [Infinity, -Infinity, Infinity, -Infinity];
  for (const p of pts) {
    n0 = Math.min(n0, p[0]); n1 = Math.max(n1, p[0]);
    e0 = Math.min(e0, p[1]); e1 = Math.max(e1, p[1]);
  }
  const { w, h } = size();
  const span = (a, b) => Math.max(b - a, 20);
  view.n = (n0 + n1) / 2;
  view.e = (e0 + e1) / 2;
  view.scale = 0.8 * Math.min(w / span(e0, e1), h / span(n0, n1));
}

/** 1, 2 or 5 × 10^k: the round step nearest above `x`. */
function niceStep(x) {
  const k = 10 ** Math.floor(Math.log10(x));
  for (const m of [1, 2, 5, 10]) if (m * k >= x) return m * k;
  return 10 * k;
}

function drawGrid(w, h) {
  const step = niceStep(70 / view.scale);
  const [nTop, eLeft] = toWorld(0, 0);
  const [nBottom, eRight] = toWorld(w, h);
  ctx.lineWidth = 1;
  ctx.font = "10px system-ui, sans-serif";
  ctx.fillStyle = COLOURS.muted;
  for (let e = Math.ceil(eLeft / step) * step; e <= eRight; e += step) {
    const [x] = toScreen(0, e);
    ctx.strokeStyle = Math.abs(e) < step / 2 ? "#b8bec8" : "#eceef2";
    line([[x, 0], [x, h]]);
    ctx.fillText(`E ${round(e, 3)}`, x + 2, h - 4);
  }
  for (let n = Math.ceil(nBottom / step) * step; n <= nTop; n += step) {
    const [, y] = toScreen(n, 0);
    ctx.strokeStyle = Math.abs(n) < step / 2 ? "#b8bec8" : "#eceef2";
    line([[0, y], [w, y]]);
    ctx.fillText(`N ${round(n, 3)}`, 2, y - 2);
  }
  drawScale(w, h, step);
}

/** The scale bar and the grid's step (bottom left, on a white box), the north arrow. */
function drawScale(w, h, step) {
  const bar = niceStep(100 / view.scale);
  const px = bar * view.scale;
  ctx.fillStyle = "rgba(255, 255, 255, 0.9)";
  ctx.fillRect(6, h - 58, Math.max(px, 70) + 24, 52);
  ctx.strokeStyle = COLOURS.ink;
  ctx.fillStyle = COLOURS.ink;
  ctx.lineWidth = 2;
  const y = h - 30;
  line([[16, y], [16 + px, y]]);
  line([[16, y - 5], [16, y + 5]]);
  line([[16 + px, y - 5], [16 + px, y + 5]]);
  ctx.font = "11px system-ui, sans-serif";
  ctx.textAlign = "center";
  ctx.fillText(`${bar} m`, 16 + px / 2, y - 9);
  ctx.textAlign = "left";
  ctx.fillStyle = COLOURS.muted;
  ctx.fillText(`grid ${step} m`, 16, y + 18);
  ctx.fillStyle = COLOURS.ink;
  ctx.lineWidth = 1.5;
  line([[w - 24, h - 20], [w - 24, h - 50]]);
  ctx.beginPath();
  ctx.moveTo(w - 24, h - 56);
  ctx.lineTo(w - 29, h - 46);
  ctx.lineTo(w - 19, h - 46);
  ctx.fill();
  ctx.fillText("N", w - 28, h - 60);
}

function line(points) {
  ctx.beginPath();
  points.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
  ctx.stroke();
}

function polygon(points, close = true) {
  ctx.beginPath();
  points.forEach((p, i) => {
    const [x, y] = toScreen(p[0], p[1]);
    i ? ctx.lineTo(x, y) : ctx.moveTo(x, y);
  });
  if (close) ctx.closePath();
}

function drawGeofence() {
  const g = state.plan.geofence;
  if (!g) return;
  ctx.save();
  ctx.strokeStyle = COLOURS.fence;
  ctx.setLineDash([8, 5]);
  ctx.lineWidth = 1.5;
  if (g.polygon && g.polygon.length >= 3) {
    polygon(g.polygon);
    ctx.stroke();
  }
  if (g.radius) {
    const [x, y] = toScreen(0, 0);
    ctx.beginPath();
    ctx.arc(x, y, g.radius * view.scale, 0, 2 * Math.PI);
    ctx.stroke();
  }
  ctx.restore();
}

function drawObstacles() {
  ctx.save();
  ctx.fillStyle = "rgba(111, 111, 111, 0.35)";
  ctx.strokeStyle = COLOURS.obstacle;
  for (const o of state.plan.obstacles || []) {
    if (o.center && o.radius) {
      const [x, y] = toScreen(o.center[0], o.center[1]);
      ctx.beginPath();
      ctx.arc(x, y, o.radius * view.scale, 0, 2 * Math.PI);
    } else if (o.lower && o.upper) {
      const [lo, hi] = [o.lower, o.upper];
      polygon([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]);
    } else if (o.vertices) {
      polygon(o.vertices);
    } else {
      continue;
    }
    ctx.fill();
    ctx.stroke();
  }
  ctx.restore();
}

/** The route: the bridge's (if it publishes one), the page's accepted move, or the plan's. */
function currentRoute() {
  if (state.route) return state.route;
  return state.plan.route || [];
}

function drawLeader() {
  const L = state.swarm.leader;
  ctx.save();
  ctx.strokeStyle = COLOURS.leader;
  ctx.fillStyle = COLOURS.leader;
  // Its trail, then the route ahead from where it is.
  if (state.leaderTrail.length > 1) {
    ctx.globalAlpha = 0.4;
    ctx.lineWidth = 1;
    line(state.leaderTrail.map((p) => toScreen(p[0], p[1])));
    ctx.globalAlpha = 1;
  }
  const route = currentRoute();
  const start = L && L[0] != null ? L : state.plan.route_start;
  if (route.length) {
    ctx.setLineDash([6, 4]);
    ctx.lineWidth = 1.5;
    line([start, ...route].filter(Boolean).map((p) => toScreen(p[0], p[1])));
    ctx.setLineDash([]);
    for (const p of route) {
      const [x, y] = toScreen(p[0], p[1]);
      ctx.beginPath();
      ctx.arc(x, y, 4, 0, 2 * Math.PI);
      ctx.stroke();
    }
  }
  if (L && L[0] != null) {
    const [x, y] = toScreen(L[0], L[1]);
    ctx.beginPath();
    ctx.moveTo(x, y - 8); ctx.lineTo(x + 8, y); ctx.lineTo(x, y + 8); ctx.lineTo(x - 8, y);
    ctx.closePath();
    ctx.globalAlpha = 0.85;
    ctx.fill();
    ctx.globalAlpha = 1;
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillText("leader", x - 16, y + 20); // below: the vehicles' labels are above right
  }
  if (state.pendingPoint) {
    const [x, y] = toScreen(state.pendingPoint[0], state.pendingPoint[1]);
    ctx.beginPath();
    ctx.arc(x, y, 7, 0, 2 * Math.PI);
    ctx.setLineDash([2, 2]);
    ctx.stroke();
  }
  ctx.restore();
}

/** Slots: each vehicle's target when the telemetry carries one, else the formation's
 * offsets about the leader (from the mission: the slots, not who is assigned to them). */
function slotPoints() {
  const targets = [];
  for (const v of state.vehicles.values()) {
    if (v.target && v.target[0] != null) targets.push({ p: v.target, v });
  }
  if (targets.length) return targets;
  const L = state.swarm.leader;
  const f = state.plan.formation;
  if (!L || L[0] == null || !f || f.length !== state.vehicles.size) return [];
  return f.map((o) => ({ p: [L[0] + o[0], L[1] + o[1]], v: null }));
}

function drawSlots() {
  ctx.save();
  ctx.strokeStyle = COLOURS.slot;
  ctx.lineWidth = 1.5;
  for (const { p, v } of slotPoints()) {
    const [x, y] = toScreen(p[0], p[1]);
    ctx.strokeRect(x - 5, y - 5, 10, 10);
    if (v && v.position) {
      ctx.globalAlpha = 0.4;
      line([[x, y], toScreen(v.position[0], v.position[1])]);
      ctx.globalAlpha = 1;
    }
  }
  ctx.restore();
}

function drawVehicles() {
  const list = sortedVehicles();
  ctx.save();
  for (const v of list) {
    if (v.trail.length < 2) continue;
    ctx.strokeStyle = colourOf(v);
    ctx.globalAlpha = 0.45;
    ctx.lineWidth = 1.2;
    line(v.trail.map((p) => toScreen(p[0], p[1])));
  }
  ctx.globalAlpha = 1;
  ctx.font = "bold 11px system-ui, sans-serif";
  for (const v of list) {
    if (!v.position || v.position[0] == null) continue;
    const [x, y] = toScreen(v.position[0], v.position[1]);
    const colour = colourOf(v);
    ctx.save();
    ctx.translate(x, y);
    if (v.heading != null) {
      // Heading: degrees clockwise from north; the screen's y grows downward.
      ctx.rotate((v.heading * Math.PI) / 180);
      ctx.beginPath();
      ctx.moveTo(0, -11); ctx.lineTo(7, 7); ctx.lineTo(0, 3); ctx.lineTo(-7, 7);
      ctx.closePath();
    } else {
      ctx.beginPath();
      ctx.arc(0, 0, 7, 0, 2 * Math.PI);
    }
    ctx.fillStyle = colour;
    ctx.strokeStyle = "#1d2330";
    ctx.lineWidth = 1;
    ctx.fill();
    ctx.stroke();
    ctx.restore();
    ctx.fillStyle = COLOURS.ink;
    ctx.fillText(String(v.id), x + 10, y - 8);
  }
  ctx.restore();
}

function draw() {
  const dpr = window.devicePixelRatio || 1;
  const { w, h } = size();
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
  }
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  // While a point is being picked the map holds still under the operator's cursor.
  if (view.auto && !picking) fit();
  drawGrid(w, h);
  drawGeofence();
  drawObstacles();
  drawLeader();
  drawSlots();
  drawVehicles();
}

// At most 10 redraws a second, and none while nothing changed: telemetry comes at a few
// Hz, and a page that redrew at the screen's 60 Hz would take a good part of a core of a
// ground-station laptop (or of the machine the bridge runs on) for nothing.
const FRAME_MS = 100;
function frame() {
  if (dirty) {
    dirty = false;
    draw();
  }
}

/** The operator's own gestures (pan, zoom, fit) are drawn at the next frame, not later. */
let frameAsked = false;
function redrawSoon() {
  dirty = true;
  if (frameAsked) return;
  frameAsked = true;
  requestAnimationFrame(() => {
    frameAsked = false;
    frame();
  });
}

// Pan (drag), zoom (wheel, about the cursor), pick (a click while "move leader" is on).
function setupMap() {
  let drag = null;
  canvas.addEventListener("mousedown", (ev) => {
    drag = { x: ev.offsetX, y: ev.offsetY, n: view.n, e: view.e, moved: false };
  });
  window.addEventListener("mouseup", () => {
    canvas.classList.remove("dragging");
    drag = null;
  });
  canvas.addEventListener("mousemove", (ev) => {
    const [n, e] = toWorld(ev.offsetX, ev.offsetY);
    setText("cursor", `north ${n.toFixed(1)} m, east ${e.toFixed(1)} m`);
    if (!drag) return;
    const dx = ev.offsetX - drag.x;
    const dy = ev.offsetY - drag.y;
    if (!drag.moved && Math.hypot(dx, dy) < 4) return;
    drag.moved = true;
    canvas.classList.add("dragging");
    view.auto = false;
    view.e = drag.e - dx / view.scale;
    view.n = drag.n + dy / view.scale;
    redrawSoon();
  });
  canvas.addEventListener("click", (ev) => {
    if (!picking) return;
    const [n, e] = toWorld(ev.offsetX, ev.offsetY);
    moveLeaderTo(n, e);
  });
  canvas.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    const [n, e] = toWorld(ev.offsetX, ev.offsetY);
    view.scale = Math.min(500, Math.max(0.05, view.scale * Math.exp(-ev.deltaY * 0.0015)));
    // Keep the point under the cursor where it is.
    const [n2, e2] = toWorld(ev.offsetX, ev.offsetY);
    view.n += n - n2;
    view.e += e - e2;
    view.auto = false;
    redrawSoon();
  }, { passive: false });
  document.getElementById("fit").addEventListener("click", () => {
    view.auto = true;
    redrawSoon();
  });
  window.addEventListener("resize", redrawSoon);
}

// --- start ------------------------------------------------------------------------------

function showLogin(error) {
  const form = document.getElementById("login");
  form.hidden = false;
  document.getElementById("login-user").value = state.config.username || "";
  document.getElementById("login-error").textContent = error || "";
  document.getElementById("login-password").focus();
}

function setupLogin() {
  document.getElementById("login").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const user = document.getElementById("login-user").value.trim();
    const password = document.getElementById("login-password").value;
    document.getElementById("login-password").value = ""; // kept only by the client
    connect(user || undefined, password || undefined);
  });
}

async function start() {
  cssColours();
  const response = await fetch("config.json", { cache: "no-store" });
  state.config = await response.json();
  const plan = state.config.plan || {};
  state.plan = { ...state.plan, ...plan };
  document.title = `swarmctl: ${state.config.mission || state.config.prefix}`;
  setupButtons();
  setupMap();
  setupLogin();
  setConnection("connecting");
  if (state.config.ask_password) {
    setConnection("offline", "password needed");
    showLogin();
  } else {
    connect(state.config.username, state.config.password);
  }
  // The tables at a steady few Hz (the map redraws on every message, once a frame).
  let ticks = 0;
  setInterval(() => {
    if (tableDirty || ++ticks % 5 === 0) { // once a second anyway: rows go stale
      tableDirty = false;
      renderTable();
    }
  }, 200);
  setInterval(frame, FRAME_MS);
}

/** For tests and the console: the latest state, plain data only. */
window.dashboard = {
  state,
  view,
  vehicles: () => sortedVehicles().map((v) => ({
    id: v.id, slot: v.slot, state: v.state, mode: v.mode, armed: v.armed,
    position: v.position || null, velocity: v.velocity || null, speed: v.speed ?? null,
    heading: v.heading, trail: v.trail.length, updated: v.updated,
  })),
  acks: () => [...state.acks.values()].map(({ timer, ...a }) => a),
  command: sendCommand,
  toScreen, // [north, east] -> canvas CSS pixels (for a test's clicks)
  connected: () => state.connection === "connected",
};

start().catch((err) => {
  setConnection("error", `cannot start: ${err.message}`);
  console.error(err);
});
