"use strict";
// The TwinLoop dashboard. One EventSource stream of DashboardState (services/orchestrator/dashboard.py) drives
// every panel; the road network is fetched once per connection. Plotly comes from the orchestrator itself.

const seen = { updates: 0, vehicles: 0, latencyPoints: 0, learningPoints: 0, phaseMarks: 0, eventMarks: 0, jobs: [],
               whatif: null };
window.twinloopDashboard = seen; // what the browser test reads

const $ = (id) => document.getElementById(id);
const fmt = (v, digits = 3) => (v === null || v === undefined ? "–" : Number(v).toFixed(digits));
const hue = (j, n) => `hsl(${Math.round((j * 360) / Math.max(n, 1))} 70% 42%)`;
const LOCAL = "#303640";
const NO_TASK = "#b8bec8";
const PLOT_CONFIG = { displaylogo: false, responsive: true, modeBarButtonsToRemove: ["lasso2d", "select2d"] };

let network = null;
let roads = null; // an off-screen canvas with the roads, drawn once per network
let last = null; // the last state drawn: the map is drawn again when the network arrives after it

// ---- the map ---------------------------------------------------------------------------------------
function mapTransform(canvas) {
  const [x0, y0, x1, y1] = network.bounds;
  const margin = 18;
  const scale = Math.min((canvas.width - 2 * margin) / (x1 - x0 || 1), (canvas.height - 2 * margin) / (y1 - y0 || 1));
  return (x, y) => [margin + (x - x0) * scale, canvas.height - margin - (y - y0) * scale];
}

function drawRoads(canvas) {
  roads = document.createElement("canvas");
  roads.width = canvas.width;
  roads.height = canvas.height;
  const ctx = roads.getContext("2d");
  const at = mapTransform(canvas);
  ctx.strokeStyle = "#c9ced6";
  ctx.lineWidth = 2;
  ctx.beginPath();
  for (const edge of network.edges) {
    edge.forEach(([x, y], i) => (i ? ctx.lineTo(...at(x, y)) : ctx.moveTo(...at(x, y))));
  }
  ctx.stroke();
}

function rsuColour(rsu, n) {
  if (rsu.up === false) return "#d73027";
  if (rsu.rate_hz < rsu.nominal_rate_hz * 0.999) return "#f0a202";
  return hue(rsu.index, n);
}

function drawMap(state) {
  const canvas = $("map");
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!network) return;
  if (!roads) drawRoads(canvas);
  ctx.drawImage(roads, 0, 0);
  const at = mapTransform(canvas);
  const n = state.rsus.length;
  const fleet = state.fleet;
  if (fleet) {
    ctx.globalAlpha = 0.18; // a faint line from each vehicle to the RSU of its last task
    for (let i = 0; i < fleet.vehicles.length; i++) {
      const a = fleet.last_action[i];
      if (a > 0 && state.rsus[a - 1]) {
        ctx.strokeStyle = hue(a - 1, n);
        ctx.beginPath();
        ctx.moveTo(...at(fleet.x[i], fleet.y[i]));
        ctx.lineTo(...at(state.rsus[a - 1].x, state.rsus[a - 1].y));
        ctx.stroke();
      }
    }
    ctx.globalAlpha = 1;
    for (let i = 0; i < fleet.vehicles.length; i++) {
      const a = fleet.last_action[i];
      ctx.fillStyle = a < 0 ? NO_TASK : a === 0 ? LOCAL : hue(a - 1, n);
      ctx.beginPath();
      ctx.arc(...at(fleet.x[i], fleet.y[i]), 3.2, 0, 2 * Math.PI);
      ctx.fill();
    }
  }
  const maxLoad = Math.max(1, ...state.rsus.map((r) => r.backlog_cycles || 0));
  for (const rsu of state.rsus) {
    const [px, py] = at(rsu.x, rsu.y);
    ctx.fillStyle = rsuColour(rsu, n);
    ctx.fillRect(px - 7, py - 7, 14, 14);
    ctx.strokeStyle = "#fff";
    ctx.strokeRect(px - 7, py - 7, 14, 14);
    if (rsu.up === false) { // down: a cross
      ctx.strokeStyle = "#fff";
      ctx.beginPath();
      ctx.moveTo(px - 5, py - 5); ctx.lineTo(px + 5, py + 5); ctx.moveTo(px + 5, py - 5); ctx.lineTo(px - 5, py + 5);
      ctx.stroke();
    }
    const h = 26 * Math.sqrt((rsu.backlog_cycles || 0) / maxLoad); // backlog bar above the marker
    ctx.fillStyle = "rgba(29,35,48,.55)";
    ctx.fillRect(px + 9, py + 7 - h, 4, h);
    ctx.fillStyle = "#1d2330";
    ctx.font = "10px system-ui";
    ctx.fillText(String(rsu.index), px - 3, py - 10);
  }
  seen.vehicles = fleet ? fleet.vehicles.length : 0;
}

function drawLegend(n) {
  const items = [[LOCAL, "local"], [NO_TASK, "no task yet"], ["#f0a202", "RSU degraded"], ["#d73027", "RSU down"]];
  for (let j = 0; j < n; j++) items.push([hue(j, n), `RSU ${j}`]);
  $("map-legend").replaceChildren(...items.map(([c, t]) => {
    const swatch = document.createElement("i");
    swatch.style.background = c;
    const item = document.createElement("span");
    item.append(swatch, t);
    return item;
  }));
}

// ---- latency over time and the phase table -----------------------------------------------------------
const DASHES = { mean: "solid", p90: "dot", p99: "dash" };

function drawLatency(state) {
  const traces = [];
  state.latency.forEach((s, i) => {
    const x = s.start_s.map((t) => t + s.bin_s / 2);
    for (const stat of ["mean", "p90", "p99"]) {
      traces.push({ x, y: s[stat], name: `${s.label} ${stat === "mean" ? "mean" : stat.toUpperCase()}`,
                    mode: "lines", line: { dash: DASHES[stat], width: stat === "mean" ? 2 : 1.2,
                                           color: `hsl(${(i * 137) % 360} 60% 40%)` } });
    }
  });
  traces.push(...twinMarks(state));
  const bounds = state.phases.slice(1).map((p) => p.start_s);
  Plotly.react("latency-chart", traces, timeLayout(state, "latency (s)"), PLOT_CONFIG);
  seen.latencyPoints = state.latency.reduce((n, s) => n + s.mean.length, 0);
  seen.phaseMarks = bounds.length;
  seen.eventMarks = state.events.length;
}

// the twin's triggers, syncs and skips on a chart over simulated time, at y = 0
function twinMarks(state) {
  const marks = { trigger: ["triangle-up", "twin trigger"], sync: ["triangle-down", "twin sync"],
                  skipped: ["x", "trigger skipped"] };
  return Object.entries(marks).flatMap(([kind, [symbol, name]]) => {
    const evs = state.events.filter((e) => e.kind === kind);
    return evs.length ? [{ x: evs.map((e) => e.time_s), y: evs.map(() => 0), name, mode: "markers", yaxis: "y",
                           marker: { symbol, size: 10, color: kind === "sync" ? "#1a9850" : "#4b5563" },
                           text: evs.map((e) => `${e.method} ${e.job}`), hoverinfo: "x+text" }] : [];
  });
}

// a chart over the run's simulated time, its phases dashed and named
function timeLayout(state, yTitle, extra = {}) {
  const bounds = state.phases.slice(1).map((p) => p.start_s);
  return {
    margin: { l: 50, r: 50, t: 10, b: 40 }, legend: { orientation: "h", y: -0.2 },
    xaxis: { title: { text: "simulated time (s)" }, range: [0, state.duration_s] },
    yaxis: { title: { text: yTitle }, rangemode: "tozero" },
    shapes: bounds.map((x) => ({ type: "line", x0: x, x1: x, yref: "paper", y0: 0, y1: 1,
                                 line: { dash: "dash", color: "#9aa1ad", width: 1 } })),
    annotations: state.phases.map((p) => ({ x: p.start_s, y: 1, yref: "paper", xanchor: "left", yanchor: "top",
                                            text: p.name, showarrow: false, font: { size: 11, color: "#6b7280" } })),
    ...extra,
  };
}

// ---- training curves: the physical agents' TD loss and reward per window ------------------------------
function drawLearning(state) {
  $("learning-panel").hidden = state.learning.length === 0;
  if (!state.learning.length) return;
  const traces = state.learning.flatMap((s, i) => {
    const color = `hsl(${(i * 137) % 360} 60% 40%)`;
    return [{ x: s.t_end, y: s.td_loss, name: `${s.label} TD loss`, mode: "lines", line: { color, width: 2 } },
            { x: s.t_end, y: s.reward, name: `${s.label} reward`, mode: "lines", yaxis: "y2",
              line: { color, width: 1.2, dash: "dot" } }];
  });
  traces.push(...twinMarks(state));
  Plotly.react("learning-chart", traces, timeLayout(state, "TD loss", {
    yaxis2: { title: { text: "reward (-s)" }, overlaying: "y", side: "right" } }), PLOT_CONFIG);
  seen.learningPoints = state.learning.reduce((n, s) => n + s.td_loss.length, 0);
}

// Every cell is text, never HTML: a job's error comes from the twin, and `twinloop view` shows whatever a run
// directory holds; either could carry markup that would run as script in the operator's page.
function textElement(tag, text, className) {
  const el = document.createElement(tag);
  el.textContent = String(text);
  if (className) el.className = className;
  return el;
}

function fillTable(id, rows) {
  $(id).querySelector("tbody").replaceChildren(...rows.map((cells) => {
    const row = document.createElement("tr");
    row.append(...cells.map((c) => (Array.isArray(c) ? textElement("td", c[0], c[1]) : textElement("td", c))));
    return row;
  }));
}

function drawPhaseTable(state) {
  const label = Object.fromEntries(state.latency.map((s) => [s.method, s.label]));
  fillTable("phase-table", state.phase_rows.map((r) =>
    [label[r.method] || r.method, r.phase, r.n, fmt(r.mean), fmt(r.p90), fmt(r.p99)]));
}

// ---- servers, hosts, counters -------------------------------------------------------------------
function drawServers(state) {
  const n = state.rsus.length;
  const ids = state.rsus.map((r) => `RSU ${r.index}`);
  Plotly.react("servers-chart", [
    { x: ids, y: state.rsus.map((r) => (r.backlog_cycles || 0) / 1e9), type: "bar", name: "backlog (Gcycles)",
      marker: { color: state.rsus.map((r) => rsuColour(r, n)) } },
    { x: ids, y: state.rsus.map((r) => r.rate_hz / 1e9), name: "service rate (GHz)", mode: "markers+lines",
      yaxis: "y2", line: { color: "#1d2330", width: 1 } },
  ], {
    margin: { l: 45, r: 45, t: 10, b: 60 }, showlegend: true, legend: { orientation: "h", y: -0.35 },
    yaxis: { title: { text: "Gcycles" }, rangemode: "tozero" },
    yaxis2: { title: { text: "GHz" }, overlaying: "y", side: "right", rangemode: "tozero" },
  }, PLOT_CONFIG);
  fillTable("hosts-table", Object.entries(state.hosts).sort().map(([h, v]) => [h, v]));
  const c = state.counters;
  const ledger = c.ledger || {};
  const rejected = Object.values(c.rejected_payloads).reduce((a, b) => a + b, 0);
  const items = [["tasks generated", ledger.generated], ["tasks completed", ledger.completed],
                 ["tasks failed", ledger.failed], ["tasks unaccounted", ledger.unaccounted],
                 ["late decisions", c.late_decisions], ["rejected payloads", rejected],
                 ["agent states restored", c.restored_states], ["agent states lost", c.lost_states]];
  $("counters").replaceChildren(...items.flatMap(([k, v]) =>
    [textElement("dt", k), textElement("dd", v === undefined ? "–" : v)]));
}

// ---- the twin -----------------------------------------------------------------------------------
function drawTwin(state) {
  const cur = state.twin.current;
  const progress = state.twin.progress_sim_s;
  if (cur) {
    const budget = cur.twin ? cur.twin.t_dt_s : 0;
    $("twin-current").textContent = `${cur.job_id}: ${cur.state}` +
      (progress !== null && budget ? `, ${progress.toFixed(0)} of ${budget.toFixed(0)} simulated s trained` : "");
    $("twin-progress").style.width = budget ? `${Math.min(100, (100 * (progress || 0)) / budget)}%` : "0";
  } else {
    $("twin-current").textContent = state.twin.jobs.length ? "idle" : "no job yet";
    $("twin-progress").style.width = "0";
  }
  fillTable("jobs-table", state.twin.jobs.slice().reverse().map((j) => [
    j.job_id, j.source, [j.state + (j.error ? `: ${j.error}` : ""), j.state], fmt(j.trigger_t, 1), fmt(j.sync_t, 1),
    j.synced_agents, j.twin ? fmt(j.twin.train_wall_s, 1) : "–", predicted(j, state.twin.realised_mean_s[j.job_id]),
    estimated(j)]));
  seen.jobs = state.twin.jobs.map((j) => ({
    id: j.job_id, state: j.state, predicted: predictedMean(j), realised: state.twin.realised_mean_s[j.job_id] ?? null,
  }));
  $("trigger-form").classList.toggle("hidden", !state.live || state.done);
  $("whatif-form").classList.toggle("hidden", !state.live || state.done);
  $("whatif-panel").hidden = !state.live && !seen.whatif; // a finished run's view has no twin to ask
}

// A job's prediction of the window after its sync (mean / P99, s), and an estimated twin's errors at its snapshot.
function predictedMean(j) {
  return j.twin && j.twin.prediction && j.twin.prediction.tasks ? j.twin.prediction.mean : null;
}

function predicted(j, realised) {
  const p = j.twin && j.twin.prediction;
  if (!p || !p.tasks) return "–";
  return `${fmt(p.mean, 2)} / ${fmt(p.p99, 1)}` + (realised !== undefined ? ` (realised mean ${fmt(realised, 2)})` : "");
}

function estimated(j) {
  const e = j.twin && j.twin.estimates;
  if (!e || !e.arrival_mean_s) return j.twin ? "oracle" : "–";
  const pct = (x) => `${x >= 0 ? "+" : ""}${(100 * x).toFixed(0)} %`;
  return `arrival ${pct(e.arrival_mean_s.relative_error)}, RSU rates ${pct(e.server_rate_hz.relative_error)}`;
}

// ---- the header and the stream -----------------------------------------------------------------
function drawHeader(state) {
  $("run").textContent = `${state.scenario}${state.seed !== null ? ` · seed ${state.seed}` : ""} · ${state.label}`;
  $("clock").textContent = state.live
    ? `t = ${state.t.toFixed(1)} of ${state.duration_s.toFixed(0)} s · tick ${state.tick}` +
      (state.phase ? ` · ${state.phase}` : "") + (state.done ? " · ended" : "")
    : `finished run, ${state.duration_s.toFixed(0)} simulated s`;
  if (state.incomplete) $("clock").textContent += ` · incomplete: ${state.incomplete}`;
  setConnection(state.live && !state.done ? "live" : "finished");
}

function setConnection(what) {
  const badge = $("connection");
  badge.textContent = what;
  badge.className = `badge ${what}`;
}

function render(state) {
  last = state;
  drawHeader(state);
  drawMap(state);
  drawLatency(state);
  drawLearning(state);
  drawPhaseTable(state);
  drawServers(state);
  drawTwin(state);
  seen.updates += 1;
}

async function loadNetwork() {
  const reply = await fetch("/api/v1/dashboard/network");
  if (!reply.ok) throw new Error(`network: HTTP ${reply.status}`);
  network = await reply.json();
  roads = null;
  drawLegend(network.rsus.length);
  if (last) drawMap(last);
}

function connect() {
  const stream = new EventSource("/api/v1/dashboard/stream");
  stream.onopen = () => loadNetwork().catch(() => setConnection("reconnecting"));
  stream.onmessage = (msg) => render(JSON.parse(msg.data));
  stream.onerror = () => setConnection("reconnecting"); // EventSource reconnects by itself (the server's retry)
}

async function trigger(event) {
  event.preventDefault();
  const tdt = $("t-dt").value;
  const body = { t_dt_s: tdt ? Number(tdt) : null, scenarios: Number($("scenarios").value || 1),
                 exploit: $("exploit").checked, reason: "dashboard" };
  const out = $("trigger-result");
  out.textContent = "…";
  try {
    const reply = await fetch("/api/v1/twin/trigger", { method: "POST", headers: tokenHeaders(), body: JSON.stringify(body) });
    const answer = await reply.json();
    out.textContent = reply.ok ? `job ${answer.job_id} ${answer.state}` : refusal(reply, answer);
  } catch (err) {
    out.textContent = `no answer: ${err}`;
  }
}

// ---- what-if queries ------------------------------------------------------------------------------
const WHATIF_POLL_MS = 1000;
const WHATIF_WAIT_MS = 15 * 60 * 1000; // the page stops following a what-if after this long (the twin's deadline)

function tokenHeaders() {
  const headers = { "Content-Type": "application/json" };
  const token = $("token").value.trim();
  if (token) headers.Authorization = `Bearer ${token}`;
  return headers;
}

function refusal(reply, answer) {
  return `refused (${reply.status}): ${typeof answer.detail === "string" ? answer.detail : JSON.stringify(answer.detail)}`;
}

async function askWhatIf(event) {
  event.preventDefault();
  const out = $("whatif-result");
  const rsusOut = $("wi-rsus-out").value.split(/[\s,]+/).filter(Boolean).map(Number);
  const body = { rsus_out: rsusOut, vehicles: Number($("wi-vehicles").value || 0),
                 cycles: Number($("wi-cycles").value || 1), horizon_s: Number($("wi-horizon").value),
                 snapshot: $("wi-snapshot").value, retrain: $("wi-retrain").checked };
  out.textContent = "…";
  try {
    const reply = await fetch("/api/v1/whatif", { method: "POST", headers: tokenHeaders(), body: JSON.stringify(body) });
    const answer = await reply.json();
    if (!reply.ok) {
      out.textContent = refusal(reply, answer);
      return;
    }
    out.textContent = `${answer.whatif_id} ${answer.state}`;
    followWhatIf(answer.whatif_id, Date.now() + WHATIF_WAIT_MS);
  } catch (err) {
    out.textContent = `no answer: ${err}`;
  }
}

async function followWhatIf(id, until) {
  let view = null;
  try {
    const reply = await fetch(`/api/v1/whatif/${encodeURIComponent(id)}`);
    if (reply.ok) view = await reply.json();
  } catch (err) { /* the orchestrator restarts: asked again */ }
  if (view) {
    const share = view.work_s ? ` · ${Math.round((100 * view.progress_sim_s) / view.work_s)} %` : "";
    $("whatif-result").textContent = `${id}: ${view.state}${view.state === "running" ? share : ""}` +
      (view.error ? `: ${view.error}` : "");
    seen.whatif = { id, state: view.state, mean: view.current ? view.current.mean : null, traces: 0 };
    if (!["queued", "running"].includes(view.state)) {
      drawWhatIf(view);
      return;
    }
  }
  if (Date.now() < until) setTimeout(() => followWhatIf(id, until), WHATIF_POLL_MS);
}

function drawWhatIf(view) {
  const q = view.question;
  const outcomes = [["as they are", view.current], ["retrained in the twin", view.retrained]].filter(([, o]) => o);
  fillTable("whatif-table", outcomes.map(([who, o]) => [
    who, `${q.horizon_s} s from t = ${fmt(view.snapshot_t, 1)}`, o.tasks, fmt(o.mean, 2), fmt(o.p90, 2), fmt(o.p99, 1)]));
  const current = view.current;
  if (!current || !current.load_t_s.length) return;
  const n = current.rsu_load_cycles[0].length;
  const out = new Set(q.rsus_out);
  const traces = [...Array(n).keys()].map((j) => ({
    x: current.load_t_s.map((t) => view.snapshot_t + t), y: current.rsu_load_cycles.map((row) => row[j] / 1e9),
    name: `RSU ${j}${out.has(j) ? " (out)" : ""}`, mode: "lines",
    line: { color: hue(j, n), width: out.has(j) ? 3 : 1.2, dash: out.has(j) ? "dot" : "solid" } }));
  Plotly.react("whatif-chart", traces, { margin: { t: 10, r: 10, b: 40, l: 55 }, showlegend: false,
    xaxis: { title: { text: "simulated time (s)" } }, yaxis: { title: { text: "predicted backlog (Gcycles)" } } },
  PLOT_CONFIG);
  seen.whatif.traces = traces.length;
}

$("trigger-form").addEventListener("submit", trigger);
$("whatif-form").addEventListener("submit", askWhatIf);
connect();
