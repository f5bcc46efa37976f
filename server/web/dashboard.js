// The operators' page (index.html), loaded as a file of its own: the page's Content-Security-Policy runs no inline script.
"use strict";
// The page holds no data of its own: everything comes from the REST API with
// the operator token, which stays in this tab (sessionStorage) and is never
// put in a URL sent to the server (a #token=... fragment is read once, locally).
const $ = (sel) => document.querySelector(sel);
const params = new URLSearchParams(location.hash.slice(1));
if (params.get("token")) sessionStorage.setItem("evohil-token", params.get("token"));
let selected = params.get("run") ? Number(params.get("run")) : null;
$("#token").value = sessionStorage.getItem("evohil-token") || "";
$("#token").addEventListener("change", (e) => { sessionStorage.setItem("evohil-token", e.target.value.trim()); refresh(); });

async function api(method, path, body) {
  const response = await fetch(path, {
    method,
    headers: { "Authorization": "Bearer " + ($("#token").value.trim()), "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const text = await response.text();
  const data = text ? JSON.parse(text) : null;
  if (!response.ok) {
    const detail = data && data.detail;
    const error = new Error(`${method} ${path}: HTTP ${response.status}: ` + (typeof detail === "string" ? detail : JSON.stringify(detail)));
    error.status = response.status;
    throw error;
  }
  return data;
}

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  // on...: listeners, never handler attributes; style: an object of properties set through node.style
  // (CSSOM), which the page's CSP allows where it blocks a style attribute.
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v; else if (k === "style") Object.assign(node.style, v); else if (k.startsWith("on")) node.addEventListener(k.slice(2), v); else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return node;
}
const fmt = (x, digits = 0) => (x === null || x === undefined ? "–" : Number(x).toFixed(digits));
// A number as people read it: 758 stays 758, 3.72586 becomes 3.726, 1.2345e-8 becomes 1.234e-8.
function num(x, digits = 4) {
  if (x === null || x === undefined) return "–";
  const v = Number(x);
  if (!Number.isFinite(v)) return String(x);
  if (Number.isInteger(v) && Math.abs(v) < 1e15) return String(v);
  const a = Math.abs(v);
  if (a < 1e-3 || a >= 1e6) return v.toExponential(digits - 1).replace(/\.?0+e/, "e").replace("e+", "e");
  return String(Number(v.toPrecision(digits)));
}
// A genome in the kind's JSON form: a bit string as is, anything else as compact JSON (numbers rounded).
function genomeText(genome) {
  if (typeof genome === "string") return genome;
  return JSON.stringify(genome, (k, v) => (typeof v === "number" && Number.isFinite(v) ? Number(v.toPrecision(4)) : v));
}
function cellText(value) {
  if (value === null || value === undefined) return "–";
  if (typeof value === "number") return num(value);
  if (typeof value === "object") return genomeText(value);
  return String(value);
}
const genLimit = (run) => (run.generations === null || run.generations === undefined ? null : run.generations);

// Robot kinds (their display columns), fetched once and kept by name.
let kinds = null;
async function kindOf(name) {
  if (kinds === null || !(name in kinds)) {
    const list = await api("GET", "/api/v1/kinds");
    kinds = Object.fromEntries(list.map((k) => [k.name, k]));
    if (!(name in kinds)) kinds[name] = null;  // not asked again on every refresh
  }
  return kinds[name];
}

// A refused daemon's request is no contact: the robot shows its refusal, with the reason, until it is seen after it.
const refusedLast = (r) => Boolean(r.last_refused_at) && (!r.last_seen_at || Date.parse(r.last_refused_at) > Date.parse(r.last_seen_at));

// The fleet (GET /api/v1/robots): hardware and simulated robots, who drives each now.
function renderRobots(robots) {
  const seen = (t) => (t ? `${Math.max(0, Math.round((Date.now() - Date.parse(t)) / 1000))} s ago` : "never");
  $("#robots tbody").replaceChildren(...robots.map((r) => el("tr", { "data-robot": r.name, class: "robot" + (r.revoked_at ? " revoked" : "") + (r.name === view.robot ? " selected" : ""), onclick: () => go({ robot: r.name }) },
    el("td", {}, r.name), el("td", { class: "class-" + r.robot_class }, r.robot_class), el("td", {}, r.kind),
    el("td", refusedLast(r) ? { class: "refused", title: r.last_refusal } : {}, r.revoked_at ? "revoked" : refusedLast(r) ? `refused ${seen(r.last_refused_at)}` : seen(r.last_seen_at)),
    el("td", {}, r.session_host || "–"),
    el("td", {}, `${r.trials_done} / ${r.trials_failed} / ${r.leases_expired}`))));
}

// "rcx-1 (hardware, rcx, NQC bridge v2 …) ×3": who measured the real trials the reported best's estimate pools.
function measuredByText(measured) {
  if (!measured || !measured.length) return "measured by: no real trial yet";
  const groups = new Map();
  for (const m of measured) {
    const key = `${m.robot} (${[m.robot_class, m.backend, m.firmware].filter(Boolean).join(", ")})`;
    groups.set(key, (groups.get(key) || 0) + 1);
  }
  return "measured by: " + [...groups].map(([who, n]) => (n > 1 ? `${who} ×${n}` : who)).join("; ");
}

// The reported best in the run's unit (RunView.fitness_unit): in the header when every run listed shares one
// ("reported best (m)"), else beside each value ("3.59 m", "412 counts"); a pure number has none.
function renderRuns(runs) {
  const units = new Set(runs.map((run) => run.fitness_unit || ""));
  const shared = units.size === 1 ? [...units][0] : null;
  $("#runs-best").textContent = shared ? `reported best (${shared})` : "reported best";
  const value = (run, x) => (shared === null && run.fitness_unit ? `${num(x)} ${run.fitness_unit}` : num(x));
  const best = (run) => (!run.best ? "–" : run.best_basis === "single-trial" ? value(run, run.best.fitness)
    : `${value(run, run.best.estimate)} (${run.best.trials} trial${run.best.trials === 1 ? "" : "s"})`);
  const body = $("#runs tbody");
  body.replaceChildren(...runs.map((run) => el("tr", { class: "run" + (run.id === selected ? " selected" : ""), "data-run": run.id, onclick: () => go({ run: run.id, robot: null, gen: null, ind: null, compare: null }) },
    el("td", {}, run.id), el("td", {}, run.name || "–"), el("td", { class: "state " + run.state }, run.state),
    el("td", { title: run.generation_label }, genLimit(run) === null ? run.generation + 1 : `${run.generation + 1}/${genLimit(run)}`), el("td", {}, best(run)),
    el("td", {}, `${run.real_trials} / ${run.individuals_bred}`))));
}

// Inline SVG, no library: an element with attributes (and text), and an adder that appends to a parent.
const SVG_NS = "http://www.w3.org/2000/svg";
function svgNode(tag, attrs = {}, text) {
  const n = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) n.setAttribute(k, v);
  if (text !== undefined) n.textContent = text;
  return n;
}
const svgAdder = (parent) => (tag, attrs, text) => parent.appendChild(svgNode(tag, attrs, text));
// Horizontal grid lines with their labels at the left edge of a plot box {W, L, R}.
function yGrid(add, box, ticks, yOf, label, cls) {
  for (const t of ticks) {
    add("line", { x1: box.L, x2: box.W - box.R, y1: yOf(t), y2: yOf(t), stroke: "#eaeef2" });
    add("text", { x: box.L - 6, y: yOf(t) + 4, "text-anchor": "end", class: cls }, label(t));
  }
}
// A round step (1, 2 or 5 times a power of ten) that cuts span into about `parts` pieces.
function niceStep(span, parts) {
  const raw = Math.max(span, 1e-9) / parts, p = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5, 10].map((m) => m * p).find((s) => s >= raw) || raw;
}
function stepTicks(lo, hi, step) {
  const out = [];
  for (let v = Math.ceil(lo / step - 1e-9) * step; v <= hi + 1e-9 * step; v += step) out.push(Number(v.toPrecision(12)));
  return out;
}

// A generation every individual of which has its fitness (measured or predicted), or any once the run ended.
// (pending counts given-up individuals as settled; a paused run is still under way).
const generationComplete = (g, run) => (g.pending === undefined ? g.evaluated + g.predicted >= g.individuals : g.pending === 0) || !["running", "paused"].includes(run.state);

// Max / mean / min real fitness per generation, like the seed's Fig. 3.  A minimised
// run whose values are all > 0 and span more than two decades (CMA-ES converging)
// gets a log10 axis; anything else a linear one with round ticks.  Generations are
// numbered from 1 (RunView.generation_label).  A generation still being measured is
// drawn dashed and hollow, so a half-measured one does not look like a collapse; one
// whose individuals the surrogate predicted gets a mark above the axis.
function fitnessChart(generations, run) {
  const direction = run.direction;
  const W = 640, H = 272, L = 48, R = 12, T = 24, B = 30;  // T: a row above the plot for the axis's name
  const svg = svgNode("svg", { viewBox: `0 0 ${W} ${H}`, width: "100%", id: "fitness-chart" });
  const add = svgAdder(svg);
  const done = generations.filter((g) => g.max !== null);
  if (!done.length) { add("text", { x: L, y: H / 2 }, "no measured generation yet"); return svg; }
  const values = done.flatMap((g) => [g.max, g.mean, g.min]).filter((v) => v !== null && Number.isFinite(v));
  const vmin = Math.min(...values), vmax = Math.max(...values);
  const log = direction === "minimize" && vmin > 0 && vmax / vmin > 100;
  svg.setAttribute("data-scale", log ? "log" : "linear");
  let lo, hi, ticks, label;
  if (log) {
    lo = Math.floor(Math.log10(vmin)); hi = Math.ceil(Math.log10(vmax));
    const step = Math.max(1, Math.ceil((hi - lo) / 6));
    ticks = []; for (let e = lo; e <= hi; e += step) ticks.push(e);
    label = (e) => (e >= -2 && e <= 3 ? String(10 ** e >= 1 ? 10 ** e : Number((10 ** e).toPrecision(1))) : `1e${e}`);
  } else {
    const low = Math.min(0, vmin), high = vmax > low ? vmax : low + 1;
    const step = niceStep(high - low, 4);
    lo = Math.floor(low / step + 1e-9) * step; hi = Math.ceil(high / step - 1e-9) * step;  // 0 stays 0, 600 stays 600
    ticks = stepTicks(lo, hi, step);
    label = (v) => num(v);
  }
  const scale = (v) => (log ? Math.log10(v) : v);
  const gens = Math.max(1, generations.length - 1);
  const x = (g) => L + (W - L - R) * (gens ? g / gens : 0), y = (v) => T + (H - T - B) * (1 - (scale(v) - lo) / (hi - lo));
  const yt = (t) => T + (H - T - B) * (1 - (t - lo) / (hi - lo));
  yGrid(add, { W, L, R }, ticks, yt, label, "tick");
  // The axis says what is measured, in the kind's unit (issue 28: "14" for metres, with no unit anywhere).
  const unit = run.fitness_unit ? ` (${run.fitness_unit})` : "";
  add("text", { x: L + 4, y: T - 10, "text-anchor": "start", class: "axis-label", id: "fitness-axis" }, `fitness${unit}${log ? ", log scale" : ""}`);
  const every = generations.length <= 25 ? 1 : niceStep(generations.length, 10);
  for (const g of generations) if ((g.generation + 1) % every === 0 || g.generation === 0) add("text", { x: x(g.generation), y: H - 10, "text-anchor": "middle" }, g.generation + 1);
  add("text", { x: L - 14, y: H - 10, "text-anchor": "end" }, "gen");
  const partial = done.filter((g) => !generationComplete(g, run)).map((g) => g.generation);
  if (partial.length) svg.setAttribute("data-partial", partial.map((g) => g + 1).join(","));
  for (const [key, colour] of [["min", "var(--min)"], ["mean", "var(--mean)"], ["max", "var(--max)"]]) {
    const points = done.filter((g) => g[key] !== null);
    const xy = (g) => `${x(g.generation).toFixed(1)},${y(g[key]).toFixed(1)}`;
    // Solid between measured generations both whole; dashed beneath, through every one, shows where a partial one sits.
    if (partial.length) add("polyline", { class: "partial-" + key, fill: "none", stroke: colour, "stroke-width": 1.5, "stroke-dasharray": "4 3", points: points.map(xy).join(" ") });
    const pieces = [[]];
    for (const g of points) {
      if (partial.includes(g.generation)) { if (pieces[pieces.length - 1].length) pieces.push([]); } else pieces[pieces.length - 1].push(g);
    }
    pieces.filter((p) => p.length).forEach((piece, i) => add("polyline", { class: "series-" + key + (i ? " series-more" : ""), fill: "none", stroke: colour, "stroke-width": 2, points: piece.map(xy).join(" ") }));
    if (!pieces.some((p) => p.length)) add("polyline", { class: "series-" + key, fill: "none", stroke: colour, "stroke-width": 2, points: "" });
    // dots too, so a generation that is the only one measured so far still shows; hollow while partial
    for (const g of points) {
      const hollow = partial.includes(g.generation);
      add("circle", { cx: x(g.generation).toFixed(1), cy: y(g[key]).toFixed(1), r: hollow ? 3 : 2.5, fill: hollow ? "#fff" : colour, stroke: colour });
    }
  }
  for (const g of generations.filter((g) => g.predicted > 0)) {
    const mark = add("path", { class: "mark-predicted", d: `M${x(g.generation).toFixed(1)},${H - B - 2} l-4,-7 h8 z`, fill: "var(--surrogate)" });
    mark.appendChild(svgNode("title", {}, `generation ${g.generation + 1}: ${g.predicted} of ${g.individuals} predicted by the surrogate`));
  }
  if (partial.length) {  // one note for all of them, at the top right: being measured, and how far each is
    const text = partial.map((gen) => { const g = generations.find((v) => v.generation === gen); return `generation ${gen + 1}: ${g.individuals - g.pending} of ${g.individuals} so far`; }).join("; ");
    add("text", { class: "partial-note", x: W - R - 4, y: T + 10, "text-anchor": "end" }, text);
  }
  return svg;
}

// The best individual's decoded rows, in the columns its kind names (display_columns).
function decodedTable(individual, kind) {
  const rows = individual.decoded || [];
  const columns = kind && kind.display_columns && kind.display_columns.length
    ? kind.display_columns
    : [...new Set(rows.flatMap((row) => Object.keys(row)))].map((key) => ({ key, label: key }));
  return el("table", { id: "best-table" },
    el("thead", {}, el("tr", {}, ...columns.map((c) => el("th", {}, c.label)))),
    el("tbody", {}, ...rows.map((row) => el("tr", {}, ...columns.map((c) => el("td", {}, cellText(row[c.key])))))));
}

// What each robot is doing now: its trial, attempt and last heartbeated progress.
function inFlightTable(inFlight) {
  if (!inFlight.length) return el("p", { class: "muted", id: "in-flight" }, "on robots now: none");
  const ago = (t) => (t ? `${Math.max(0, Math.round((Date.now() - Date.parse(t)) / 1000))} s ago` : "no heartbeat yet");
  return el("table", { id: "in-flight" },
    el("thead", {}, el("tr", {}, ...["robot", "trial", "gen", "attempt", "progress", "", "reported", "heartbeat"].map((h) => el("th", {}, h)))),
    el("tbody", {}, ...inFlight.map((t) => {
      const waiting = (t.progress || {}).awaiting_placement === true, mark = t.start_mark ?? undefined;  // the server's, for any daemon
      const extra = Object.entries(t.progress || {}).filter(([k]) => k !== "elapsed_s" && k !== "awaiting_placement" && k !== "mark").map(([k, v]) => `${k.replace(/_/g, " ")} ${v}`).join(", ");
      // Start-pose policy operator: the daemon waits for someone to put the robot in place and say so here.
      const placed = waiting ? el("button", { class: "placed", "data-robot": t.robot, onclick: async () => {
        try { await api("POST", `/api/v1/robots/${encodeURIComponent(t.robot)}/placed`, { lease_id: t.lease_id }); refresh(); } catch (e) { $("#error").textContent = e.message; } } }, "robot placed") : null;
      const bar = el("progress", { max: t.trial_seconds });
      const digits = t.trial_seconds < 10 ? 1 : 0;  // a 1 s trial half done is 0.5/1.0 s, not 1/1 s
      bar.value = t.elapsed_s === null ? 0 : Math.min(t.elapsed_s, t.trial_seconds);  // no value would draw a busy, part-filled bar
      return el("tr", { "data-lease": t.lease_id },
        el("td", {}, t.robot), el("td", {}, t.trial_id), el("td", {}, t.generation + 1), el("td", {}, t.attempt), el("td", {}, bar),
        el("td", {}, t.elapsed_s === null ? "–" : `${fmt(t.elapsed_s, digits)}/${fmt(t.trial_seconds, digits)} s`),
        el("td", {}, ...(waiting ? [mark === undefined ? "waiting to be placed " : el("span", { class: "place-on-mark" }, `waiting to be placed on mark ${mark} `), placed] : [extra || "–"])),
        el("td", { class: "muted" }, ago(t.last_heartbeat_at)));
    })));
}

// How the reported best was chosen (RunView.best_basis), in the experimenter's words.
const BASIS = { "single-trial": "its luckiest single trial (noise off)", estimate: "the best estimate", race: "the racing finale's survivor" };

// "estimate 690 over 6 real trials (mean 702, 95 %: 641 to 763, ...)": what a genome is believed to be worth, and how sure that is.
function estimateText(b) {
  const spread = b.interval_95 ? `, 95 %: ${num(b.interval_95[0])} to ${num(b.interval_95[1])}` : "";  // the page comes with its server: it has interval_95
  return `estimate ${num(b.estimate)} over ${b.trials} real trial${b.trials === 1 ? "" : "s"} (mean ${num(b.mean)}${spread}, best single trial ${num(b.fitness)})`;
}

function luckiestNote(run) {
  const lucky = run.best_single_trial;
  if (!lucky || !run.best || lucky.genome === run.best.genome || JSON.stringify(lucky.genome) === JSON.stringify(run.best.genome)) return el("span");
  return el("p", { class: "muted", id: "luckiest" }, `The luckiest single trial, ${num(lucky.fitness)}, was another genome (individual ${lucky.individual_id}): ${estimateText(lucky)}.`);
}

// Robot time against the run's real-trial budget, and the racing finale once it runs.
function budgetBar(run) {
  if (!run.max_real_trials) return el("span");
  const used = run.budget_used ?? run.real_trials;  // the operator's re-measurements are on top of the budget (an older server has no budget_used)
  const share = Math.min(1, used / run.max_real_trials);
  const race = run.race ? `; racing finale ${run.race.phase}, round ${run.race.round + 1} of ${run.race.rounds}, ${run.race.survivors.length} genome(s) left` : "";
  const extra = run.remeasurements && run.remeasurements.done ? `, and ${run.remeasurements.done} re-measurement${run.remeasurements.done === 1 ? "" : "s"} you asked for on top` : "";
  return el("p", { id: "budget" }, `real-trial budget: ${used} of ${run.max_real_trials}${extra}${race} `,
    el("progress", { max: String(run.max_real_trials), value: String(Math.min(used, run.max_real_trials)), title: `${Math.round(share * 100)} %` }));
}

// ---- FSM runs (biped-walk, biped-balance): the best FSM as a graph like the seed's Fig. 5,
// its size over evaluations, and the best trial's replay.  Nothing here runs for other kinds.

// A transition's label is "priority: condition", e.g. "1: z6 < 0.12 rad" (the constant to 3 decimals, trailing zeros dropped,
// in the variable's unit when the kind names one).
const withUnit = (text, unit) => (unit ? `${text} ${unit}` : text);
const conditionText = (t) => withUnit(`${t.variable} ${t.op} ${String(Number(Number(t.constant).toFixed(3)))}`, t.unit);
// The edge's tooltip: the condition to 4 significant digits, and what its variable is (FsmTransitionView.variable_meaning).
const conditionTitle = (s, t, priority) => `state ${s.number} → ${t.target} when ${withUnit(`${t.variable} ${t.op} ${num(t.constant)}`, t.unit)} (priority ${priority})`
  + (t.variable_meaning ? `; ${t.variable}: ${t.variable_meaning}${t.unit ? `, in ${t.unit}` : ""}` : "");
const PRIORITY_COLOURS = ["#1f6feb", "#8250df", "#bf3989", "#9a6700", "#57606a"];

// States on a circle (state 1 on top, then clockwise), transitions as curved arrows, self-loops as loops outward.
function fsmGraph(fsm, individualId) {
  const states = Array.isArray(fsm.states) ? fsm.states : [];
  const n = states.length;
  const R = n <= 1 ? 0 : n === 2 ? 110 : n <= 6 ? 150 : n <= 12 ? 190 : 220;
  const node = 16, cx = 0, cy = 0;
  const svg = svgNode("svg", { width: "100%", id: "fsm-graph", "data-individual": individualId, "data-states": n });
  // the viewBox is what is drawn, found as it is drawn: nodes, curves' control points, labels (at ~6.3 px a character)
  const extent = { x0: -node, x1: node, y0: -node, y1: node };
  const cover = (p, rx = 0, ry = rx) => { extent.x0 = Math.min(extent.x0, p.x - rx); extent.x1 = Math.max(extent.x1, p.x + rx); extent.y0 = Math.min(extent.y0, p.y - ry); extent.y1 = Math.max(extent.y1, p.y + ry); };
  const coverText = (p, text, anchor) => { const w = 6.3 * text.length, left = anchor === "start" ? 0 : anchor === "end" ? w : w / 2; cover({ x: p.x - left, y: p.y - 11 }); cover({ x: p.x - left + w, y: p.y + 3 }); };
  const add = svgAdder(svg);
  const defs = add("defs", {});
  PRIORITY_COLOURS.forEach((c, i) => {
    const marker = defs.appendChild(svgNode("marker", { id: `fsm-arrow-${i}`, viewBox: "0 0 10 10", refX: 9, refY: 5, markerWidth: 7, markerHeight: 7, orient: "auto-start-reverse" }));
    marker.appendChild(svgNode("path", { d: "M0,0 L10,5 L0,10 z", fill: c }));
  });
  const angle = (k) => -Math.PI / 2 + (2 * Math.PI * k) / Math.max(n, 1);
  const pos = states.map((_, k) => ({ x: cx + R * Math.cos(angle(k)), y: cy + R * Math.sin(angle(k)) }));
  const out = states.map((_, k) => (n <= 1 ? { x: 0, y: -1 } : { x: Math.cos(angle(k)), y: Math.sin(angle(k)) }));
  const rot = (v, a) => ({ x: v.x * Math.cos(a) - v.y * Math.sin(a), y: v.x * Math.sin(a) + v.y * Math.cos(a) });
  const at = (p, v, d) => ({ x: p.x + v.x * d, y: p.y + v.y * d });
  const xy = (p) => `${p.x.toFixed(1)},${p.y.toFixed(1)}`;
  const toward = (p, q, d) => { const len = Math.hypot(q.x - p.x, q.y - p.y) || 1; return at(p, { x: (q.x - p.x) / len, y: (q.y - p.y) / len }, d); };
  const index = new Map(states.map((s, k) => [Number(s.number), k]));
  const parallel = new Map();
  const edges = add("g", { class: "fsm-edges" });
  for (const s of states) {
    for (const [j, t] of (Array.isArray(s.transitions) ? s.transitions : []).entries()) {
      const a = index.get(Number(s.number)), b = index.get(Number(t.target));
      if (a === undefined || b === undefined) continue;  // the server checks targets; nothing to draw to
      const priority = t.priority === undefined ? j + 1 : t.priority;
      const pair = `${a}>${b}`, k = parallel.get(pair) || 0;
      parallel.set(pair, k + 1);
      const colour = Math.min(priority, PRIORITY_COLOURS.length) - 1;
      const g = edges.appendChild(svgNode("g", { class: "fsm-edge" + (a === b ? " fsm-loop" : ""), "data-from": s.number, "data-to": t.target, "data-priority": priority }));
      g.appendChild(svgNode("title", {}, conditionTitle(s, t, priority)));
      let d, label, anchor = "middle";
      if (a === b) {
        const u = out[a], size = 46 + 18 * k;
        const start = at(pos[a], rot(u, -0.45), node), end = at(pos[a], rot(u, 0.45), node + 1);
        const c1 = at(pos[a], rot(u, -0.75), size * 1.25), c2 = at(pos[a], rot(u, 0.75), size * 1.25);
        d = `M${xy(start)} C${xy(c1)} ${xy(c2)} ${xy(end)}`;
        cover(c1); cover(c2);
        label = at(pos[a], u, size * 0.95 + 8);
        anchor = u.x > 0.35 ? "start" : u.x < -0.35 ? "end" : "middle";
      } else {
        const A = pos[a], B = pos[b], len = Math.hypot(B.x - A.x, B.y - A.y) || 1;
        const normal = { x: -(B.y - A.y) / len, y: (B.x - A.x) / len };  // the same side for every a->b, the other for b->a
        const C = at({ x: (A.x + B.x) / 2, y: (A.y + B.y) / 2 }, normal, 22 + 22 * k);
        const start = toward(A, C, node), end = toward(B, C, node + 1);
        d = `M${xy(start)} Q${xy(C)} ${xy(end)}`;
        cover(C);
        label = { x: 0.25 * start.x + 0.5 * C.x + 0.25 * end.x, y: 0.25 * start.y + 0.5 * C.y + 0.25 * end.y };
      }
      g.appendChild(svgNode("path", { class: "fsm-edge-path", d, fill: "none", stroke: PRIORITY_COLOURS[colour], "stroke-width": priority === 1 ? 1.8 : 1.3, "marker-end": `url(#fsm-arrow-${colour})` }));
      const text = `${priority}: ${conditionText(t)}`;
      g.appendChild(svgNode("text", { class: "fsm-edge-label", x: label.x.toFixed(1), y: (label.y + 4).toFixed(1), "text-anchor": anchor, fill: PRIORITY_COLOURS[colour] }, text));
      coverText({ x: label.x, y: label.y + 4 }, text, anchor);
    }
  }
  if (n) {  // the start: an arrow from nowhere into state 1
    const v = rot(out[0], -1.15), tail = at(pos[0], v, node + 36);
    add("path", { class: "fsm-start-arrow", d: `M${xy(tail)} L${xy(at(pos[0], v, node + 2))}`, stroke: "var(--accent)", "stroke-width": 2, "marker-end": "url(#fsm-arrow-0)" });
    add("text", { x: tail.x.toFixed(1), y: (tail.y - 4).toFixed(1), "text-anchor": "end" }, "start");
    cover(tail); coverText({ x: tail.x, y: tail.y - 4 }, "start", "end");
  }
  states.forEach((s, k) => {
    const unreachable = s.reachable === false;  // dead code: drawn dashed and grey (an older server sends no flag)
    const g = add("g", { class: "fsm-state" + (k === 0 ? " fsm-start" : "") + (unreachable ? " fsm-unreachable" : ""), "data-state": s.number, id: `fsm-state-${s.number}` });
    const refNames = Object.keys(s.variables || {}).filter((name) => name.startsWith("phi_ref_"));
    const refs = refNames.map((name) => `${name.slice(8)} ${s.variables[name] >= 0 ? "+" : ""}${Number(s.variables[name]).toFixed(2)}`);
    const refUnit = refNames.length ? (fsm.variable_units || {})[refNames[0]] : "";
    g.appendChild(svgNode("title", {}, `state ${s.number}${k === 0 ? " (start)" : ""}${unreachable ? " (unreachable from state 1: never entered)" : ""}` + (refs.length ? ` — phi_ref${refUnit ? ` (${refUnit})` : ""}: ${refs.join(", ")}` : "")));
    g.appendChild(svgNode("circle", { cx: pos[k].x.toFixed(1), cy: pos[k].y.toFixed(1), r: node }));
    cover(pos[k], node + 2);
    g.appendChild(svgNode("text", { x: pos[k].x.toFixed(1), y: (pos[k].y + 4.5).toFixed(1), "text-anchor": "middle" }, s.number));
  });
  const margin = 6, w = extent.x1 - extent.x0 + 2 * margin, h = extent.y1 - extent.y0 + 2 * margin;
  svg.setAttribute("viewBox", `${(extent.x0 - margin).toFixed(1)} ${(extent.y0 - margin).toFixed(1)} ${w.toFixed(1)} ${h.toFixed(1)}`);
  svg.style.maxWidth = `${Math.round(Math.min(540, Math.max(260, w)))}px`;
  return svg;
}

// The state count of every candidate (dots) and of the best FSM measured so far (a step line), over evaluations.
function structureChart(points) {
  const W = 640, H = 200, L = 48, R = 12, T = 12, B = 30, box = { W, L, R };
  const svg = svgNode("svg", { viewBox: `0 0 ${W} ${H}`, width: "100%", id: "fsm-structure-chart" });
  const add = svgAdder(svg);
  const numbers = points.map((p) => p.number);
  const n0 = Math.min(...numbers), n1 = Math.max(...numbers) > n0 ? Math.max(...numbers) : n0 + 1;
  const top = Math.max(1, ...points.map((p) => Math.max(p.states, p.best_states || 0)));
  const step = Math.max(1, niceStep(top, 4)), hi = Math.ceil(top / step) * step;
  const x = (v) => L + (W - L - R) * (v - n0) / (n1 - n0), y = (v) => T + (H - T - B) * (1 - v / hi);
  yGrid(add, box, stepTicks(0, hi, step), y, String, "fsm-tick");
  for (const v of stepTicks(n0, n1, Math.max(1, niceStep(n1 - n0, 8)))) add("text", { x: x(v), y: H - 10, "text-anchor": "middle" }, v);
  add("text", { x: L - 14, y: H - 10, "text-anchor": "end" }, "eval");
  add("text", { x: L + 4, y: T + 10 }, "states");
  for (const p of points) {
    const dot = add("circle", {
      class: "fsm-candidate", cx: x(p.number).toFixed(1), cy: y(p.states).toFixed(1), r: 3, "fill-opacity": 0.55,
      fill: p.fitness === null ? "none" : "var(--accent)", stroke: "var(--accent)", "data-number": p.number, "data-states": p.states, "data-transitions": p.transitions,
    });
    dot.appendChild(svgNode("title", {}, `candidate ${p.number}: ${p.states} states, ${p.transitions} transitions, fitness ${p.fitness === null ? "not measured" : num(p.fitness)}`));
  }
  const step_ = [];
  let previous = null;
  for (const p of points) {
    if (p.best_states === null || p.best_states === undefined) continue;
    if (previous !== null && previous !== p.best_states) step_.push(`${x(p.number).toFixed(1)},${y(previous).toFixed(1)}`);
    step_.push(`${x(p.number).toFixed(1)},${y(p.best_states).toFixed(1)}`);
    previous = p.best_states;
  }
  if (step_.length) add("polyline", { class: "fsm-best-states", fill: "none", stroke: "var(--mean)", "stroke-width": 2, points: step_.join(" ") });
  return svg;
}

// The replay of the best trial: link angles over time, and a stick figure with play/pause and a time slider.
const LINK_ORDER = ["torso", "thigh_1", "shank_1", "thigh_2", "shank_2"];
const LINK_COLOURS = { torso: "#1d232b", thigh_1: "#1f6feb", shank_1: "#54aeff", thigh_2: "#e36209", shank_2: "#ffa657" };
const EXTRA_COLOURS = ["#8250df", "#1a7f37", "#bf3989", "#57606a"];
const DEFAULT_LENGTHS_M = { thigh: 0.3675, shank: 0.4275, torso: 0.705 };  // robot_kinds/biped.py's 1.5 m biped
const finiteOrNull = (list, n) => Array.from({ length: n }, (_, i) => (list[i] === null || list[i] === "" || !Number.isFinite(Number(list[i])) ? null : Number(list[i])));

function replayWidget(replay) {
  const data = replay.replay && typeof replay.replay === "object" ? replay.replay : {};
  const angles = data.angles && typeof data.angles === "object" && !Array.isArray(data.angles) ? data.angles : {};
  const links = [...LINK_ORDER, ...Object.keys(angles).filter((k) => !LINK_ORDER.includes(k))].filter((k) => Array.isArray(angles[k]));
  const rawT = Array.isArray(data.t) ? data.t : [];
  const n = links.length ? Math.min(rawT.length, ...links.map((k) => angles[k].length)) : 0;
  const info = el("span", { class: "muted", id: "replay-info" }, ` — trial ${replay.trial_id} of individual ${replay.individual_id}, fitness ${num(replay.fitness)}` + (n ? `, ${n} frames` : ""));
  if (!n) return { info, node: el("p", { class: "muted", id: "replay-empty" }, "the replay holds no link angles over time"), stop() {}, highlight() {} };
  const t = [];
  for (let i = 0; i < n; i++) { const v = Number(rawT[i]); t.push(rawT[i] !== null && Number.isFinite(v) ? v : i ? t[i - 1] : 0); }
  const series = Object.fromEntries(links.map((k) => [k, finiteOrNull(angles[k], n)]));
  const optional = (key) => (Array.isArray(data[key]) && data[key].length >= n ? finiteOrNull(data[key], n) : null);
  const hipX = optional("hip_x"), hipZ = optional("hip_z"), state = optional("state");
  const lengths = { ...DEFAULT_LENGTHS_M };
  if (data.lengths_m && typeof data.lengths_m === "object") for (const k of Object.keys(lengths)) if (Number(data.lengths_m[k]) > 0) lengths[k] = Number(data.lengths_m[k]);
  const colour = (k) => LINK_COLOURS[k] || EXTRA_COLOURS[links.indexOf(k) % EXTRA_COLOURS.length];

  // angles over time
  const W = 560, H = 220, L = 44, R = 10, T = 22, B = 28, box = { W, L, R };
  const chart = svgNode("svg", { viewBox: `0 0 ${W} ${H}`, width: "100%", id: "replay-chart" });
  const add = svgAdder(chart);
  const values = links.flatMap((k) => series[k]).filter((v) => v !== null);
  let lo = values.length ? Math.min(...values) : -1, hi = values.length ? Math.max(...values) : 1;
  if (hi - lo < 0.1) { lo -= 0.05; hi += 0.05; }
  const ystep = niceStep(hi - lo, 4);
  lo = Math.floor(lo / ystep) * ystep; hi = Math.ceil(hi / ystep) * ystep;
  const t0 = t[0], t1 = t[n - 1] > t0 ? t[n - 1] : t0 + 1;
  const x = (v) => L + (W - L - R) * (v - t0) / (t1 - t0), y = (v) => T + (H - T - B) * (1 - (v - lo) / (hi - lo));
  yGrid(add, box, stepTicks(lo, hi, ystep), y, (v) => num(v, 3), "replay-tick");
  for (const v of stepTicks(t0, t1, niceStep(t1 - t0, 6))) add("text", { x: x(v).toFixed(1), y: H - 10, "text-anchor": "middle" }, num(v, 3));
  add("text", { x: L - 14, y: H - 10, "text-anchor": "end" }, "t (s)");
  add("text", { x: L - 6, y: 11 }, "link angle (rad)");
  for (const p of Array.isArray(data.pushes) ? data.pushes : []) {
    const tp = Number(p && p.t_s);
    if (Number.isFinite(tp) && tp >= t0 && tp <= t1) add("line", { class: "replay-push", x1: x(tp), x2: x(tp), y1: T, y2: H - B, stroke: "var(--min)", "stroke-dasharray": "3 3" });
  }
  const stride = Math.max(1, Math.ceil(n / 1500)), frames = [];  // at most ~1500 points a line
  for (let i = 0; i < n; i += stride) frames.push(i);
  if (frames[frames.length - 1] !== n - 1) frames.push(n - 1);
  for (const k of links) {
    let d = "", pen = false;
    for (const i of frames) {
      const v = series[k][i];
      if (v === null) { pen = false; continue; }
      d += `${pen ? "L" : "M"}${x(t[i]).toFixed(1)},${y(v).toFixed(1)}`;
      pen = true;
    }
    add("path", { class: "replay-line", "data-link": k, d: d || "M0,0", fill: "none", stroke: colour(k), "stroke-width": 1.6 });
  }
  const cursor = add("line", { id: "replay-cursor", x1: x(t0), x2: x(t0), y1: T, y2: H - B, stroke: "var(--bad)", "stroke-width": 1 });
  const legend = el("div", { class: "legend", id: "replay-legend" }, ...links.map((k) => el("span", { "data-link": k }, el("i", { style: { background: colour(k) } }), k)));

  // the stick figure, seen from the robot's left: x forward (to the right), z up; the view follows the hip
  const FW = 300, FH = 265, GROUND = 242, S = 140, MID = FW / 2;
  const figure = svgNode("svg", { viewBox: `0 0 ${FW} ${FH}`, width: "100%", id: "biped-figure" });
  const fig = svgAdder(figure);
  fig("line", { class: "biped-ground", x1: 0, x2: FW, y1: GROUND, y2: GROUND, stroke: "var(--muted)", "stroke-width": 1.5 });
  const ticks = fig("g", { class: "biped-ticks" });
  const bones = {};
  for (const k of ["thigh_2", "shank_2", "torso", "thigh_1", "shank_1"]) {  // leg 2 behind, leg 1 in front
    if (series[k]) bones[k] = fig("line", { class: "biped-link", "data-link": k, stroke: colour(k), "stroke-width": k === "torso" ? 7 : 5, "stroke-linecap": "round" });
  }
  const head = series.torso ? fig("circle", { class: "biped-head", r: 10, fill: "#fff", stroke: colour("torso"), "stroke-width": 2 }) : null;
  const hipDot = fig("circle", { class: "biped-hip", r: 3.5, fill: "var(--fg)" });
  const angleAt = (k, i) => (series[k] ? series[k][i] : null);
  function pose(i) {
    const down = (phi, len) => ({ x: len * Math.sin(phi || 0), z: -len * Math.cos(phi || 0) });
    const hx = hipX && hipX[i] !== null ? hipX[i] : 0;
    // without hip_z, the lower foot stands on the ground
    const reach = [1, 2].map((leg) => down(angleAt(`thigh_${leg}`, i), lengths.thigh).z + down(angleAt(`shank_${leg}`, i), lengths.shank).z);
    const hz = hipZ && hipZ[i] !== null ? hipZ[i] : -Math.min(...reach);
    const X = (wx) => MID + (wx - hx) * S, Z = (wz) => GROUND - wz * S;
    const put = (line, a, b) => { line.setAttribute("x1", X(a.x).toFixed(1)); line.setAttribute("y1", Z(a.z).toFixed(1)); line.setAttribute("x2", X(b.x).toFixed(1)); line.setAttribute("y2", Z(b.z).toFixed(1)); };
    const hip = { x: hx, z: hz };
    for (const leg of [1, 2]) {
      const knee = { x: hip.x + down(angleAt(`thigh_${leg}`, i), lengths.thigh).x, z: hip.z + down(angleAt(`thigh_${leg}`, i), lengths.thigh).z };
      const foot = { x: knee.x + down(angleAt(`shank_${leg}`, i), lengths.shank).x, z: knee.z + down(angleAt(`shank_${leg}`, i), lengths.shank).z };
      for (const [k, a, b] of [[`thigh_${leg}`, hip, knee], [`shank_${leg}`, knee, foot]]) {
        if (!bones[k]) continue;
        put(bones[k], a, b);
        bones[k].setAttribute("visibility", angleAt(k, i) === null ? "hidden" : "visible");
      }
    }
    if (bones.torso) {
      const theta = angleAt("torso", i) || 0;  // from the upward vertical, positive leans back (towards -x)
      const top = { x: hip.x - lengths.torso * Math.sin(theta), z: hip.z + lengths.torso * Math.cos(theta) };
      const neck = { x: hip.x - (lengths.torso - 0.1) * Math.sin(theta), z: hip.z + (lengths.torso - 0.1) * Math.cos(theta) };
      put(bones.torso, hip, neck);
      head.setAttribute("cx", X(top.x).toFixed(1)); head.setAttribute("cy", Z(top.z).toFixed(1));
      bones.torso.setAttribute("visibility", angleAt("torso", i) === null ? "hidden" : "visible");
    }
    hipDot.setAttribute("cx", X(hx).toFixed(1)); hipDot.setAttribute("cy", Z(hz).toFixed(1));
    const marks = [];
    for (let m = Math.ceil((hx - MID / S) * 2) / 2; m <= hx + MID / S; m += 0.5) {
      marks.push(svgNode("line", { x1: X(m).toFixed(1), x2: X(m).toFixed(1), y1: GROUND, y2: GROUND + (Number.isInteger(m) ? 8 : 4), stroke: "var(--muted)" }));
      if (Number.isInteger(m) && X(m) > 16 && X(m) < FW - 16) marks.push(svgNode("text", { x: X(m).toFixed(1), y: GROUND + 17, "text-anchor": "middle" }, `${m} m`));
    }
    ticks.replaceChildren(...marks);
  }

  const slider = el("input", { type: "range", id: "replay-slider", min: 0, max: n - 1, step: 1, value: 0 });
  const clock = el("span", { id: "replay-time" });
  let frame = 0, timer = null, wall0 = 0, from0 = 0;
  function highlight() {  // the active state in the graph, when the graph is of the replayed individual
    const graph = document.getElementById("fsm-graph");
    if (!graph || !state) return;
    const same = graph.getAttribute("data-individual") === String(replay.individual_id);
    for (const g of graph.querySelectorAll(".fsm-state")) g.classList.toggle("fsm-active", same && Number(g.getAttribute("data-state")) === state[frame]);
  }
  function show(i) {
    frame = Math.max(0, Math.min(n - 1, i));
    slider.value = frame;
    cursor.setAttribute("x1", x(t[frame]).toFixed(1)); cursor.setAttribute("x2", x(t[frame]).toFixed(1));
    clock.textContent = `t = ${t[frame].toFixed(2)} s` + (state && state[frame] !== null ? `, state ${state[frame]}` : "") + (hipX && hipX[frame] !== null ? `, hip at x = ${hipX[frame].toFixed(2)} m` : "");
    pose(frame);
    highlight();
  }
  const button = el("button", { id: "replay-play", type: "button", "data-playing": "false" }, "▶ play");
  function pause() {
    if (timer !== null) clearInterval(timer);
    timer = null;
    button.textContent = "▶ play"; button.setAttribute("data-playing", "false");
  }
  function tick() {
    if (!button.isConnected) return pause();  // another run was selected
    const target = from0 + (performance.now() - wall0) / 1000;
    let i = frame;
    while (i < n - 1 && t[i + 1] <= target) i++;
    show(i);
    if (i >= n - 1) pause();
  }
  function play() {
    if (frame >= n - 1) show(0);
    wall0 = performance.now(); from0 = t[frame];
    timer = setInterval(tick, 40);
    button.textContent = "❚❚ pause"; button.setAttribute("data-playing", "true");
  }
  button.addEventListener("click", () => (timer === null ? play() : pause()));
  slider.addEventListener("input", () => { show(Number(slider.value)); wall0 = performance.now(); from0 = t[frame]; });
  show(0);
  const node = el("div", {}, legend,
    el("div", { class: "replay-row" }, chart, el("div", {}, figure, el("p", {}, button, " ", clock), slider)));
  return { info, node, stop: pause, highlight };
}

// What the FSM sections were built from, so the 2 s refresh neither refetches fsm-structure and
// the replay nor rebuilds them (stopping a replay that plays) while the run has no new trial.
const fsmCache = { run: null, key: null, structure: null, replay: null, graph: null, graphOf: null };
function resetFsmCache(runId) {
  if (fsmCache.replay) fsmCache.replay.stop();
  Object.assign(fsmCache, { run: runId, key: null, structure: null, replay: null, graph: null, graphOf: null });
}
const fsmBlock = (id, title, ...children) => el("div", { class: "fsm-block", id }, el("h3", {}, ...[].concat(title)), ...children);

async function fsmSections(run, best) {
  if (fsmCache.run !== run.id) resetFsmCache(run.id);
  const key = `${run.real_trials}/${run.individuals_bred}`;
  if (fsmCache.key !== key) {
    const [structure, replay] = await Promise.all([
      api("GET", `/api/v1/runs/${run.id}/fsm-structure`).catch((e) => e),
      api("GET", `/api/v1/runs/${run.id}/replay`).catch((e) => (e.status === 404 ? null : e)),
    ]);
    if (fsmCache.run !== run.id) resetFsmCache(run.id);  // another run was selected meanwhile
    fsmCache.key = structure instanceof Error || replay instanceof Error ? null : key;  // a failure is asked again next time
    if (structure instanceof Error) fsmCache.structure = fsmBlock("fsm-structure-section", "FSM size over evaluations", el("p", { class: "error" }, structure.message));
    else if (Array.isArray(structure) && structure.length) {
      fsmCache.structure = fsmBlock("fsm-structure-section", "FSM size over evaluations",
        el("div", { class: "legend" }, el("span", {}, el("i", { class: "swatch-candidates" }), "states of each candidate"),
          el("span", {}, el("i", { class: "swatch-best-fsm" }), "states of the best FSM so far")),
        structureChart(structure));
    } else fsmCache.structure = null;
    const old = fsmCache.replay;
    if (replay instanceof Error) {
      if (!old || old.trial === undefined) fsmCache.replay = { trial: undefined, node: fsmBlock("replay-section", "Replay of the best trial", el("p", { class: "error" }, replay.message)), stop() {}, highlight() {} };
    } else if (replay === null) {
      if (old) old.stop();
      fsmCache.replay = { trial: null, node: fsmBlock("replay-section", "Replay of the best trial", el("p", { class: "muted", id: "replay-none" }, "no replay recorded yet")), stop() {}, highlight() {} };
    } else if (!old || old.trial !== replay.trial_id) {
      if (old) old.stop();
      const widget = replayWidget(replay);
      fsmCache.replay = { ...widget, trial: replay.trial_id, node: fsmBlock("replay-section", ["Replay of the best trial", widget.info], widget.node) };
    }
  }
  if (fsmCache.graphOf !== best.id) {
    const fsm = best.fsm;
    const count = (fsm.states || []).length, dead = (fsm.states || []).filter((s) => s.reachable === false).length;
    fsmCache.graph = fsmBlock("fsm-graph-section", `Best FSM: ${count} states` + (dead ? ` (${count - dead} reachable from state 1, ${dead} unreachable)` : "") + `, ${fsm.transitions} transitions`,
      el("p", { class: "muted", id: "fsm-graph-note" }, "edges: priority: condition; a state checks priority 1 first and stays if none holds"
        + (dead ? "; dashed grey states can never be entered: no chain of transitions leads to them from state 1" : "")),
      fsmGraph(fsm, best.id),
      // what the conditions compare, as the kind says it (FsmView.condition_legend; an older server sends none)
      ...(fsm.condition_legend ? [el("p", { class: "muted", id: "fsm-legend" }, fsm.condition_legend)] : []));
    fsmCache.graphOf = best.id;
  }
  return { structure: fsmCache.structure, graph: fsmCache.graph, replay: fsmCache.replay && fsmCache.replay.node, after: () => fsmCache.replay && fsmCache.replay.highlight() };
}

// ---- maze runs (sim-maze robots send their path): the best trial drawn from above, replayed with a slider.
// raw.replay = {kind: "maze-path", maze: {outer, islands, cans}, body_cm: [length, width], t, x, y, heading} in cm and rad.
// The maze seen from above (outer wall, islands, cans; cm, y up), in an SVG with ``attrs``; add() draws on it.
function arenaSvg(maze, attrs) {
  const outer = maze.outer || [], xs = outer.map((p) => p[0]), ys = outer.map((p) => p[1]);
  const pad = 10, x0 = Math.min(...xs) - pad, x1 = Math.max(...xs) + pad, y0 = Math.min(...ys) - pad, y1 = Math.max(...ys) + pad;
  const svg = svgNode("svg", { viewBox: `${x0} ${-y1} ${x1 - x0} ${y1 - y0}`, width: "100%", ...attrs });
  const add = svgAdder(svg);
  const pts = (poly) => poly.map((p) => `${p[0]},${-p[1]}`).join(" ");  // y up in the maze, down in SVG
  add("polygon", { points: pts(outer), fill: "#fff", stroke: "var(--fg)", "stroke-width": 1.5 });
  for (const island of maze.islands || []) add("polygon", { class: "maze-island", points: pts(island), fill: "#d8dde3", stroke: "var(--fg)", "stroke-width": 1 });
  for (const [cx, cy, r] of maze.cans || []) add("circle", { class: "maze-can", cx, cy: -cy, r, fill: "#d8dde3", stroke: "var(--fg)" });
  return { svg, add };
}
function mazeReplayWidget(replay) {
  const data = replay.replay, n = (data.t || []).length;
  const { svg, add } = arenaSvg(data.maze || {}, { id: "maze-replay", "data-trial": replay.trial_id, "data-poses": n });
  const path = (data.x || []).map((x, i) => `${x},${-data.y[i]}`).join(" ");
  add("polyline", { id: "maze-path", points: path, fill: "none", stroke: "var(--accent)", "stroke-width": 0.8, "stroke-opacity": 0.7 });
  if (n) add("circle", { cx: data.x[0], cy: -data.y[0], r: 2.5, fill: "#1a7f37" }).appendChild(svgNode("title", {}, "where the trial started"));
  const [len, wid] = data.body_cm || [15, 12];
  const body = add("g", { id: "maze-robot" });
  body.appendChild(svgNode("rect", { x: -len / 2, y: -wid / 2, width: len, height: wid, rx: 1.5, fill: "var(--mean)", "fill-opacity": 0.8 }));
  body.appendChild(svgNode("line", { x1: 0, y1: 0, x2: len / 2 + 4, y2: 0, stroke: "var(--fg)", "stroke-width": 1.2 }));
  const slider = el("input", { type: "range", id: "maze-slider", min: 0, max: Math.max(0, n - 1), value: 0 });
  const time = el("span", { id: "maze-time" }, "");
  let timer = null, at = 0;
  function show(i) {
    at = Math.max(0, Math.min(n - 1, i));
    slider.value = at;
    if (n) body.setAttribute("transform", `translate(${data.x[at]},${-data.y[at]}) rotate(${-data.heading[at] * 180 / Math.PI})`);
    time.textContent = n ? `${num(data.t[at], 3)} of ${num(data.t[n - 1], 3)} s` : "no poses";
  }
  const stop = () => { if (timer) clearInterval(timer); timer = null; button.textContent = "play"; };
  const button = el("button", { id: "maze-play", onclick: () => {
    if (timer) return stop();
    if (at >= n - 1) show(0);
    button.textContent = "pause";
    timer = setInterval(() => { if (at >= n - 1) stop(); else show(at + 1); }, 50);  // 0.25 s of trial every 50 ms: 5 times real time
  } }, "play");
  slider.addEventListener("input", () => { stop(); show(Number(slider.value)); });
  show(0);
  const info = el("span", { class: "muted" }, ` trial ${replay.trial_id}, individual ${replay.individual_id}, fitness ${num(replay.fitness)}`);
  return { node: el("div", { class: "maze-block", id: "maze-replay-section" }, el("h3", {}, "Replay of the best single trial, from above", info), svg, el("p", {}, button, " ", time), slider), stop, individual: replay.individual_id };
}
const mazeCache = { run: null, key: null, trial: null, widget: null, node: null };
async function mazeSection(run) {
  if (mazeCache.run !== run.id) { if (mazeCache.widget) mazeCache.widget.stop(); Object.assign(mazeCache, { run: run.id, key: null, trial: null, widget: null, node: null }); }
  const key = `${run.real_trials}`;
  if (mazeCache.key === key) return withMazeNote(run);
  const replay = await api("GET", `/api/v1/runs/${run.id}/replay`).catch((e) => (e.status === 404 ? null : e));
  if (mazeCache.run !== run.id) return null;  // another run was selected meanwhile
  if (replay instanceof Error) return el("p", { class: "error" }, replay.message);  // asked again next time
  mazeCache.key = key;
  if (!replay || !replay.replay || replay.replay.kind !== "maze-path") {
    if (mazeCache.widget) mazeCache.widget.stop();
    Object.assign(mazeCache, { widget: null, trial: null });
    mazeCache.node = el("p", { class: "muted", id: "maze-replay-none" }, "replay of the best trial: none recorded (sim-maze robots send one; a real brick cannot)");
  } else if (mazeCache.trial !== replay.trial_id) {
    if (mazeCache.widget) mazeCache.widget.stop();
    mazeCache.widget = mazeReplayWidget(replay);
    mazeCache.trial = replay.trial_id;
    mazeCache.node = mazeCache.widget.node;
  }
  return withMazeNote(run);
}
// The luckiest trial kept its path; say so when the reported best (by estimate) is another individual.
function withMazeNote(run) {
  const other = mazeCache.widget && run.best && mazeCache.widget.individual !== run.best.individual_id;
  return other ? el("div", {}, el("p", { class: "muted", id: "maze-replay-note" }, `The replay is of the best single trial, individual ${mazeCache.widget.individual}: the server keeps a path for a new best trial only, and the reported best, individual ${run.best.individual_id}, is chosen by its estimate.`), mazeCache.node) : mazeCache.node;
}

// ---- the operator's pose card (start_pose.pose_card): where the marks go on the floor, drawn in the arena, and as numbers.
// It never changes for a run, so it is fetched once.
const poseCardCache = { run: null, node: null };
async function poseCardSection(run) {
  if (!((run.config || {}).start_pose || {}).pose_card) return null;
  if (poseCardCache.run === run.id) return poseCardCache.node;
  const card = await api("GET", `/api/v1/runs/${run.id}/pose-card`).catch((e) => e);
  if (card instanceof Error) return el("p", { class: "error" }, card.message);  // asked again next time
  poseCardCache.run = run.id;
  poseCardCache.node = poseCardNode(card);
  return poseCardCache.node;
}
function poseCardNode(card) {
  const rows = card.marks.map((m) => el("tr", {}, el("td", {}, m.number), el("td", {}, num(m.x_cm)), el("td", {}, num(m.y_cm)), el("td", {}, `${num(m.heading_deg)}°`)));
  const table = el("table", { id: "pose-card-table" }, el("thead", {}, el("tr", {}, ...["mark", "x cm", "y cm", "facing"].map((h) => el("th", {}, h)))), el("tbody", {}, ...rows));
  const parts = [el("p", { class: "muted" },
    "Mark these poses on the arena floor once; each trial names its mark while the robot waits to be placed. Facing: counter-clockwise from the +x axis (to the right).")];
  const maze = card.arena;
  if (maze && (maze.outer || []).length) {
    const { svg, add } = arenaSvg(maze, { id: "pose-card-map", "data-marks": card.marks.length });
    for (const m of card.marks) {
      const a = m.heading_deg * Math.PI / 180, x = m.x_cm, y = -m.y_cm;
      const g = add("g", { class: "pose-mark", "data-mark": m.number });
      g.appendChild(svgNode("circle", { cx: x, cy: y, r: 2, fill: "var(--accent)" }));
      g.appendChild(svgNode("line", { x1: x, y1: y, x2: x + 7 * Math.cos(a), y2: y - 7 * Math.sin(a), stroke: "var(--accent)", "stroke-width": 1.2 }));
      g.appendChild(svgNode("text", { x: x + 2.5, y: y + 5.5, "font-size": 4.5, fill: "var(--fg)" }, String(m.number)));
      g.appendChild(svgNode("title", {}, `mark ${m.number}: x ${num(m.x_cm)} cm, y ${num(m.y_cm)} cm, facing ${num(m.heading_deg)}°`));
    }
    parts.push(el("div", { class: "pose-card-map" }, svg));
  }
  return el("details", { id: "pose-card", class: "maze-block" }, el("summary", {}, `pose card: ${card.marks.length} marks`), ...parts, table);
}

// Which controls a run in this state accepts (server/store/states.py).
const ALLOWED = { running: ["pause", "cancel"], paused: ["resume", "cancel"] };

// ---- where the operator is: the URL's fragment, so a view can be linked and survives a reload.
// #run=3&view=individuals&gen=5 (gen counted from 1, as shown), #robot=rcx-1, #run=3&view=compare&compare=1,2,3.
const VIEWS = [["overview", "overview"], ["individuals", "individuals"], ["trials", "trials"], ["events", "events"], ["config", "config"], ["compare", "compare runs"], ["surrogate", "surrogate"]];
const view = { run: selected, tab: params.get("view") || "overview", gen: params.get("gen") ? Number(params.get("gen")) : null, robot: params.get("robot"), compare: params.get("compare") ? params.get("compare").split(",").map(Number).filter(Boolean) : null, ind: params.get("ind") ? Number(params.get("ind")) : null };
if (params.has("token")) writeHash();  // the token leaves the address bar (and the history) once stored
function writeHash() {
  const h = new URLSearchParams();
  if (view.robot) { h.set("robot", view.robot); } else {
    if (view.run !== null) h.set("run", view.run);
    if (view.tab !== "overview") h.set("view", view.tab);
    if (view.tab === "individuals" && view.gen) h.set("gen", view.gen);
    if (view.tab === "individuals" && view.ind) h.set("ind", view.ind);
    if (view.tab === "compare" && view.compare) h.set("compare", view.compare.join(","));
  }
  history.replaceState(null, "", h.toString() ? "#" + h.toString() : location.pathname);
}
function go(changes) { Object.assign(view, changes); selected = view.run; writeHash(); refresh(); }
window.addEventListener("hashchange", () => {
  const h = new URLSearchParams(location.hash.slice(1));
  if (h.get("token")) { sessionStorage.setItem("evohil-token", h.get("token")); $("#token").value = h.get("token"); }
  go({ run: h.get("run") ? Number(h.get("run")) : view.run, tab: h.get("view") || "overview", gen: h.get("gen") ? Number(h.get("gen")) : null, robot: h.get("robot"), ind: h.get("ind") ? Number(h.get("ind")) : null, compare: h.get("compare") ? h.get("compare").split(",").map(Number).filter(Boolean) : null });
});

const showError = (e) => { $("#error").textContent = e.message; };
const seconds = (a, b) => (a && b ? (Date.parse(b) - Date.parse(a)) / 1000 : null);
// Robot time at the scale a lab plans in: 52 s, 14.2 min, 3.1 h (evohil/report.py's format_robot_time).
const robotTime = (s) => (s < 120 ? `${Math.round(s)} s` : s < 7200 ? `${(s / 60).toFixed(1)} min` : `${(s / 3600).toFixed(1)} h`);
const localTime = (t) => (t ? new Date(t).toLocaleString() : "–");

// A download as the server writes it (GET .../export/{table}): fetched with the token, saved under the server's file name.
async function download(path) {
  const response = await fetch(path, { headers: { "Authorization": "Bearer " + $("#token").value.trim() } });
  if (!response.ok) throw new Error(`GET ${path}: HTTP ${response.status}: ${await response.text()}`);
  const name = /filename="([^"]+)"/.exec(response.headers.get("Content-Disposition") || "");
  const url = URL.createObjectURL(await response.blob());
  const a = el("a", { href: url, download: name ? name[1] : path.split("/").pop() });
  document.body.append(a); a.click(); a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}
function downloads(run) {
  const button = (table, format) => el("button", { class: "download", "data-table": table, "data-format": format,
    onclick: () => download(`/api/v1/runs/${run.id}/export/${table}?format=${format}`).catch(showError) }, format.toUpperCase());
  // An RCX behaviour also runs without the PC: the reported best as a standalone NQC program (nqc -TRCX -d FILE).
  const nqc = run.robot_kind === "rcx-wallfollower" && run.best
    ? [el("span", { class: "muted" }, " the best as "), el("button", { class: "download", id: "download-nqc", onclick: () => download(`/api/v1/runs/${run.id}/export/nqc`).catch(showError) }, "NQC program")] : [];
  return el("p", { id: "downloads" }, "download: ", ...["generations", "individuals", "trials", "events"].flatMap((t) => [el("span", { class: "muted" }, ` ${t} `), button(t, "csv"), button(t, "json")]), ...nqc);
}

// What the rest of the run will cost in robot time: trials left at the measured robot time of each so far.
function remainingTrials(run, generations) {
  const asked = run.remeasurements ? run.remeasurements.queued + run.remeasurements.leased : 0;  // on top of the search's
  if (run.state !== "running" && run.state !== "paused") return asked || null;
  const search = searchTrialsLeft(run, generations);
  return search === null ? (asked || null) : search + asked;
}
function searchTrialsLeft(run, generations) {
  const byBudget = run.max_real_trials ? Math.max(0, run.max_real_trials - (run.budget_used ?? run.real_trials)) : null;
  const limit = genLimit(run);
  const whole = generations.filter((g) => generationComplete(g, run));
  if (limit === null || !whole.length) return byBudget;
  const perGeneration = whole.reduce((a, g) => a + g.real_trials, 0) / whole.length;
  const current = generations.filter((g) => !generationComplete(g, run)).reduce((a, g) => a + Math.max(0, perGeneration - g.real_trials), 0);
  const byGenerations = Math.round(current + perGeneration * Math.max(0, limit - generations.length));
  return byBudget === null ? byGenerations : Math.min(byBudget, byGenerations);  // whichever ends the run first
}
function robotTimeText(run, generations) {
  const n = run.real_trials, used = run.robot_seconds || 0;
  const per = n ? used / n : null;
  let text = `robot time ${robotTime(used)}, measured (${n} real trial${n === 1 ? "" : "s"}${per === null ? "" : `, ${num(per, 3)} s each, failed attempts included`}; nominal ${num(run.trial_seconds)} s)`;
  const left = remainingTrials(run, generations);
  if (left !== null && per !== null) text += `; left ≈ ${robotTime(left * per)} of robot time for ≈ ${left} more real trial${left === 1 ? "" : "s"}`;
  return text;
}

// Re-measure the reported best (POST .../remeasure): real trials on top of the budget, leased even once the run
// has ended, pooled into the genome's estimate.  The count survives the 2 s refresh (it rebuilds the panel).
let remeasureTrials = 5, remeasureNote = null;
const countsText = (c) => Object.entries(c || {}).filter(([, n]) => n).map(([s, n]) => `${n} ${s}`).join(", ");
function remeasureControls(run) {
  const per = run.real_trials ? (run.robot_seconds || 0) / run.real_trials : null;  // measured, as the robot time above
  const cost = el("span", { class: "muted", id: "remeasure-cost" });
  const costText = () => { cost.textContent = ` ≈ ${per === null ? "" : robotTime(remeasureTrials * per) + " of robot time at the measured rate, "}` +
    `${robotTime(remeasureTrials * run.trial_seconds)} nominal, on top of the run's budget` +
    (run.state === "paused" ? "; they wait until the run is resumed" : run.state === "running" ? "" : `; the run stays ${run.state}`); };
  // What the field says is what is sent: a count outside 1-100 disables the button and says why.
  const valid = (text) => /^[0-9]+$/.test(text.trim()) && Number(text) >= 1 && Number(text) <= 100;
  const racing = run.race && run.race.phase === "racing" && (run.state === "running" || run.state === "paused");  // the server says 409 then
  const input = el("input", { id: "remeasure-trials", type: "number", min: "1", max: "100", value: String(remeasureTrials),
    oninput: (e) => {
      const ok = valid(e.target.value);
      if (ok) remeasureTrials = Number(e.target.value);
      ask.disabled = !ok || racing;
      if (racing) return;
      if (ok) costText(); else cost.textContent = " a whole number of trials from 1 to 100";
    } });
  const ask = el("button", { id: "remeasure-button", onclick: async () => {
    if (!valid(input.value)) return;
    remeasureTrials = Number(input.value);
    try {
      const order = await api("POST", `/api/v1/runs/${run.id}/remeasure`, { trials: remeasureTrials });
      remeasureNote = { run: run.id, text: `queued ${order.trial_ids.length} re-measurement${order.trial_ids.length === 1 ? "" : "s"} of individual ${order.individual_id} (trial ${order.trial_ids[0]}${order.trial_ids.length > 1 ? "–" + order.trial_ids[order.trial_ids.length - 1] : ""})` };
      refresh();
    } catch (e) { showError(e); } } }, "re-measure the best");
  costText();
  if (racing) {
    ask.disabled = input.disabled = true;
    cost.textContent = " not while the racing finale runs: it measures its survivors alike";
  }
  const asked = run.remeasurements || {};
  const withdraw = asked.queued ? el("button", { id: "remeasure-withdraw", onclick: async () => {
    try {
      const answer = await api("DELETE", `/api/v1/runs/${run.id}/remeasure`);
      remeasureNote = { run: run.id, text: `withdrew ${answer.withdrawn} queued re-measurement${answer.withdrawn === 1 ? "" : "s"}` };
      refresh();
    } catch (e) { showError(e); } } }, "withdraw the queued ones") : null;
  const soFar = countsText(asked);
  return el("div", { id: "remeasure" },
    el("p", {}, ask, " ", input, " real trials, each from a start pose of its own", cost),
    el("p", { class: "muted", id: "remeasure-status" },
      (remeasureNote && remeasureNote.run === run.id ? remeasureNote.text + "; " : "") + (soFar ? `re-measurements asked: ${soFar}` : "no re-measurements asked yet"), ...(withdraw ? [" ", withdraw] : [])));
}

function overview(run, generations, best, inFlight, kind, fsm, maze, poseCard) {
  const counts = Object.entries(run.trials).filter(([, n]) => n).map(([s, n]) => `${n} ${s}`).join(", ") || "none";
  const s = run.surrogate;
  const surrogate = !s.enabled ? "off" : `on${s.adaptive ? " (adaptive k)" : ""}: ${s.predicted_individuals} predicted, ${s.reused_individuals} reused, Kendall τ ${s.rank_tau === null ? "n/a" : s.rank_tau.toFixed(2)} over ${s.rank_pairs} later-measured predictions`;
  const pose = (run.config && run.config.start_pose) || { policy: "none" };
  const restricted = run.config && run.config.robots ? run.config.robots : null;
  const who = !restricted ? "any robot of the kind" : [restricted.robot_class ? `${restricted.robot_class} robots` : null, restricted.names ? `only ${restricted.names.join(", ")}` : null].filter(Boolean).join(", ");
  const card = pose.pose_card ? ` on one of the ${pose.pose_card.marks} marks of the pose card (below)` : "";
  if (poseCard) {  // the marks robots wait to be put on now stand out on the card
    const wanted = new Set(inFlight.filter((t) => (t.progress || {}).awaiting_placement === true).map((t) => t.start_mark));
    for (const g of poseCard.querySelectorAll(".pose-mark")) g.classList.toggle("wanted", wanted.has(Number(g.dataset.mark)));
  }
  const between = pose.policy === "random-walk" ? `a ${num(pose.walk_seconds)} s random walk` : pose.policy === "operator" ? `the operator places the robot${card}` : "nothing";
  const bestKey = run.direction === "minimize" ? "min" : "max";
  const genome = best ? el("code", { id: "best-genome" }, genomeText(best.genome)) : null;
  if (genome && typeof best.genome !== "string") genome.setAttribute("title", JSON.stringify(best.genome));  // full precision on hover
  if (genome && fsm) genome.setAttribute("class", "fsm-genome");  // a long FSM: wrapped and scrolled, not one endless line
  const legend = ["max", "mean", "min"].map((k) => el("span", {}, el("i", { class: "swatch-" + k }), k + " real fitness" + (k === bestKey ? " (best)" : "")));
  if (generations.some((g) => g.predicted > 0)) legend.push(el("span", {}, el("i", { class: "swatch-predicted" }), "generation with predicted individuals"));
  return [
    el("p", {}, `trials: ${counts}; ${run.individuals_bred} individuals bred` + (run.storing ? ` (storing a batch: ${run.storing.stored} of ${run.storing.of} stored, their trials leased meanwhile)` : "")),
    el("p", { id: "robot-time" }, robotTimeText(run, generations)),
    el("p", {}, "surrogate: " + surrogate),
    el("p", { id: "run-robots" }, `measured by ${who}; between trials: ${between}`),
    ...(poseCard ? [poseCard] : []),
    budgetBar(run),
    inFlightTable(inFlight),
    el("div", { class: "legend" }, ...legend),
    fitnessChart(generations, run),
    downloads(run),
    best ? el("div", {}, el("h2", {}, `Reported best: individual ${best.id} (generation ${best.generation + 1}), by ${BASIS[run.best_basis] || run.best_basis}`),
              el("p", { id: "best-estimate" }, estimateText(run.best)),
              el("p", { id: "best-measured-by", class: "muted" }, measuredByText(run.best.measured_by)),
              luckiestNote(run),
              remeasureControls(run),
              ...(fsm ? [fsm.graph, fsm.replay, fsm.structure].filter(Boolean) : []),
              el("p", {}, genome), decodedTable(best, kind), ...(maze ? [maze] : []))
         : el("p", { class: "muted" }, "no measured individual yet"),
  ];
}

// ---- individuals of one generation, with where they came from
function parentsCell(ind, previous) {
  if (!ind.parent_ids.length) return el("td", { class: "muted" }, ind.generation === 0 ? "initial" : "–");
  return el("td", {}, ...ind.parent_ids.flatMap((id, i) => {
    const parent = previous.get(id), generation = (ind.parent_generations || [])[i];
    const text = parent ? `#${parent.index} (${parent.fitness === null ? "–" : num(parent.fitness)})` : `id ${id}` + (generation === null || generation === undefined ? "" : ` (gen ${generation + 1})`);
    const link = el("a", { href: "#", class: "parent", "data-parent": id, title: `individual ${id}`,
      onclick: (e) => { e.preventDefault(); go({ gen: generation === null || generation === undefined ? ind.generation : generation + 1, ind: id }); } }, text);
    return i ? [" × ", link] : [link];
  }));
}
// Two rows of dots, the previous generation over this one, a line from each parent to its child: who bred whom.
function genealogyChart(individuals, previous) {
  const shown = individuals.slice(0, 200), above = [...previous.values()];
  const W = 640, H = 120, pad = 14;
  const svg = svgNode("svg", { viewBox: `0 0 ${W} ${H}`, width: "100%", id: "genealogy" });
  const add = svgAdder(svg);
  const fits = [...shown, ...above].map((i) => i.fitness).filter((f) => f !== null);
  const f0 = Math.min(...fits), f1 = Math.max(...fits);
  const shade = (f) => (f === null || f1 === f0 ? 0.35 : 0.15 + 0.85 * (f - f0) / (f1 - f0));
  const xOf = (i, n) => pad + (W - 2 * pad) * (n <= 1 ? 0.5 : i / (n - 1));
  const top = new Map(above.map((p, i) => [p.id, xOf(i, above.length)]));
  shown.forEach((ind, i) => {
    for (const id of ind.parent_ids) if (top.has(id)) add("line", { class: "lineage", x1: top.get(id).toFixed(1), y1: 24, x2: xOf(i, shown.length).toFixed(1), y2: H - 24, stroke: "#b6bfc9" });
  });
  above.forEach((p, i) => add("circle", { cx: xOf(i, above.length).toFixed(1), cy: 24, r: 5, fill: "var(--accent)", "fill-opacity": shade(p.fitness), stroke: "var(--accent)" })
    .appendChild(svgNode("title", {}, `generation ${p.generation + 1} #${p.index}: ${num(p.fitness)}`)));
  shown.forEach((ind, i) => add("circle", { class: "child" + (ind.id === view.ind ? " picked" : ""), cx: xOf(i, shown.length).toFixed(1), cy: H - 24, r: ind.id === view.ind ? 7 : 5, fill: "var(--mean)", "fill-opacity": shade(ind.fitness), stroke: "var(--mean)" })
    .appendChild(svgNode("title", {}, `#${ind.index} (${ind.operator}): ${num(ind.fitness)}`)));
  if (above.length) add("text", { x: pad, y: 12 }, `generation ${shown[0].generation}`);
  const elsewhere = shown.reduce((a, ind) => a + ind.parent_ids.filter((id) => !top.has(id)).length, 0);
  add("text", { x: pad, y: H - 4 }, `generation ${shown[0] ? shown[0].generation + 1 : ""} (darker: fitter)` + (elsewhere ? `; ${elsewhere} parent link(s) to other generations not drawn` : ""));
  svg.setAttribute("data-elsewhere", elsewhere);
  return svg;
}
async function individualsView(run, generations) {
  const last = generations.length;
  if (!last) return [el("p", { class: "muted" }, "no generation yet")];
  const gen = Math.min(Math.max(1, view.gen || last), last);
  const [individuals, before] = await Promise.all([
    api("GET", `/api/v1/runs/${run.id}/generations/${gen - 1}/individuals`),
    gen > 1 ? api("GET", `/api/v1/runs/${run.id}/generations/${gen - 2}/individuals`) : Promise.resolve([]),
  ]);
  const previous = new Map(before.map((p) => [p.id, p]));
  const picker = el("select", { id: "gen-select", onchange: (e) => go({ gen: Number(e.target.value), ind: null }) },
    ...generations.map((g) => { const o = el("option", { value: g.generation + 1 }, `generation ${g.generation + 1} of ${genLimit(run) ?? last}`); if (g.generation + 1 === gen) o.selected = true; return o; }));
  const stats = generations[gen - 1];
  const rows = individuals.map((ind) => el("tr", { "data-individual": ind.id, class: ind.id === view.ind ? "picked" : "" },
    el("td", {}, ind.index), el("td", {}, ind.id), el("td", {}, ind.operator), parentsCell(ind, previous),
    el("td", {}, ind.fitness === null ? "–" : num(ind.fitness)), el("td", { class: ind.fitness_source === "predicted" ? "predicted" : "" }, ind.fitness_source || "–"),
    el("td", {}, ind.predicted_fitness === null ? "–" : num(ind.predicted_fitness)), el("td", {}, ind.real_trials), el("td", {}, ind.status + (ind.purpose !== "search" ? ` (${ind.purpose})` : "")),
    el("td", { class: "muted" }, [...new Set(ind.measured_by.map((m) => m.robot))].join(", ") || "–")));
  return [
    el("p", {}, el("button", { id: "gen-prev", onclick: () => go({ gen: Math.max(1, gen - 1), ind: null }) }, "◀"), picker, " ", el("button", { id: "gen-next", onclick: () => go({ gen: Math.min(last, gen + 1), ind: null }) }, "▶"),
      el("span", { class: "muted" }, ` ${stats.individuals} individuals, ${stats.evaluated} measured, ${stats.predicted} predicted, ${stats.real_trials} real trials` + (individuals.length < stats.individuals ? `; the first ${individuals.length} shown` : ""))),
    gen > 1 ? genealogyChart(individuals, previous) : el("span"),
    el("table", { id: "individuals" }, el("thead", {}, el("tr", {}, ...["#", "id", "operator", "parents (#, fitness)", "fitness", "source", "predicted f̂", "real trials", "status", "measured by"].map((h) => el("th", {}, h)))), el("tbody", {}, ...rows)),
  ];
}

// ---- attempts and events, newest first
function trialsTable(records, withRun) {
  const robotLink = (name) => el("a", { href: "#", class: "robot-link", onclick: (e) => { e.preventDefault(); go({ robot: name }); } }, name);
  const battery = (r) => (r.battery_start_v === null ? "–" : `${num(r.battery_start_v, 3)} → ${r.battery_end_v === null ? "?" : num(r.battery_end_v, 3)} V`);
  const heads = [...(withRun ? ["run"] : []), "lease", "trial", "gen", "attempt", "robot", "outcome", "fitness", "robot time", "backend", "firmware", "host", "battery", "ended"];
  return el("table", { class: "trials" }, el("thead", {}, el("tr", {}, ...heads.map((h) => el("th", {}, h)))),
    el("tbody", {}, ...records.map((r) => el("tr", { "data-lease": r.lease_id, class: "outcome-" + r.outcome },
      ...(withRun ? [el("td", {}, el("a", { href: "#", onclick: (e) => { e.preventDefault(); go({ robot: null, run: r.run_id, tab: "trials" }); } }, r.run_id))] : []),
      el("td", {}, r.lease_id), el("td", {}, r.trial_id + (r.purpose && r.purpose !== "search" ? ` (${r.purpose})` : "")), el("td", {}, r.generation + 1), el("td", {}, r.attempt), el("td", {}, withRun ? r.robot : robotLink(r.robot)),
      el("td", { class: "outcome" }, r.outcome), el("td", {}, r.fitness === null ? "–" : num(r.fitness)),
      el("td", {}, r.ended_at ? `${num(seconds(r.granted_at, r.ended_at), 3)} s` : "running"), el("td", {}, r.backend || "–"),
      el("td", { class: "muted", title: r.firmware || "" }, r.firmware ? r.firmware.slice(0, 28) : "–"), el("td", {}, r.daemon_host || "–"), el("td", {}, battery(r)),
      el("td", { class: "muted" }, localTime(r.ended_at))))));
}
async function trialsView(run) {
  const records = await api("GET", `/api/v1/runs/${run.id}/trials?order=newest&limit=100`);
  return [el("p", { class: "muted" }, `the latest ${records.length} attempts, newest first; every attempt is in the trials download`), trialsTable(records, false)];
}
async function eventsView(run) {
  const events = await api("GET", `/api/v1/runs/${run.id}/events?order=newest&limit=200`);
  const detail = (d) => (d ? Object.entries(d).map(([k, v]) => `${k} ${typeof v === "object" ? JSON.stringify(v) : v}`).join(", ") : "");
  return [el("p", { class: "muted" }, `the latest ${events.length} events, newest first; the whole log is in the events download`),
    el("table", { id: "events" }, el("thead", {}, el("tr", {}, ...["time", "event", "trial", "lease", "detail"].map((h) => el("th", {}, h)))),
      el("tbody", {}, ...events.map((e) => el("tr", { "data-event": e.event }, el("td", { class: "muted" }, localTime(e.at)), el("td", { class: "event" }, e.event),
        el("td", {}, e.trial_id ?? "–"), el("td", {}, e.lease_id ?? "–"), el("td", { class: "detail" }, detail(e.detail))))))];
}

// ---- the run's configuration, and a copy of it in the new-run form
function configView(run) {
  const clone = () => {
    const copy = { ...run.config, name: `${run.name || "run " + run.id} (copy)` };
    $("#config").value = JSON.stringify(copy, null, 2);
    $("#config").scrollIntoView({ block: "center" }); $("#config").focus();
  };
  return [el("p", {}, el("button", { id: "clone-run", onclick: clone }, "clone into the new-run form"), el("span", { class: "muted" }, " every field as the server filled it in; change the name or seed, then create")),
    el("pre", { id: "run-config" }, JSON.stringify(run.config, null, 2))];
}

// ---- runs compared: best real fitness so far against the real trials spent (robot time is the currency)
const COMPARE_COLOURS = ["#1f6feb", "#e36209", "#1a7f37", "#8250df", "#bf3989", "#9a6700", "#57606a", "#0a7ea4"];
async function compareView(run, runs) {
  const chosen = view.compare && view.compare.length ? view.compare : runs.filter((r) => r.robot_kind === run.robot_kind && r.direction === run.direction).slice(-4).map((r) => r.id);
  const picked = runs.filter((r) => chosen.includes(r.id)).slice(0, COMPARE_COLOURS.length);
  const series = await Promise.all(picked.map(async (r) => ({ run: r, generations: await api("GET", `/api/v1/runs/${r.id}/generations`) })));
  const better = (a, b) => (run.direction === "minimize" ? a < b : a > b);
  const lines = series.map(({ run: r, generations }) => {
    let spent = 0, best = null; const points = [];
    for (const g of generations) { spent += g.real_trials; if (g.best !== null && (best === null || better(g.best, best))) best = g.best; if (best !== null) points.push([spent, best]); }
    return { r, points };
  });
  const W = 640, H = 280, L = 52, R = 12, T = 12, B = 32;
  const svg = svgNode("svg", { viewBox: `0 0 ${W} ${H}`, width: "100%", id: "compare-chart" });
  const add = svgAdder(svg);
  const all = lines.flatMap((l) => l.points);
  if (all.length) {
    const xMax = Math.max(1, ...all.map((p) => p[0])), ys = all.map((p) => p[1]);
    const ystep = niceStep(Math.max(...ys) - Math.min(0, ...ys), 4), y0 = Math.floor(Math.min(0, ...ys) / ystep) * ystep;
    const y1 = Math.max(Math.ceil(Math.max(...ys) / ystep) * ystep, y0 + ystep);  // all equal: still one step tall
    const x = (v) => L + (W - L - R) * v / xMax, y = (v) => T + (H - T - B) * (1 - (v - y0) / (y1 - y0));
    yGrid(add, { W, L, R }, stepTicks(y0, y1, ystep), y, (v) => num(v), "tick");
    for (const v of stepTicks(0, xMax, niceStep(xMax, 6))) add("text", { x: x(v), y: H - 14, "text-anchor": "middle" }, v);
    add("text", { x: W - R, y: H - 2, "text-anchor": "end" }, "real trials spent");
    lines.forEach(({ r, points }, i) => {
      const stepped = points.flatMap(([a, b], k) => (k ? [[a, points[k - 1][1]], [a, b]] : [[a, b]]));
      add("polyline", { class: "compare-run", "data-run": r.id, fill: "none", stroke: COMPARE_COLOURS[i], "stroke-width": 2, points: stepped.map(([a, b]) => `${x(a).toFixed(1)},${y(b).toFixed(1)}`).join(" ") });
    });
  } else add("text", { x: L, y: H / 2 }, "no measured generation in these runs yet");
  const toggle = (id) => { const next = chosen.includes(id) ? chosen.filter((c) => c !== id) : [...chosen, id]; go({ compare: next.length ? next : [run.id] }); };
  return [
    el("p", { class: "muted" }, `best single real trial so far (${run.direction === "minimize" ? "lowest" : "highest"}) against the real trials spent; tick runs to compare. `
      + "With noisy trials this flatters: a lucky trial counts as much as a good genome. Each run's reported best and its estimate are in its overview."),
    el("div", { class: "legend", id: "compare-legend" }, ...lines.map(({ r }, i) => el("span", {}, el("i", { style: { background: COMPARE_COLOURS[i] } }), `run ${r.id} ${r.name || ""} (${r.optimizer}${r.surrogate.enabled ? ", surrogate" : ""})`))),
    svg,
    el("p", { id: "compare-runs" }, ...runs.map((r) => el("label", {}, Object.assign(el("input", { type: "checkbox", "data-run": r.id, onchange: () => toggle(r.id) }), { checked: chosen.includes(r.id) }), ` ${r.id} ${r.name || ""}`))),
  ];
}

// ---- the surrogate: its predictions against the real fitness measured later, like the seed's model check
const surrogateCache = { key: null, nodes: null };
async function surrogateView(run) {
  if (!run.surrogate.enabled) return [el("p", { class: "muted", id: "surrogate-off" }, "this run does not use the surrogate: every individual gets a real trial")];
  const key = `${run.id}/${run.real_trials}/${run.individuals_bred}`;
  if (surrogateCache.key === key) return surrogateCache.nodes;
  const individuals = await api("GET", `/api/v1/runs/${run.id}/export/individuals?format=json`);
  const pairs = individuals.filter((i) => i.predicted_fitness !== null && i.fitness_source === "real" && i.fitness !== null);
  const W = 420, H = 380, L = 52, R = 14, T = 14, B = 40;
  const svg = svgNode("svg", { viewBox: `0 0 ${W} ${H}`, width: "60%", id: "surrogate-scatter", "data-points": pairs.length });
  const add = svgAdder(svg);
  if (pairs.length) {
    const vs = pairs.flatMap((p) => [p.predicted_fitness, p.fitness]);
    const step = niceStep(Math.max(...vs) - Math.min(...vs) || Math.abs(vs[0]) || 1, 4);
    const lo = Math.floor(Math.min(...vs) / step) * step, hi = Math.max(Math.ceil(Math.max(...vs) / step) * step, lo + step);  // all equal: one step wide
    const x = (v) => L + (W - L - R) * (v - lo) / (hi - lo), y = (v) => T + (H - T - B) * (1 - (v - lo) / (hi - lo));
    yGrid(add, { W, L, R }, stepTicks(lo, hi, step), y, (v) => num(v), "tick");
    for (const v of stepTicks(lo, hi, step)) add("text", { x: x(v), y: H - 22, "text-anchor": "middle" }, num(v));
    add("text", { x: W - R, y: H - 4, "text-anchor": "end" }, "predicted f̂ →  real fitness ↑");
    add("line", { x1: x(lo), y1: y(lo), x2: x(hi), y2: y(hi), stroke: "var(--min)", "stroke-dasharray": "4 3" });
    for (const p of pairs) add("circle", { class: "prediction", cx: x(p.predicted_fitness).toFixed(1), cy: y(p.fitness).toFixed(1), r: 3, fill: "var(--surrogate)", "fill-opacity": 0.6 })
      .appendChild(svgNode("title", {}, `individual ${p.id} (generation ${p.generation + 1}): predicted ${num(p.predicted_fitness)}, measured ${num(p.fitness)}`));
  } else add("text", { x: L, y: H / 2 }, "no prediction measured later yet");
  const s = run.surrogate;
  surrogateCache.key = key;
  surrogateCache.nodes = [el("p", {}, `${pairs.length} individuals the surrogate predicted and a robot measured later; ${s.predicted_individuals} kept their prediction, ${s.reused_individuals} reused an earlier trial; recent Kendall τ ${s.rank_tau === null ? "n/a" : s.rank_tau.toFixed(2)} over ${s.rank_pairs} pairs`), svg,
    el("p", { class: "muted" }, "on the dashed line a prediction was exact; the curve's triangles mark the generations the surrogate predicted")];
  return surrogateCache.nodes;
}

// ---- one robot: its fleet row and its latest attempts over all runs
async function robotView(robots) {
  const robot = robots.find((r) => r.name === view.robot);
  if (!robot) return [el("p", { class: "error" }, `no robot named ${view.robot}`)];
  const records = await api("GET", `/api/v1/robots/${encodeURIComponent(robot.name)}/trials?limit=50`);
  const timed = records.filter((r) => r.outcome === "completed" && r.ended_at);
  const mean = timed.length ? timed.reduce((a, r) => a + seconds(r.granted_at, r.ended_at), 0) / timed.length : null;
  const volts = records.map((r) => r.battery_end_v).filter((v) => v !== null);
  return [
    el("h2", { id: "robot-title" }, `Robot ${robot.name} `, el("span", { class: "class-" + robot.robot_class }, robot.robot_class), el("span", { class: "muted" }, ` ${robot.kind}`)),
    el("p", {}, el("button", { id: "robot-back", onclick: () => go({ robot: null }) }, "◀ back to the run")),
    el("p", { id: "robot-info" }, `${robot.revoked_at ? "revoked " + localTime(robot.revoked_at) : "last seen " + localTime(robot.last_seen_at)}${robot.first_seen_at ? ", first seen " + localTime(robot.first_seen_at) : ""}; driven from ${robot.session_host || "no daemon now"}; `
      + `${robot.trials_done} done, ${robot.trials_failed} failed, ${robot.leases_expired} expired` + (mean === null ? "" : `; ${num(mean, 3)} s of robot time a result lately`) + (volts.length ? `; battery ${num(volts[0], 3)} V at its last trial` : "")),
    robot.last_refused_at ? el("p", { id: "robot-refusal", class: refusedLast(robot) ? "error" : "muted" }, `last refused ${localTime(robot.last_refused_at)}: ${robot.last_refusal}`) : el("span"),
    records.length ? trialsTable(records, true) : el("p", { class: "muted" }, "no attempt yet"),
  ];
}

async function renderDetail(run, runs) {
  const [generations, best, inFlight, kind] = await Promise.all([
    api("GET", `/api/v1/runs/${run.id}/generations`),
    run.best ? api("GET", `/api/v1/runs/${run.id}/individuals/${run.best.individual_id}`) : Promise.resolve(null),
    api("GET", `/api/v1/runs/${run.id}/in-flight`),
    kindOf(run.robot_kind),
  ]);
  const tab = VIEWS.some(([v]) => v === view.tab) ? view.tab : "overview";
  const fsm = tab === "overview" && best && best.fsm ? await fsmSections(run, best) : null;
  const maze = tab === "overview" && best && !best.fsm && run.robot_kind === "rcx-wallfollower" ? await mazeSection(run) : null;
  const control = (action) => {
    const button = el("button", { id: "control-" + action, onclick: async () => { try { await api("POST", `/api/v1/runs/${run.id}/${action}`); refresh(); } catch (e) { showError(e); } } }, action);
    button.disabled = !(ALLOWED[run.state] || []).includes(action);
    return button;
  };
  const options = Object.entries(run.kind_options || {}).map(([k, v]) => `${k} ${typeof v === "object" ? JSON.stringify(v) : v}`).join(", ");
  const target = run.target_fitness === null || run.target_fitness === undefined ? "" : `, target ${run.direction === "minimize" ? "≤" : "≥"} ${num(run.target_fitness)}`;
  const body = tab === "individuals" ? await individualsView(run, generations)
    : tab === "trials" ? await trialsView(run)
    : tab === "events" ? await eventsView(run)
    : tab === "config" ? configView(run)
    : tab === "compare" ? await compareView(run, runs)
    : tab === "surrogate" ? await surrogateView(run)
    : overview(run, generations, best, inFlight, kind, fsm, maze, tab === "overview" ? await poseCardSection(run) : null);
  const focused = document.activeElement && document.activeElement.id && $("#detail").contains(document.activeElement) ? document.activeElement : null;
  // Only what a person types: a slider's position belongs to its widget, which keeps its own.
  const caret = focused && focused.tagName === "INPUT" && (focused.type === "text" || focused.type === "number") ? { value: focused.value } : null;
  $("#detail").replaceChildren(
    el("h2", {}, `Run ${run.id} ${run.name ? "“" + run.name + "”" : ""} — `, el("span", { class: "state " + run.state, id: "run-state" }, run.state)),
    el("p", {}, control("pause"), control("resume"), control("cancel")),
    el("p", { class: "muted", id: "run-info" }, `${run.robot_kind}${options ? ` (${options})` : ""}, ${run.optimizer}, ${run.direction}${target}, seed ${run.seed}, ${run.trial_seconds} s trials; ${run.generation_label}` + (run.end_reason ? `; ${run.end_reason}` : "")),
    el("nav", { id: "tabs" }, ...VIEWS.filter(([v]) => v !== "surrogate" || run.surrogate.enabled || tab === "surrogate").map(([v, label]) => el("button", { class: "tab" + (v === tab ? " active" : ""), "data-view": v, onclick: () => go({ tab: v }) }, label))),
    el("div", { id: "view-" + tab }, ...body),
  );
  if (fsm) fsm.after();
  // The refresh rebuilds the panel every 2 s: what the operator was typing in keeps its focus and text.
  const again = focused && document.getElementById(focused.id);
  if (again) {
    if (caret && again.value !== caret.value) { again.value = caret.value; again.dispatchEvent(new Event("input")); }  // its checks run again
    again.focus();
  }
}

// One refresh at a time: a click during a slow one (a comparison, the surrogate's scatter) runs right after it, not beside it.
let refreshing = false, refreshAgain = false;
async function refresh() {
  if (refreshing) { refreshAgain = true; return; }
  refreshing = true;
  try { await refreshOnce(); } finally {
    refreshing = false;
    if (refreshAgain) { refreshAgain = false; refresh(); }
  }
}
async function refreshOnce() {
  if (!$("#token").value.trim()) { $("#status").textContent = "enter the operator token"; $("#detail").replaceChildren(el("p", { class: "muted" }, "enter the operator token to see the runs")); return; }
  try {
    const [runs, robots] = await Promise.all([api("GET", "/api/v1/runs"), api("GET", "/api/v1/robots")]);
    if (selected === null && runs.length) { selected = view.run = runs[runs.length - 1].id; writeHash(); }
    renderRuns(runs);
    renderRobots(robots);
    // An archived run or robot is off the lists but still reachable by a link (or a trial's "measured by"): looked up only then.
    const run = runs.find((r) => r.id === selected) || (selected === null || view.robot ? null : await api("GET", `/api/v1/runs/${selected}`).catch((e) => { if (e.status === 404) return null; throw e; }));
    const archivedRobot = view.robot && !robots.some((r) => r.name === view.robot);
    if (view.robot) $("#detail").replaceChildren(...await robotView(archivedRobot ? [...robots, ...await api("GET", "/api/v1/robots?archived=only")] : robots));
    else if (run) await renderDetail(run, runs);
    else $("#detail").replaceChildren(el("p", { class: "muted", id: "no-run" }, runs.length ? `no run ${selected}: select one` : "no runs yet: start one below"));
    $("#error").textContent = "";
    $("#status").textContent = "updated " + new Date().toLocaleTimeString();
  } catch (e) {
    showError(e);
  }
}

$("#create").addEventListener("click", async () => {
  try {
    const run = await api("POST", "/api/v1/runs", JSON.parse($("#config").value));
    go({ run: run.id, tab: "overview", robot: null });
  } catch (e) { showError(e); }
});

refresh();
setInterval(refresh, 2000);
