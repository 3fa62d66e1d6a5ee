// Settle dashboard: plain JS, no build step, charts with the vendored uPlot, no external resources
// (line-side PCs are offline). Network answers and server-sent events only update `model`; a
// 100 ms timer renders the parts marked dirty, so a flat-out job (hundreds of events a second)
// costs one small render per tick, never one per event. Experiments are fetched incrementally
// (/jobs/{id}/live?since=N).
"use strict";

const $ = (id) => document.getElementById(id);
const FINAL = new Set(["done", "failed", "cancelled"]);
const LIVE = new Set(["queued", "running", "paused", "waiting_for_axis"]);
// which control each state allows (the manager answers 409 to the others)
const ALLOWED = {
  queued: ["pause", "cancel"], running: ["pause", "cancel"], waiting_for_axis: ["pause", "cancel"],
  paused: ["resume", "cancel"], interrupted: ["resume"], failed: ["resume"], done: [], cancelled: [],
};
const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"];
const EVENT_KINDS = ["snapshot", "state", "phase", "frf", "baseline", "experiment", "iteration", "tau_step", "result", "dropped"];
const POLL_MS = 500;
const PAGE_ROWS = 25;
const JOBS_PAGE = 12;

const model = {
  jobId: null, job: null, eb: null, rows: [], next: 0, version: 0, iterations: [], itNext: 0, tauSteps: [],
  verdicts: null, loop: null, loopAt: 0, bode: null, trace: null, traceId: null, rate: [],
  sort: { key: "index", dir: 1 }, page: 0, jobsOffset: 0, jobsTotal: 0, jobs: [], axes: [],
  streamCount: 0, renderMaxMs: {},
};
const dirty = new Set();
const charts = {};
let stream = null;
let pollTimer = null;
let polling = false;
let generation = 0; // bumps when another job is opened: stale answers are dropped

// ------------------------------------------------------------------ HTTP
function token() { return sessionStorage.getItem("settle-token") || ""; }
function headers(extra) {
  const h = Object.assign({}, extra || {});
  if (token()) h["Authorization"] = "Bearer " + token();
  return h;
}
async function api(path, opts) {
  const o = Object.assign({}, opts || {});
  o.headers = headers(o.headers);
  const res = await fetch(path, o);
  const text = await res.text();
  let body = null;
  try { body = text ? JSON.parse(text) : null; } catch (e) { body = { detail: text }; }
  if (!res.ok) {
    const d = body && body.detail;
    const msg = Array.isArray(d) ? d.map((e) => (e.loc || []).join(".") + ": " + e.msg).join("; ") : d;
    throw new Error(res.status + " " + (msg || res.statusText));
  }
  return body;
}
const enc = encodeURIComponent;

// ------------------------------------------------------------------ formatting
const fmt = (v, d = 2) => (v == null || !isFinite(v) ? "—" : Number(v).toFixed(d));
const ms = (s, d = 2) => (s == null ? "—" : (1e3 * s).toFixed(d) + " ms");
const um = (m, d = 3) => (m == null ? "—" : (1e6 * m).toFixed(d));
function sig(v) {
  if (v == null || !isFinite(v)) return "—";
  const a = Math.abs(v);
  return a !== 0 && (a >= 1e5 || a < 1e-3) ? v.toExponential(4) : Number(v.toPrecision(6)).toString();
}
function settlingText(r) {
  if (r.status !== "ok") return r.status + (r.reason ? ": " + r.reason : "");
  if (!r.settled) return "not settled (> " + ms(r.window_s, 0) + ")";
  return ms(r.settling_s, 3);
}
function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text != null) e.textContent = text;
  if (cls) e.className = cls;
  return e;
}
function row(cells) {
  const tr = document.createElement("tr");
  for (const c of cells) tr.appendChild(c instanceof Node ? wrapTd(c) : el("td", c));
  return tr;
}
function wrapTd(node) { const td = document.createElement("td"); td.appendChild(node); return td; }

// ------------------------------------------------------------------ charts
function width(id) { return Math.max(280, $(id).parentElement.clientWidth - 8); }
function chart(id, opts, data) {
  if (!charts[id]) {
    charts[id] = new uPlot(Object.assign({ width: width(id), height: opts.height || 240 }, opts), data, $(id));
  } else {
    charts[id].setData(data);
  }
  return charts[id];
}
function dropChart(id) { if (charts[id]) { charts[id].destroy(); delete charts[id]; } }
const axis = (label, extra) => Object.assign({ label, stroke: "#333", grid: { stroke: "#eee" }, ticks: { stroke: "#ddd" } }, extra || {});
const line = (label, stroke, extra) => Object.assign({ label, stroke, width: 1.3, points: { show: false } }, extra || {});
const dots = (label, stroke) => ({ label, stroke, fill: stroke, paths: () => null, points: { show: true, size: 4, fill: stroke } });
// only a change of width resizes the charts (the page's height changes with every table row)
let mainWidth = 0;
new ResizeObserver((entries) => {
  const w = Math.round(entries[0].contentRect.width);
  if (w === mainWidth) return;
  mainWidth = w;
  for (const [id, c] of Object.entries(charts)) c.setSize({ width: width(id), height: c.height });
}).observe(document.querySelector("main"));

// vertical lines at x values (settling instants), drawn on the chart's canvas
function vlines(getXs) {
  return (u) => {
    const ctx = u.ctx;
    ctx.save();
    ctx.setLineDash([4, 3]);
    ctx.lineWidth = 1.2;
    for (const [x, color] of getXs()) {
      if (x == null) continue;
      const px = u.valToPos(x, "x", true);
      if (px < u.bbox.left || px > u.bbox.left + u.bbox.width) continue;
      ctx.strokeStyle = color;
      ctx.beginPath(); ctx.moveTo(px, u.bbox.top); ctx.lineTo(px, u.bbox.top + u.bbox.height); ctx.stroke();
    }
    ctx.restore();
  };
}

// ------------------------------------------------------------------ render (≤ 10 per second)
function mark(...parts) { for (const p of parts) dirty.add(p); }
// Charts of a live job redraw at most once a second, the table and job facts at most 4 times:
// a redraw is the costly part (paint and compositing of the canvases), not the data.
const MIN_INTERVAL_MS = { rows: 1000, iterations: 1000, table: 250, job: 250 };
const lastDrawn = {};
function due(part, now) {
  const live = model.job && LIVE.has(model.job.state);
  if (!live || now - (lastDrawn[part] || 0) >= (MIN_INTERVAL_MS[part] || 0)) { lastDrawn[part] = now; return true; }
  return false;
}
function render() {
  if (!dirty.size) return;
  const now = performance.now();
  const parts = new Set();
  for (const p of dirty) if (due(p, now)) parts.add(p);
  for (const p of parts) dirty.delete(p);
  if (!parts.size) return;
  if (parts.has("rows")) parts.add("table").add("job");
  const steps = [["axes", renderAxes], ["jobs", renderJobs], ["rows", renderBest], ["job", renderJob],
    ["iterations", renderJ], ["loop", renderLoop], ["bode", renderBode], ["table", renderTable], ["trace", renderTrace]];
  for (const [part, fn] of steps) {
    if (!parts.has(part)) continue;
    const t = performance.now();
    try { fn(); } catch (e) { console.error(e); }
    // the longest of each render step, for tests and tuning (script only: uPlot draws in a
    // microtask after the step, the canvases are rasterised at the end of the task)
    model.renderMaxMs[part] = Math.max(model.renderMaxMs[part] || 0, Math.round(performance.now() - t));
  }
  // the whole tick with uPlot's drawing (queued after the charts' own microtasks)
  queueMicrotask(() => { model.renderMaxMs.tick = Math.max(model.renderMaxMs.tick || 0, Math.round(performance.now() - now)); });
}
setInterval(render, 100);

function renderAxes() {
  const tbody = $("axes").querySelector("tbody");
  tbody.replaceChildren();
  if (model.axesError) { tbody.appendChild(row([el("span", model.axesError, "error")])); return; }
  if (!model.axes.length) { tbody.appendChild(row(["no axis node is up"])); return; }
  for (const a of model.axes) {
    let st;
    if (a.job_id) { st = el("a", "job " + a.job_id); st.href = "#job=" + enc(a.job_id); }
    else st = el("span", a.busy ? "measuring FRF" : "idle");
    const b = el("button", "measure FRF");
    b.type = "button";
    b.disabled = a.busy;
    b.onclick = () => measureFrf(a.machine, a.axis, b);
    tbody.appendChild(row([a.machine + "/" + a.axis, st, b]));
  }
}

function renderJobs() {
  const tbody = $("jobs").querySelector("tbody");
  tbody.replaceChildren();
  for (const j of model.jobs) {
    const a = el("a", j.name ? `${j.name} · ${j.id}` : j.id);
    a.href = "#job=" + enc(j.id);
    const tr = row([a, el("span", j.state, "badge s-" + j.state), String(j.experiments)]);
    if (j.id === model.jobId) tr.className = "selected";
    tbody.appendChild(tr);
  }
  if (!model.jobs.length) tbody.appendChild(row([model.jobsError || "no jobs"]));
  const last = Math.min(model.jobsOffset + JOBS_PAGE, model.jobsTotal);
  $("jobs-total").textContent = model.jobsTotal ? `(${model.jobsTotal})` : "";
  $("jobs-page").textContent = model.jobsTotal ? `${model.jobsOffset + 1}–${last}` : "";
  $("jobs-prev").disabled = model.jobsOffset === 0;
  $("jobs-next").disabled = last >= model.jobsTotal;
}

function eta(job) {
  const p = job.progress || {};
  const r = model.rate;
  if (job.state !== "running" || p.phase !== "esc" || r.length < 2) return null;
  const [t0, n0] = r[0], [t1, n1] = r[r.length - 1];
  if (n1 <= n0 || t1 <= t0) return null;
  const left = (p.max_experiments || 0) - (p.experiments || 0);
  return left > 0 ? left / ((n1 - n0) / ((t1 - t0) / 1e3)) : 0;
}

function renderJob() {
  const job = model.job;
  const allowed = new Set(job ? ALLOWED[job.state] || [] : []);
  for (const b of document.querySelectorAll("#job-actions button")) b.disabled = !allowed.has(b.dataset.action);
  if (!job) return;
  const p = job.progress || {};
  $("job-id").textContent = (job.name ? job.name + " · " : "") + job.id;
  $("job-state").textContent = job.state;
  $("job-state").className = "badge s-" + job.state;
  $("log-link").href = `/jobs/${enc(job.id)}/log`;
  $("job-link").href = "#job=" + enc(job.id);
  const budget = p.max_experiments || (job.spec.budget || {}).max_experiments || 0;
  const n = p.experiments || 0;
  const frac = budget ? Math.min(1, n / budget) : 0;
  const done = job.state === "done";
  $("progress-bar").style.transform = `scaleX(${done ? 1 : frac.toFixed(4)})`;
  $("progress-bar").className = "s-" + job.state;
  const fs = model.fs || 10000;
  const tau = p.tau_lo != null ? `τ ∈ [${p.tau_lo}, ${p.tau_hi ?? "end"}] samples = [${fmt(1e3 * p.tau_lo / fs)}, ${p.tau_hi == null ? "end" : fmt(1e3 * p.tau_hi / fs)}] ms` : "τ interval: not yet";
  const e = eta(job);
  $("progress-text").textContent = `${n} / ${budget} ${tunerLabel(job)} experiments · phase ${p.phase || "—"} · ${tau}` + (e != null ? ` · ETA ${e.toFixed(0)} s` : "");
  $("progress").setAttribute("aria-valuenow", String(n));
  const v = model.verdicts;
  const cert = v && Object.keys(v.certificate || {}).length
    ? " · certificate " + Object.entries(v.certificate).map(([k, c]) => `${k} ${c}`).join(", ") : "";
  const facts = [
    [`best ${tunerLabel(job)} settling time so far`, model.bestEsc == null ? "—" : fmt(model.bestEsc, 3) + " ms"],
    ["J* (current DIRECT run)", p.j_best_m == null ? "—" : um(p.j_best_m) + " µm"],
    ["e_b", model.eb == null ? "—" : um(model.eb, 2) + " µm"],
    ["experiments on the axis", String((p.executed || 0) + (p.replayed || 0))],
    ["FRF checks", v ? `${v.accepted} feasible, ${v.rejected} rejected${cert}` : "—"],
  ];
  $("job-facts").replaceChildren(...facts.map(([k, val]) => { const s = el("span"); s.append(el("b", k + ": "), val); return s; }));
  $("job-error").textContent = job.error || "";
  renderResult(job.result);
  renderTauSteps();
}

function renderResult(result) {
  const box = $("result-table");
  const key = result ? model.jobId : null;
  if (box.dataset.key === String(key)) return;
  box.dataset.key = String(key);
  box.replaceChildren();
  if (!result || !result.controllers) return;
  const t = el("table");
  t.id = "result";
  // the validation window (validation_dwell_s) and the task's own dwell, whose shorter rest a
  // loop's slow tail carries into the next move (README, the dwell carry-over)
  t.appendChild(row(["controller", "worst settling time (validation)", "on the task's dwell", "tuning experiments", "validation"].map((h) => el("th", h))));
  for (const [name, c] of Object.entries(result.controllers)) {
    const ts = c.worst_settling_ms == null && c.status === "not run" ? "not run: " + (c.reason || "")
      : validatedText(c.worst_settling_ms, c.censored);
    let v = "—";
    if (c.validation_id) { v = el("a", "trace"); v.href = `#job=${enc(result.job_id)}&exp=${enc(c.validation_id)}`; }
    t.appendChild(row([name, ts, validatedText(c.task_settling_ms, c.task_censored), String(c.experiments ?? 0), v]));
  }
  box.appendChild(t);
  if (!model.resultShownAt) model.resultShownAt = Date.now();
  const reductions = (prefix) => Object.entries(result).filter(([k, x]) => k.startsWith(prefix) && x != null)
    .map(([k, x]) => `${x} % vs ${k.slice(prefix.length).toUpperCase()}`).join(", ");
  const red = reductions("reduction_vs_"), task = reductions("reduction_task_vs_");
  if (red) box.appendChild(el("div", `${result.tuned || "ESC"} settling-time reduction: ` + red + (task ? `; on the task's dwell: ${task}` : ""), "facts"));
}

// the tuner's name as the result gives it, or as the spec asks for it while the job runs
const TUNER_NAMES = { esc: "ESC", cmaes: "CMA-ES", direct: "DIRECT" };
function tunerLabel(job) {
  if (job.result && job.result.tuned) return job.result.tuned;
  const t = ((job.spec || {}).controller || {}).tuner;
  return TUNER_NAMES[t || "esc"] || String(t);
}

// a validated settling time (ms): censored = still outside the bound when its window ended
function validatedText(v, censored) {
  if (v == null) return "—";
  return censored ? "not settled (≥ " + fmt(v) + " ms)" : fmt(v, 3) + " ms";
}

function renderTauSteps() {
  const steps = model.tauSteps;
  const box = $("tau-steps");
  const key = model.jobId + ":" + steps.length;
  if (box.dataset.key === key) return;
  box.dataset.key = key;
  box.replaceChildren();
  if (!steps.length) return;
  const t = el("table");
  t.appendChild(row(["τ step", "τ (samples)", "τ (ms)", "J* (µm)", "J* ≤ bound", "interval after", "experiments"].map((h) => el("th", h))));
  const fs = model.fs || 10000;
  steps.forEach((s, i) => t.appendChild(row([String(i + 1), String(s.tau), fmt(1e3 * s.tau / fs), um(s.j_star),
    s.reached ? "yes" : "no", `[${s.tau_lo}, ${s.tau_hi}]`, String(s.experiments)])));
  box.appendChild(el("h3", "J* per τ step (bisection)"));
  box.appendChild(t);
}

function renderBest() {
  const esc = model.rows.filter((r) => r && r.kind === "esc");
  const x = [], each = [], again = [], best = [];
  let b = null;
  for (const r of esc) {
    const v = r.settled && r.settling_s != null ? 1e3 * r.settling_s : null;
    // a repeat (the tuner's confirmation of its best controllers) is drawn apart and does not
    // move "best so far": the tuner judges a confirmed controller by its worst measurement
    if (r.repeat_of != null) { each.push(null); again.push(v); }
    else { each.push(v); again.push(null); if (v != null) b = b == null ? v : Math.min(b, v); }
    x.push(r.esc_count);
    best.push(b);
  }
  model.bestEsc = b;
  chart("chart-best", {
    height: 220, scales: { x: { time: false } },
    axes: [axis("tuning experiments"), axis("settling time (ms)")],
    series: [{ label: "experiment" }, dots("settled experiment", "#9ecae1"), dots("repeat (confirmation)", "#fd8d3c"),
      line("best so far", "#08519c", { width: 2, paths: uPlot.paths.stepped({ align: 1 }) })],
  }, [x, each, again, best]);
  $("exp-count").textContent = `(${model.rows.length})`;
}

function renderJ() {
  const its = model.iterations;
  const x = its.map((i) => i[0]);
  const j = its.map((i) => (i[1] == null || i[1] <= 0 ? null : 1e6 * i[1]));
  const tau = its.map((i) => i[2]);
  const target = (model.job && model.job.result && model.job.result.tuner) ? model.job.result.tuner.e_b_m : model.eb;
  chart("chart-j", {
    height: 220, scales: { x: { time: false }, y: { distr: 3 }, tau: {} },
    axes: [axis("tuning experiments"), axis("J* (µm)"), axis("τ (samples)", { side: 1, scale: "tau", grid: { show: false } })],
    series: [{ label: "experiments" }, line("J*", "#d62728", { points: { show: true, size: 3 } }),
      line("tuner bound", "#333", { dash: [5, 4] }), line("τ", "#2ca02c", { scale: "tau", paths: uPlot.paths.stepped({ align: 1 }) })],
  }, [x, j, x.map(() => (target == null ? null : 1e6 * target)), tau]);
}

function renderBode() {
  const b = model.bode;
  if (!b) return;
  $("bode-caption").textContent = "Measured plant FRF P = y/u (m/N), " + b.source;
  const f = b.frequencies_hz;
  const log = { x: { time: false, distr: 3 } };
  chart("chart-bode-mag", { height: 170, scales: log, legend: { show: false }, axes: [axis(""), axis("|P| (dB re 1 m/N)")],
    series: [{ label: "f (Hz)" }, line("|P|", "#1f77b4")] }, [f, b.magnitude_db]);
  chart("chart-bode-phase", { height: 150, scales: log, legend: { show: false }, axes: [axis("frequency (Hz)"), axis("∠P (deg)")],
    series: [{ label: "f (Hz)" }, line("∠P", "#1f77b4")] }, [f, b.phase_deg]);
}

function renderLoop() {
  const L = model.loop;
  if (!L) return;
  $("loop-source").textContent = L.frf ? "" : "(no FRF logged yet)";
  // an FRF measured from the axes panel stays on the Bode chart until another job is opened
  if (L.frf && !model.bodeFromAxis) { model.bode = Object.assign({ source: "from the job's log" }, L.frf); renderBode(); }
  const names = Object.keys(L.controllers || {});
  // Nyquist: uPlot's x/y mode, one [re, im] series per controller, the bound circle and -1
  const ph = Array.from({ length: 121 }, (_, i) => (2 * Math.PI * i) / 120);
  const circle = [ph.map((a) => -1 + L.circle_radius * Math.cos(a)), ph.map((a) => L.circle_radius * Math.sin(a))];
  const nyq = [null, circle, [[-1], [0]]];
  const nyqSeries = [{}, line("|S| bound circle", "#333", { dash: [5, 4] }), dots("−1", "#000")];
  names.forEach((n, i) => { const c = L.controllers[n]; nyq.push([c.l_re, c.l_im]); nyqSeries.push(line(n, COLORS[i % COLORS.length], { width: 1.5 })); });
  const marks = names.length ? L.controllers[names[0]].marks : [];
  dropChart("chart-nyquist"); // series count depends on the job
  chart("chart-nyquist", {
    mode: 2, height: 380,
    scales: { x: { time: false, auto: false, range: [-3, 1.5] }, y: { auto: false, range: [-2.5, 2] } },
    axes: [axis("Re L"), axis("Im L")], series: nyqSeries, legend: { live: false },
    hooks: { draw: [(u) => {
      const ctx = u.ctx; ctx.save(); ctx.fillStyle = "#444"; ctx.font = `${11 * devicePixelRatio}px sans-serif`;
      const labelled = [];
      for (const m of marks) {
        const px = u.valToPos(m.re, "x", true), py = u.valToPos(m.im, "y", true);
        if (px < u.bbox.left || px > u.bbox.left + u.bbox.width || py < u.bbox.top || py > u.bbox.top + u.bbox.height) continue;
        ctx.beginPath(); ctx.arc(px, py, 3 * devicePixelRatio, 0, 2 * Math.PI); ctx.fill();
        // a label only where it does not cover an earlier one (the marks crowd near -1)
        if (labelled.some(([x, y]) => Math.abs(x - px) < 45 * devicePixelRatio && Math.abs(y - py) < 14 * devicePixelRatio)) continue;
        labelled.push([px, py]);
        ctx.fillText(m.f_hz >= 1000 ? Math.round(m.f_hz / 100) / 10 + " kHz" : Math.round(m.f_hz) + " Hz", px + 5, py - 4);
      }
      ctx.restore();
    }] },
  }, nyq);
  // |S| over frequency with the bound
  if (L.frf) {
    const f = L.frf.frequencies_hz;
    const data = [f, f.map(() => L.modulus_margin_db)];
    const series = [{ label: "f (Hz)" }, line("bound", "#333", { dash: [5, 4] })];
    names.forEach((n, i) => { data.push(L.controllers[n].s_db); series.push(line(n, COLORS[i % COLORS.length])); });
    dropChart("chart-sens");
    chart("chart-sens", { height: 260, scales: { x: { time: false, distr: 3 } }, axes: [axis("frequency (Hz)"), axis("|S| (dB)")], series }, data);
  }
  renderValidation();
  renderBestController();
}

async function renderValidation() {
  const L = model.loop;
  const val = Object.entries(L.controllers || {}).filter(([, c]) => c.experiment_id);
  const gen = generation;
  const traces = await Promise.all(val.map(([, c]) => traceOf(c.experiment_id).catch(() => null)));
  if (gen !== generation) return;
  const ok = val.map(([n], i) => [n, traces[i]]).filter(([, t]) => t && t.t.length);
  if (!ok.length) return;
  const longest = ok.reduce((a, [, t]) => (t.t.length > a.length ? t.t : a), []);
  const x = longest.map((v) => 1e3 * v);
  const eb = ok[0][1].e_b_m;
  const data = [x, x.map(() => 1e6 * eb), x.map(() => -1e6 * eb)];
  const series = [{ label: "t (ms)" }, line("+e_b", "#333", { dash: [5, 4] }), line("−e_b", "#333", { dash: [5, 4] })];
  const instants = [];
  ok.forEach(([n, t], i) => {
    const c = COLORS[i % COLORS.length];
    data.push(x.map((_, k) => (k < t.e.length && t.e[k] != null ? 1e6 * t.e[k] : null)));
    series.push(line(`${n} (${t.settling_s == null ? "not settled" : ms(t.settling_s, 2)})`, c));
    for (const s of t.settled_at_s) instants.push([s == null ? null : 1e3 * s, c]);
  });
  dropChart("chart-val");
  chart("chart-val", {
    height: 300, scales: { x: { time: false }, y: { auto: false, range: [-10 * 1e6 * eb, 10 * 1e6 * eb] } },
    axes: [axis("time t (ms)"), axis("error e (µm)")], series, hooks: { draw: [vlines(() => instants)] },
  }, data);
}

const traceCache = new Map();
async function traceOf(eid) {
  const key = model.jobId + "/" + eid;
  if (!traceCache.has(key)) {
    traceCache.set(key, api(`/jobs/${enc(model.jobId)}/traces/${enc(eid)}`).catch((e) => { traceCache.delete(key); throw e; }));
    if (traceCache.size > 40) traceCache.delete(traceCache.keys().next().value);
  }
  return traceCache.get(key);
}

function bestController() {
  const L = model.loop;
  if (!L || !L.controllers) return null;
  // the loop data names the tuned controller (ESC, CMA-ES, DIRECT, ...; while the job runs its
  // best tuning experiment so far)
  return L.tuned != null && L.controllers[L.tuned] ? [L.tuned, L.controllers[L.tuned]] : null;
}

function renderBestController() {
  const b = bestController();
  const tbody = $("best-params").querySelector("tbody");
  tbody.replaceChildren();
  for (const id of ["best-copy", "best-download"]) $(id).disabled = !b;
  if (!b) { $("best-drive").textContent = "—"; $("best-name").textContent = ""; return; }
  const [name, c] = b;
  $("best-name").textContent = `${name} · ${c.experiment_id}`;
  (c.theta || []).forEach((v, i) => tbody.appendChild(row([c.theta_names[i] || "θ" + i, sig(v), c.theta_units[i] || ""])));
  if (c.pid) ["kp", "ki", "kd", "f (low-pass)"].forEach((n, i) =>
    tbody.appendChild(row([n + " (PID form)", sig(c.pid[i]), ["N/m", "N/(m s)", "N s/m", "Hz"][i]])));
  const facts = [
    ["peak |S|", `${fmt(c.peak_s_db)} dB at ${fmt(c.peak_s_hz, 0)} Hz (bound ${fmt(model.loop.modulus_margin_db)} dB: ${c.meets_bound ? "met" : "NOT met"})`],
    ["crossover", c.crossover_hz == null ? "—" : fmt(c.crossover_hz, 1) + " Hz"],
    ["response", c.response],
  ];
  const conf = confirmationOf(c.theta);
  if (conf) facts.unshift(["measured in tuning", conf.settling_ms.map((v) => (v == null ? "not settled" : fmt(v, 3))).join(", ") + " ms (the worst is the tuner's figure)"]);
  if (c.task_settling_ms != null) facts.unshift(["on the task's dwell", c.task_censored ? "not settled" : fmt(c.task_settling_ms, 3) + " ms"]);
  if (c.worst_settling_ms != null) facts.unshift(["validated settling time", c.censored ? "not settled" : fmt(c.worst_settling_ms, 3) + " ms"]);
  $("best-facts").replaceChildren(...facts.map(([k, v]) => { const s = el("div"); s.append(el("b", k + ": "), v); return s; }));
  $("best-drive").textContent = JSON.stringify(driveJson(name, c), null, 1);
}
// the tuner's confirmation of this controller (its search experiment and repeats), if any
function confirmationOf(theta) {
  const t = model.job && model.job.result && model.job.result.tuner;
  if (!t || !t.confirmations || !theta) return null;
  return t.confirmations.find((k) => k.theta.length === theta.length && k.theta.every((v, i) => v === theta[i])) || null;
}
function driveJson(name, c) {
  return { job_id: model.jobId, controller: name, experiment_id: c.experiment_id, theta_names: c.theta_names,
    theta: c.theta, theta_units: c.theta_units, pid_kp_ki_kd_f: c.pid, drive: c.drive };
}

function filteredRows() {
  const kind = $("f-kind").value, res = $("f-result").value, text = $("f-text").value.trim().toLowerCase();
  const out = model.rows.filter((r) => r && (!kind || (kind === "repeat" ? r.repeat_of != null : r.kind === kind))
    && (!res || (res === "settled" ? r.settled : res === "unsettled" ? r.status === "ok" && !r.settled : r.status !== "ok"))
    && (!text || r.experiment_id.toLowerCase().includes(text)));
  const { key, dir } = model.sort;
  // "not settled" sorts after every settled time, whichever the direction
  const val = (r) => (key === "settling_s" ? (r.settled ? r.settling_s : Infinity) : r[key]);
  out.sort((a, b) => {
    const va = val(a), vb = val(b);
    if (va == null && vb == null) return a.index - b.index;
    if (va == null) return 1;
    if (vb == null) return -1;
    return (va < vb ? -1 : va > vb ? 1 : a.index - b.index) * dir;
  });
  return out;
}

function renderTable() {
  const rows = filteredRows();
  const pages = Math.max(1, Math.ceil(rows.length / PAGE_ROWS));
  model.page = Math.min(model.page, pages - 1);
  const start = model.page * PAGE_ROWS;
  const shown = rows.slice(start, start + PAGE_ROWS);
  const sigOf = (r) => `${r.index}:${r.status}:${r.settling_s}:${r.j_m}`;
  const signature = [model.jobId, model.traceId, rows.length, model.sort.key, model.sort.dir, model.page,
    $("f-kind").value, $("f-result").value, $("f-text").value, ...shown.map(sigOf)].join("|");
  if (signature === model.tableSignature) return;
  model.tableSignature = signature;
  const tbody = $("experiments").querySelector("tbody");
  const frag = document.createDocumentFragment();
  for (const r of shown) {
    const a = el("a", "#" + r.index);
    a.href = `#job=${enc(model.jobId)}&exp=${enc(r.experiment_id)}`;
    a.title = r.experiment_id;
    const theta = (r.theta || []).map((v, i) => `${r.theta_names[i] || "θ" + i}=${sig(v)}`).join(" ");
    const kindCell = r.repeat_of == null ? r.kind : el("span", `repeat of #${r.repeat_of}`, "repeat");
    const tr = row([a, kindCell, r.status, el("span", settlingText(r), r.settled ? "" : "muted"), um(r.j_m),
      r.tau_samples == null ? "—" : String(r.tau_samples), um(r.max_abs_e_m, 2), el("span", theta, "theta")]);
    tr.dataset.eid = r.experiment_id;
    if (r.experiment_id === model.traceId) tr.className = "selected";
    frag.appendChild(tr);
  }
  tbody.replaceChildren(frag);
  $("exp-page").textContent = `${rows.length ? start + 1 : 0}–${Math.min(start + PAGE_ROWS, rows.length)} of ${rows.length}`;
  $("exp-prev").disabled = model.page === 0;
  $("exp-next").disabled = model.page >= pages - 1;
  for (const th of $("experiments").querySelectorAll("th[data-key]")) {
    th.classList.toggle("sorted", th.dataset.key === model.sort.key);
    th.dataset.dir = th.dataset.key === model.sort.key ? (model.sort.dir > 0 ? "▲" : "▼") : "";
  }
}

function renderTrace() {
  const t = model.trace;
  if (!t) return;
  const x = t.t.map((v) => 1e3 * v);
  const eb = t.e_b_m;
  const lim = eb ? 10 * 1e6 * eb : null;
  const instants = t.settled_at_s.map((s) => [s == null ? null : 1e3 * s, "#2ca02c"]).concat(t.t_m_s.map((s) => [1e3 * s, "#999"]));
  dropChart("chart-trace");
  chart("chart-trace", {
    height: 280, scales: Object.assign({ x: { time: false }, u: {} }, lim ? { y: { auto: false, range: [-lim, lim] } } : {}),
    axes: [axis("time t (ms)"), axis("error e (µm)"), axis("command u (N)", { side: 1, scale: "u", grid: { show: false } })],
    series: [{ label: "t (ms)" }, line("e", "#1f77b4"), line("+e_b", "#333", { dash: [5, 4] }), line("−e_b", "#333", { dash: [5, 4] }),
      line("u", "#bbb", { scale: "u", width: 1 })],
    hooks: { draw: [vlines(() => instants)] },
  }, [x, t.e.map((v) => (v == null ? null : 1e6 * v)), x.map(() => (eb ? 1e6 * eb : null)), x.map(() => (eb ? -1e6 * eb : null)), t.u]);
  const r = model.rows.find((q) => q && q.experiment_id === t.experiment_id);
  const theta = (t.theta || []).map((v, i) => `${t.theta_names[i]} = ${sig(v)}`).join(", ");
  $("trace-caption").textContent = `${t.experiment_id} (${t.status}): ` + (r ? settlingText(r) : (t.settling_s == null ? "not settled" : ms(t.settling_s, 3)))
    + `; end of motion grey, settling instants green, ±e_b = ±${um(eb, 2)} µm` + (theta ? `; ${theta}` : "");
}

// ------------------------------------------------------------------ data flow
async function refreshHealth() {
  try {
    const h = await api("/health");
    $("health").textContent = `${h.status} · ${h.axes_alive} axes · ${h.jobs} jobs` + (h.auth ? " · auth" : "");
  } catch (e) { $("health").textContent = e.message; }
}
async function refreshAxes() {
  try { model.axes = await api("/axes"); model.axesError = ""; } catch (e) { model.axes = []; model.axesError = e.message; }
  mark("axes");
}
async function refreshJobs() {
  try {
    const q = $("job-search").value.trim();
    const page = await api(`/jobs/search?q=${enc(q)}&offset=${model.jobsOffset}&limit=${JOBS_PAGE}`);
    model.jobs = page.jobs; model.jobsTotal = page.total; model.jobsError = "";
  } catch (e) { model.jobs = []; model.jobsError = e.message; }
  mark("jobs");
}

async function measureFrf(machine, ax, button) {
  button.disabled = true;
  $("axis-status").textContent = `measuring the FRF of ${machine}/${ax} …`;
  try {
    const frf = await api(`/axes/${enc(machine)}/${enc(ax)}/frf`, { method: "POST", headers: { "Content-Type": "application/json" }, body: "{}" });
    model.bodeFromAxis = true;
    model.bode = Object.assign({ source: `axis ${machine}/${ax} measured ${new Date().toLocaleTimeString()} (${frf.status})` }, frf);
    $("axis-status").textContent = `FRF of ${machine}/${ax}: ${frf.status}, ${frf.frequencies_hz.length} lines (plotted under Loop analysis)`;
    mark("bode");
  } catch (e) { $("axis-status").textContent = e.message; }
  refreshAxes();
}

function openJob(jobId) {
  if (jobId === model.jobId) return;
  generation++;
  Object.assign(model, { jobId, job: null, eb: null, rows: [], next: 0, version: 0, iterations: [], itNext: 0, tauSteps: [],
    verdicts: null, loop: null, loopAt: 0, loopFinal: false, trace: null, traceId: null, rate: [], page: 0,
    pendingExp: null, pollAgain: false, resultShownAt: null, bestEsc: null, tableSignature: null,
    bodeFromAxis: false });
  for (const id of ["chart-nyquist", "chart-sens", "chart-val", "chart-trace"]) dropChart(id);
  $("trace-caption").textContent = "Click an experiment to plot its error trace";
  follow(jobId);
  poll();
  mark("jobs", "rows", "iterations", "job", "table");
}

// one request in flight at a time; live jobs every POLL_MS, and at once when an event says so
async function poll() {
  if (polling || !model.jobId) { if (polling) model.pollAgain = true; return; }
  polling = true;
  clearTimeout(pollTimer);
  const gen = generation, jobId = model.jobId;
  try {
    const live = await api(`/jobs/${enc(jobId)}/live?since=${model.next}&version=${model.version}&iterations_since=${model.itNext}`);
    if (gen !== generation) return;
    applyLive(live);
    const final = !LIVE.has(live.job.state);
    const esc = (live.job.progress || {}).experiments || 0;
    // the loop view changes with the baselines, the best experiment and the result
    if (final ? !model.loopFinal : performance.now() - model.loopAt > 3000 && live.rows.length) {
      model.loopAt = performance.now();
      model.loopFinal = final;
      const loop = await api(`/jobs/${enc(jobId)}/loop`);
      if (gen !== generation) return;
      // redraw only when a controller came or went (a new baseline, a better tuning experiment)
      const key = (l) => JSON.stringify([!!l.frf, Object.entries(l.controllers || {}).map(([n, c]) => [n, c.experiment_id])]);
      const changed = !model.loop || key(model.loop) !== key(loop);
      model.loop = loop;
      model.fs = ((live.job.result || {}).fs_hz) || (Object.values(loop.controllers || {})[0] || {}).drive?.fs_hz || model.fs;
      if (changed) mark("loop");
    }
    if (final) model.rate = [];
    else { model.rate.push([performance.now(), esc]); while (model.rate.length > 20) model.rate.shift(); }
  } catch (e) {
    if (gen === generation) { $("job-error").textContent = e.message; }
  } finally {
    polling = false;
  }
  if (gen !== generation) return;
  if (model.pollAgain) { model.pollAgain = false; poll(); return; }
  if (model.job && LIVE.has(model.job.state)) pollTimer = setTimeout(poll, POLL_MS);
}

function applyLive(live) {
  model.job = live.job;
  model.eb = live.e_b_m;
  for (const r of live.rows) model.rows[r.index] = r;
  model.next = live.next;
  model.version = live.version;
  if (live.iterations.length) {
    // the server sends the last point of each run of equal (experiments, tau); a run can span
    // two answers, so the first new point may replace the model's last one
    const its = model.iterations;
    for (const p of live.iterations) {
      const last = its[its.length - 1];
      if (last && last[0] === p[0] && last[2] === p[2]) its[its.length - 1] = p; else its.push(p);
    }
    mark("iterations");
  }
  model.itNext = live.iterations_next;
  model.tauSteps = live.tau_steps;
  model.verdicts = live.verdicts;
  if (live.rows.length) mark("rows");
  mark("job");
  if (model.pendingExp) { const eid = model.pendingExp; model.pendingExp = null; openTrace(eid); }
}

// server-sent events: counters into the model, and a poll when the job's state or phase moves
function onEvent(ev) {
  model.streamCount++;
  const d = ev.data || {};
  const job = model.job;
  if (ev.kind === "experiment" && job) {
    const p = job.progress;
    if (d.experiment_id && d.experiment_id.includes("-esc-")) p.experiments = (p.experiments || 0) + (d.replayed ? 0 : 1);
    mark("job");
    if (!model.pollQueued) { model.pollQueued = true; setTimeout(() => { model.pollQueued = false; poll(); }, POLL_MS); }
  } else if (ev.kind === "iteration" && job) {
    job.progress.j_best_m = d.j_best;
    mark("job");
  } else if (ev.kind === "state" || ev.kind === "phase" || ev.kind === "result" || ev.kind === "baseline" || ev.kind === "tau_step") {
    if (ev.kind === "state" && job) { job.state = d.state; mark("job"); }
    // the event carries the whole result: shown on the next tick, not after a round trip (the
    // server is busiest when a job ends: its loop view is computed then)
    if (ev.kind === "result" && job && d.controllers) { job.result = d; mark("job"); }
    poll();
  }
}

// EventSource cannot send an Authorization header: with a token, read the stream with fetch.
function follow(jobId) {
  if (stream) stream.close();
  stream = null;
  const url = `/jobs/${enc(jobId)}/events`;
  const onData = (data) => { try { const ev = JSON.parse(data); if (ev.kind) onEvent(ev); } catch (e) { /* a snapshot */ } };
  const onEnd = () => { if (jobId === model.jobId) { poll(); refreshJobs(); refreshAxes(); } };
  if (!token()) {
    const es = new EventSource(url);
    for (const kind of EVENT_KINDS) es.addEventListener(kind, (ev) => onData(ev.data));
    es.addEventListener("end", () => { es.close(); onEnd(); });
    es.onerror = () => es.close();
    stream = es;
    return;
  }
  const ctrl = new AbortController();
  stream = { close: () => ctrl.abort() };
  fetch(url, { headers: headers(), signal: ctrl.signal }).then(async (res) => {
    const reader = res.body.getReader();
    const dec = new TextDecoder();
    let buf = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buf += dec.decode(value, { stream: true });
      let i;
      while ((i = buf.indexOf("\n\n")) >= 0) {
        const block = buf.slice(0, i); buf = buf.slice(i + 2);
        let event = "message"; const data = [];
        for (const l of block.split("\n")) {
          if (l.startsWith("event:")) event = l.slice(6).trim();
          else if (l.startsWith("data:")) data.push(l.slice(5).trim());
        }
        if (event === "end") { onEnd(); return; }
        if (data.length) onData(data.join("\n"));
      }
    }
  }).catch(() => {});
}

async function openTrace(eid) {
  if (!model.jobId) return;
  model.traceId = eid;
  mark("table");
  try {
    const t = await traceOf(eid);
    if (model.traceId !== eid) return;
    model.trace = t;
    mark("trace");
    $("trace-figure").scrollIntoView({ block: "nearest" });
  } catch (e) { $("trace-caption").textContent = e.message; }
}

async function jobAction(action) {
  if (!model.jobId) return;
  for (const b of document.querySelectorAll("#job-actions button")) b.disabled = true;
  try { model.job = await api(`/jobs/${enc(model.jobId)}/${action}`, { method: "POST" }); $("job-error").textContent = ""; }
  catch (e) { $("job-error").textContent = e.message; }
  mark("job");
  poll();
  refreshJobs();
}

async function loadDefaultSpec() {
  try { $("spec").value = JSON.stringify(await api("/jobs/demo-spec"), null, 2); $("spec").scrollTop = 0; }
  catch (e) { $("start-status").textContent = "demo spec: " + e.message; }
}
async function startJob() {
  $("start-status").textContent = ""; $("start-status").className = "";
  try {
    const spec = JSON.parse($("spec").value);
    const job = await api("/jobs", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(spec) });
    $("start-status").textContent = "started " + job.id;
    $("new-job").hidden = true;
    location.hash = "job=" + enc(job.id);
    refreshJobs(); refreshAxes();
  } catch (e) { $("start-status").textContent = e.message; $("start-status").className = "error"; }
}

// deep links: #job=<id> opens a job, #job=<id>&exp=<experiment id> also plots that experiment
function route() {
  const link = new URLSearchParams(location.hash.slice(1));
  const job = link.get("job"), exp = link.get("exp");
  if (job) openJob(job);
  if (job && exp) { if (model.job) openTrace(exp); else model.pendingExp = exp; }
}

// ------------------------------------------------------------------ wiring
$("token").value = token();
$("token").addEventListener("change", () => { sessionStorage.setItem("settle-token", $("token").value); refreshAll(); loadDefaultSpec(); });
$("new-job-open").onclick = () => {
  $("new-job").hidden = false;
  const spec = $("spec");
  spec.focus(); spec.setSelectionRange(0, 0); spec.scrollTop = 0;
};
$("new-job-close").onclick = () => { $("new-job").hidden = true; };
$("spec-reset").onclick = loadDefaultSpec;
$("start").onclick = startJob;
for (const b of document.querySelectorAll("#job-actions button")) b.onclick = () => jobAction(b.dataset.action);
let searchTimer = null;
$("job-search").addEventListener("input", () => { clearTimeout(searchTimer); searchTimer = setTimeout(() => { model.jobsOffset = 0; refreshJobs(); }, 250); });
$("jobs-prev").onclick = () => { model.jobsOffset = Math.max(0, model.jobsOffset - JOBS_PAGE); refreshJobs(); };
$("jobs-next").onclick = () => { model.jobsOffset += JOBS_PAGE; refreshJobs(); };
for (const id of ["f-kind", "f-result", "f-text"]) $(id).addEventListener("input", () => { model.page = 0; mark("table"); });
$("exp-prev").onclick = () => { model.page = Math.max(0, model.page - 1); mark("table"); };
$("exp-next").onclick = () => { model.page++; mark("table"); };
for (const th of $("experiments").querySelectorAll("th[data-key]")) {
  th.onclick = () => {
    const k = th.dataset.key;
    model.sort = { key: k, dir: model.sort.key === k ? -model.sort.dir : 1 };
    mark("table");
  };
}
$("experiments").querySelector("tbody").addEventListener("click", (ev) => {
  const tr = ev.target.closest("tr");
  if (!tr || !tr.dataset.eid || ev.target.closest("a")) return;
  location.hash = `job=${enc(model.jobId)}&exp=${enc(tr.dataset.eid)}`;
});
$("best-copy").onclick = async () => {
  const b = bestController();
  if (!b) return;
  try { await navigator.clipboard.writeText(JSON.stringify(driveJson(...b), null, 2)); $("best-copy-status").textContent = "copied"; }
  catch (e) { $("best-copy-status").textContent = "copy failed: " + e.message; }
};
$("best-download").onclick = () => {
  const b = bestController();
  if (!b) return;
  const url = URL.createObjectURL(new Blob([JSON.stringify(driveJson(...b), null, 2)], { type: "application/json" }));
  const a = document.createElement("a"); a.href = url; a.download = `${model.jobId}-${b[0]}.json`.replace(/[^\w.-]+/g, "_"); a.click();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
};
// the log link must carry the token too: download through fetch when one is set
$("log-link").addEventListener("click", async (ev) => {
  if (!token() || !model.jobId) return;
  ev.preventDefault();
  const res = await fetch(`/jobs/${enc(model.jobId)}/log`, { headers: headers() });
  const url = URL.createObjectURL(await res.blob());
  const a = document.createElement("a"); a.href = url; a.download = model.jobId + ".mcap"; a.click();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
});
window.addEventListener("hashchange", route);

function refreshAll() { refreshHealth(); refreshAxes(); refreshJobs(); }
refreshAll();
loadDefaultSpec();
mark("job");
route();
setInterval(refreshAll, 4000);
// for tests and the curious: the render cost and how many events arrived
window.settleDashboard = { model, charts };

// ------------------------------------------------------------------ fleets (issue 16)
// newest first from GET /fleets; a row links to the fleet's record and, once reported, its PNG
async function refreshFleets() {
  const body = $("fleets").querySelector("tbody");
  let fleets = [];
  try { fleets = await api("/fleets"); $("fleets-status").textContent = ""; }
  catch (e) { $("fleets-status").textContent = e.message; return; }
  $("fleets-total").textContent = fleets.length ? `(${fleets.length})` : "";
  const rows = await Promise.all(fleets.slice(0, 20).map(async (f) => {
    const tr = document.createElement("tr");
    const a = el("a", f.name ? `${f.name} · ${f.id}` : f.id);
    a.href = `/fleets/${enc(f.id)}`;
    const first = el("td"); first.appendChild(a);
    const p = f.progress || {};
    let medians = "—";
    if (f.state === "done") {
      try {
        const s = (await api(`/fleets/${enc(f.id)}`)).report.summary;
        const m = (d) => (s[d] && s[d].median_ms != null ? s[d].median_ms.toFixed(2) : "not settled");
        medians = `${m("ESC")} / ${s.common ? m("common") : "—"} ms`;
      } catch (e) { medians = e.message; }
    }
    const last = el("td", medians);
    if (f.state === "done") {
      const img = el("a", " plot"); img.href = `/fleets/${enc(f.id)}/plot`; last.appendChild(img);
    }
    tr.append(first, el("td", f.state + (p.phase ? ` (${p.phase})` : "")), el("td", `${p.done || 0}/${p.jobs || 0}`), last);
    return tr;
  }));
  body.replaceChildren(...rows);
}
refreshFleets();
setInterval(refreshFleets, 4000);
