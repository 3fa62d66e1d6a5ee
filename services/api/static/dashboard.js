// Settle dashboard: plain JS, no build step, no external resources (the machine is offline).
"use strict";

const $ = (id) => document.getElementById(id);
const DEFAULT_SPEC = {
  name: "dashboard job",
  axis: { machine: "wb-ref", axis: "x" },
  task: { distance_m: 0.002, move_time_s: 0.01, dwell_s: 0.015, e_b_m: 1e-6 },
  budget: { max_experiments: 60, max_experiments_per_tau: 20 },
  baselines: ["fba"],
};
// the runner's event kinds, sent as named SSE events (EventSource's onmessage sees none of them)
const EVENT_KINDS = ["snapshot", "state", "phase", "frf", "baseline", "experiment", "iteration", "tau_step", "result", "dropped"];
let currentJob = null;
let stream = null;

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
  const body = text ? JSON.parse(text) : null;
  if (!res.ok) {
    const d = body && body.detail;
    const msg = Array.isArray(d) ? d.map((e) => e.loc.join(".") + ": " + e.msg).join("; ") : d;
    throw new Error(res.status + " " + (msg || res.statusText));
  }
  return body;
}
function cell(tr, text) { const td = document.createElement("td"); td.textContent = text; tr.appendChild(td); return td; }

async function refreshHealth() {
  try {
    const h = await api("/health");
    $("health").textContent = `${h.status} · ${h.axes_alive} axes · ${h.jobs} jobs` + (h.auth ? " · auth" : "");
  } catch (e) { $("health").textContent = e.message; }
}

async function refreshAxes() {
  const tbody = $("axes").querySelector("tbody");
  try {
    const axes = await api("/axes");
    tbody.replaceChildren();
    for (const a of axes) {
      const tr = document.createElement("tr");
      cell(tr, a.machine); cell(tr, a.axis); cell(tr, a.busy ? "busy " + (a.job_id || "(FRF)") : "idle");
      tbody.appendChild(tr);
    }
    if (!axes.length) { const tr = document.createElement("tr"); cell(tr, "no axes up"); tbody.appendChild(tr); }
  } catch (e) { tbody.innerHTML = ""; const tr = document.createElement("tr"); cell(tr, e.message).className = "error"; tbody.appendChild(tr); }
}

async function refreshJobs() {
  const tbody = $("jobs").querySelector("tbody");
  try {
    const jobs = await api("/jobs");
    tbody.replaceChildren();
    for (const j of jobs) {
      const tr = document.createElement("tr");
      if (j.id === currentJob) tr.className = "selected";
      cell(tr, j.id); cell(tr, `${j.machine}/${j.axis}`); cell(tr, j.state); cell(tr, j.experiments);
      const b = document.createElement("button"); b.textContent = "open"; b.onclick = () => openJob(j.id);
      cell(tr, "").appendChild(b);
      tbody.appendChild(tr);
    }
  } catch (e) { tbody.innerHTML = ""; const tr = document.createElement("tr"); cell(tr, e.message).className = "error"; tbody.appendChild(tr); }
}

function logEvent(text) {
  const pre = $("events");
  pre.textContent += text + "\n";
  pre.scrollTop = pre.scrollHeight;
}

// EventSource cannot send an Authorization header: with a token, read the stream with fetch.
function follow(jobId) {
  if (stream) stream.close();
  const url = `/jobs/${encodeURIComponent(jobId)}/events`;
  // a reader that is behind gets progress events coalesced (data.coalesced of them in one):
  // refresh the experiment list every ten experiments by index, not on index % 10
  let listed = -1;
  const onData = (data) => {
    const ev = JSON.parse(data);
    const d = ev.data || ev;
    const more = d.coalesced > 1 ? ` (+${d.coalesced - 1} more)` : "";
    const what = ev.kind === "experiment" ? `#${d.index} ${d.status} t_s ${d.settling_ms == null ? "—" : d.settling_ms.toFixed(2) + " ms"}${more}`
      : ev.kind === "phase" ? d.phase : ev.kind === "state" ? d.state + (d.error ? " " + d.error : "")
      : ev.kind ? JSON.stringify(d).slice(0, 120) : "state " + ev.state;
    logEvent(`${ev.kind || "snapshot"}: ${what}`);
    if (ev.kind === "experiment" && d.index - listed >= 10) { listed = d.index; loadExperiments(currentJob); }
  };
  const onEnd = () => { logEvent("— end of stream —"); refreshJobs(); loadExperiments(jobId); };
  if (!token()) {
    const es = new EventSource(url);
    for (const kind of EVENT_KINDS) es.addEventListener(kind, (ev) => onData(ev.data));
    es.addEventListener("end", () => { es.close(); onEnd(); });
    es.onerror = () => { es.close(); };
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
        for (const line of block.split("\n")) {
          if (line.startsWith("event:")) event = line.slice(6).trim();
          else if (line.startsWith("data:")) data.push(line.slice(5).trim());
        }
        if (event === "end") { onEnd(); return; }
        if (data.length) onData(data.join("\n"));
      }
    }
  }).catch(() => {});
}

async function openJob(jobId) {
  currentJob = jobId;
  $("job-id").textContent = jobId;
  $("events").textContent = "";
  $("log-link").href = `/jobs/${encodeURIComponent(jobId)}/log`;
  follow(jobId);
  refreshJobs();
  loadExperiments(jobId);
}

async function loadExperiments(jobId) {
  const sel = $("experiments");
  try {
    const exps = await api(`/jobs/${encodeURIComponent(jobId)}/experiments`);
    sel.replaceChildren();
    for (const x of exps) {
      const o = document.createElement("option");
      o.value = x.experiment_id;
      const s = x.metrics && x.metrics.worst_settling_time_s;
      const ts = s == null ? "—" : (1e3 * s).toFixed(2) + " ms";
      o.textContent = `#${x.index} ${x.experiment_id} ${x.status} t_s ${ts}`;
      sel.appendChild(o);
    }
  } catch (e) { sel.replaceChildren(); }
}

async function plotExperiment(jobId, eid) {
  const tr = await api(`/jobs/${encodeURIComponent(jobId)}/experiments/${encodeURIComponent(eid)}`);
  drawTrace($("plot"), tr.t, tr.e, tr.e_b_m);
  $("plot-caption").textContent = `${eid}: servo error e (µm) over t (ms), bound ±${tr.e_b_m ? (1e6 * tr.e_b_m).toFixed(2) : "?"} µm`;
}

function drawTrace(canvas, t, e, eb) {
  const g = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, L = 60, R = 10, T = 10, B = 30;
  g.clearRect(0, 0, W, H);
  if (!t || !t.length) return;
  const ys = e.map((v) => (v == null ? 0 : v * 1e6));
  let lim = eb ? 4 * eb * 1e6 : Math.max(...ys.map(Math.abs));
  lim = Math.max(lim, 1e-3);
  const t0 = t[0] * 1e3, t1 = t[t.length - 1] * 1e3;
  const X = (v) => L + ((v - t0) / (t1 - t0 || 1)) * (W - L - R);
  const Y = (v) => T + (1 - (Math.max(-lim, Math.min(lim, v)) + lim) / (2 * lim)) * (H - T - B);
  g.strokeStyle = "#999"; g.lineWidth = 1; g.strokeRect(L, T, W - L - R, H - T - B);
  g.fillStyle = "#333"; g.font = "11px sans-serif";
  for (const v of [-lim, 0, lim]) { g.fillText(v.toFixed(2), 4, Y(v) + 4); }
  g.fillText(t0.toFixed(0) + " ms", L, H - 10); g.fillText(t1.toFixed(0) + " ms", W - R - 50, H - 10);
  if (eb) {
    g.strokeStyle = "#d33"; g.setLineDash([5, 4]);
    for (const v of [-eb * 1e6, eb * 1e6]) { g.beginPath(); g.moveTo(L, Y(v)); g.lineTo(W - R, Y(v)); g.stroke(); }
    g.setLineDash([]);
  }
  g.strokeStyle = "#1f5fbf"; g.beginPath();
  for (let i = 0; i < t.length; i++) {
    const x = X(t[i] * 1e3), y = Y(ys[i]);
    if (i === 0) g.moveTo(x, y); else g.lineTo(x, y);
  }
  g.stroke();
}

async function startJob() {
  $("start-status").textContent = "";
  $("start-status").className = "";
  try {
    const spec = JSON.parse($("spec").value);
    const job = await api("/jobs", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(spec) });
    $("start-status").textContent = "started " + job.id;
    openJob(job.id);
  } catch (e) { $("start-status").textContent = e.message; $("start-status").className = "error"; }
}

async function jobAction(action) {
  if (!currentJob) return;
  try { await api(`/jobs/${encodeURIComponent(currentJob)}/${action}`, { method: "POST" }); logEvent("→ " + action); }
  catch (e) { logEvent("! " + e.message); }
  refreshJobs();
}

// the log link must carry the token too: download through fetch when one is set
$("log-link").addEventListener("click", async (ev) => {
  if (!token() || !currentJob) return;
  ev.preventDefault();
  const res = await fetch(`/jobs/${encodeURIComponent(currentJob)}/log`, { headers: headers() });
  const url = URL.createObjectURL(await res.blob());
  const a = document.createElement("a"); a.href = url; a.download = currentJob + ".mcap"; a.click();
  URL.revokeObjectURL(url);
});

$("spec").value = JSON.stringify(DEFAULT_SPEC, null, 2);
$("token").value = token();
$("token").addEventListener("change", () => { sessionStorage.setItem("settle-token", $("token").value); refreshAll(); });
$("refresh").onclick = () => refreshAll();
$("start").onclick = startJob;
$("experiments").addEventListener("change", (ev) => { if (currentJob) plotExperiment(currentJob, ev.target.value).catch((e) => { $("plot-caption").textContent = e.message; }); });
for (const b of document.querySelectorAll("#job-actions button")) b.onclick = () => jobAction(b.dataset.action);

function refreshAll() { refreshHealth(); refreshAxes(); refreshJobs(); }
refreshAll();
// deep link: #job=<id>&exp=<experiment id> opens the job and plots that experiment
const link = new URLSearchParams(location.hash.slice(1));
if (link.get("job")) {
  openJob(link.get("job"));
  if (link.get("exp")) plotExperiment(link.get("job"), link.get("exp")).catch((e) => { $("plot-caption").textContent = e.message; });
}
setInterval(refreshAll, 5000);
