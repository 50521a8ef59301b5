// Glue between the console's HTTP API and the page. The figures are made in Python
// (guidectl/console/plots.py); this only streams samples into their data source,
// fills the panel and sends the operator's requests.
"use strict";

const token = new URLSearchParams(window.location.search).get("token");
const live = { source: null, xrange: null, guidePoint: null, samples: 0, lastT: null, sampleHz: 20, state: null };
const exp = { bode: null, id: null, last: null, timer: null }; // the experiment shown
window.consoleExperiment = exp; // read by the browser tests
window.consoleLive = live; // read by the browser tests

const $ = (id) => document.getElementById(id);
const fmt = (v, d = 3) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));
const num = (v) => (v === null || v === undefined ? NaN : v);

function message(text, ok) {
  const m = $("message");
  m.textContent = text;
  m.className = ok ? "ok" : "";
}

async function post(path, body, show = true) {
  const headers = { "Content-Type": "application/json" };
  if (token) headers["Authorization"] = "Bearer " + token;
  let r;
  try {
    r = await fetch(path, { method: "POST", headers, body: JSON.stringify(body) });
  } catch (e) {
    message("request failed: " + e, false);
    return null;
  }
  const data = await r.json().catch(() => ({}));
  if (!r.ok) {
    message(r.status + " " + (data.error || r.statusText), false);
    return null;
  }
  message(path + " ok", true);
  if (show) showState(data);
  return data;
}

function showSample(s) {
  $("mode").textContent = s.mode;
  for (const b of document.querySelectorAll("#mode-keys button")) {
    b.classList.toggle("active", b.dataset.mode === s.mode);
  }
  $("v-t").textContent = fmt(s.t, 2);
  $("v-error").textContent = fmt(s.error_mm);
  $("v-true").textContent = fmt(s.true_error_mm);
  $("v-edges").textContent = (s.edges_mm || []).map((v) => fmt(v, 2)).join(" ");
  $("v-command").textContent = fmt(s.command_mm);
  $("v-stroke").textContent = fmt(s.stroke_mm);
  $("v-limits").textContent = (s.limits_mm || []).map((v) => fmt(v, 2)).join(" … ");
  $("v-speed").textContent = fmt(s.speed_m_s);
  $("v-tension").textContent = fmt(s.tension_n, 1);
  $("v-gp").textContent = fmt(s.guide_point_mm) + " / " + fmt(s.deadband_mm);
  $("jog").textContent = fmt(s.jog_mm_s, 2);
  if (live.guidePoint && s.guide_point_mm !== null) live.guidePoint.location = s.guide_point_mm;
  const f = $("faults");
  f.innerHTML = "";
  const faults = s.faults || [];
  if (faults.length === 0) {
    f.innerHTML = '<span class="lamp ok">no fault</span>';
  }
  for (const name of faults) {
    const l = document.createElement("span");
    l.className = "lamp fault";
    l.textContent = name;
    f.appendChild(l);
  }
}

function showState(st) {
  live.state = st;
  if (st.seq) showSample(st);
  $("recording").textContent = st.recording === null ? "none" : st.recording ? "recording" : "stopped";
  $("cycle-log").textContent = st.cycle_log || "";
  $("rig").textContent = st.rig ? (st.rig.rig || "") + " · " + (st.rig.link || "") : "";
  const sel = $("controller");
  if (sel.options.length === 0) {
    for (const c of st.controllers) sel.add(new Option(c, c));
  }
  if (document.activeElement !== sel) sel.value = st.controller;
  const gp = $("guide-point"), db = $("deadband");
  if (document.activeElement !== gp && gp.value === "") gp.value = fmt(st.guide_point_mm);
  if (document.activeElement !== db && db.value === "") db.value = fmt(st.deadband_mm);
  const ev = $("events");
  ev.innerHTML = "";
  for (const e of (st.events || []).slice(-50).reverse()) {
    const li = document.createElement("li");
    li.textContent = fmt(e.t, 3) + " s " + e.name + " " + (e.detail || "");
    ev.appendChild(li);
  }
  const d = st.design || {};
  const rows = [
    ["controller in use", st.controller],
    ["phase margin", fmt(d.phase_margin_deg, 1) + " deg"],
    ["gain margin", fmt(d.gain_margin_db, 1) + " dB"],
    ["crossover", fmt(d.crossover_hz, 2) + " Hz"],
    ["peak sensitivity", fmt(d.peak_sensitivity, 2)],
  ];
  $("design").innerHTML = rows.map((r) => "<tr><th>" + r[0] + "</th><td>" + r[1] + "</td></tr>").join("");
}

function addSamples(samples) {
  if (!live.source || samples.length === 0) return;
  const cols = { t: [], error: [], true_error: [], y: [], edge1: [], edge2: [], edge3: [],
    edge4: [], command: [], stroke: [], lo: [], hi: [], speed: [], tension: [] };
  for (const s of samples) {
    cols.t.push(s.t);
    cols.error.push(num(s.error_mm));
    cols.true_error.push(num(s.true_error_mm));
    cols.y.push(num(s.y_mm));
    for (let i = 0; i < 4; i++) cols["edge" + (i + 1)].push(num((s.edges_mm || [])[i]));
    cols.command.push(num(s.command_mm));
    cols.stroke.push(num(s.stroke_mm));
    cols.lo.push(num((s.limits_mm || [])[0]));
    cols.hi.push(num((s.limits_mm || [])[1]));
    cols.speed.push(num(s.speed_m_s));
    cols.tension.push(num(s.tension_n));
  }
  live.source.stream(cols, Math.round(60 * live.sampleHz) + 1);
  live.samples += samples.length;
  const last = samples[samples.length - 1];
  live.lastT = last.t;
  showSample(last);
}

function connect() {
  const es = new EventSource("/api/stream");
  es.onopen = () => { $("conn").textContent = "live"; $("conn").className = "lamp ok"; };
  es.onmessage = (ev) => addSamples(JSON.parse(ev.data));
  es.addEventListener("end", () => {
    $("conn").textContent = "loop ended"; $("conn").className = "lamp fault"; es.close();
  });
  es.onerror = () => { $("conn").textContent = "reconnecting…"; $("conn").className = "lamp"; };
}

async function refresh() {
  try {
    const r = await fetch("/api/state");
    showState(await r.json());
  } catch (e) {
    /* shown by the stream's lamp */
  }
}

function jogSpeed() { return Math.abs(parseFloat($("jog-speed").value) || 0); }

function wire() {
  for (const b of document.querySelectorAll("#mode-keys button")) {
    b.onclick = () => post("/api/mode", { mode: b.dataset.mode });
  }
  $("jog-plus").onclick = () => post("/api/jog", { mm_s: jogSpeed() });
  $("jog-minus").onclick = () => post("/api/jog", { mm_s: -jogSpeed() });
  $("jog-stop").onclick = () => post("/api/jog", { mm_s: 0 });
  $("set-guide-point").onclick = () => post("/api/guide-point", { mm: parseFloat($("guide-point").value) });
  $("set-deadband").onclick = () => post("/api/deadband", { mm: parseFloat($("deadband").value) });
  $("set-controller").onclick = () => post("/api/controller", { controller: $("controller").value });
  $("log-start").onclick = () => post("/api/log", { record: true });
  $("log-stop").onclick = () => post("/api/log", { record: false });
  $("window").onchange = () => { if (live.xrange) live.xrange.follow_interval = parseFloat($("window").value); };
  if (!token) message("read-only: open the link with ?token= to control the loop", false);
}

// -- experiments: hil sweep / hil bench in their own process, polled while they run --

function showExperiment(e) {
  exp.last = e;
  $("exp-status").textContent = e.status;
  $("exp-progress").textContent = (e.done ?? 0) + " / " + (e.total ?? "?") +
    (e.kind === "sweep" ? " points" : " scenarios") + " · " + fmt(e.elapsed_s, 1) + " s";
  $("exp-out").textContent = e.out ? "results: " + e.out : e.error ? "error: " + e.error : e.id;
  $("exp-title").textContent = "Experiment " + e.id + (e.title ? " · " + e.title : "");
  if (e.kind === "sweep" && exp.bode) {
    const pts = e.points || [];
    exp.bode.data = {
      wT1: pts.map((p) => p.wT1), mag_db: pts.map((p) => num(p.mag_db)),
      phase_deg: pts.map((p) => num(p.phase_deg)),
      theory_mag_db: pts.map((p) => num(p.theory_mag_db)),
      theory_phase_deg: pts.map((p) => num(p.theory_phase_deg)),
    };
  }
  if (e.kind === "bench") {
    const body = $("verdicts").tBodies[0];
    body.innerHTML = "";
    for (const v of e.verdicts || []) {
      const tr = body.insertRow();
      tr.insertCell().textContent = v.name;
      const c = tr.insertCell();
      c.textContent = v.passed ? "PASS" : "FAIL";
      c.className = v.passed ? "pass" : "fail";
      const ok = v.checks.filter((k) => k.passed).length;
      tr.insertCell().textContent = ok + "/" + v.checks.length +
        v.checks.filter((k) => !k.passed).map((k) => " · " + k.check + ": " + k.detail).join("") +
        (v.error ? " · error: " + v.error : "");
    }
  }
}

async function pollExperiment() {
  if (!exp.id) return;
  try {
    const r = await fetch("/api/experiments/" + encodeURIComponent(exp.id));
    const e = await r.json();
    if (r.ok) showExperiment(e);
    if (!r.ok || !(e.status === "running" || e.status === "cancelling")) {
      clearInterval(exp.timer);
      exp.timer = null;
    }
  } catch (err) {
    /* the next poll tries again */
  }
}

function follow(id) {
  exp.id = id;
  if (exp.timer) clearInterval(exp.timer);
  exp.timer = setInterval(pollExperiment, 500);
  pollExperiment();
}

function sweepBody() {
  const points = $("exp-points").value.split(",").map((v) => v.trim()).filter((v) => v !== "").map(Number);
  return {
    experiment: $("exp-experiment").value, points,
    cycles: parseInt($("exp-cycles").value, 10), min_time: parseFloat($("exp-min-time").value),
    settle_t1: parseFloat($("exp-settle-t1").value),
  };
}

async function startExperiment() {
  const kind = $("exp-kind").value;
  const body = kind === "sweep" ? sweepBody()
    : { scenarios: Array.from($("exp-scenarios").selectedOptions).map((o) => o.value) };
  if (exp.bode) exp.bode.data = { wT1: [], mag_db: [], phase_deg: [], theory_mag_db: [], theory_phase_deg: [] };
  $("verdicts").tBodies[0].innerHTML = "";
  const e = await post("/api/experiments/" + kind, body, false);
  if (e) follow(e.id);
}

async function setupExperiments() {
  const kindChanged = () => {
    $("exp-sweep").hidden = $("exp-kind").value !== "sweep";
    $("exp-bench").hidden = $("exp-kind").value !== "bench";
  };
  $("exp-kind").onchange = kindChanged;
  $("exp-start").onclick = startExperiment;
  $("exp-cancel").onclick = () => {
    if (exp.id) post("/api/experiments/" + encodeURIComponent(exp.id) + "/cancel", {}, false).then(pollExperiment);
  };
  const r = await fetch("/api/experiments");
  if (!r.ok) { $("experiment-box").hidden = true; return; }
  const info = await r.json();
  for (const x of info.sweep_experiments) $("exp-experiment").add(new Option(x, x));
  for (const x of info.scenarios) $("exp-scenarios").add(new Option(x, x));
  kindChanged();
  const shown = info.running || (info.experiments[0] && info.experiments[0].id);
  if (shown) follow(shown);
}

async function main() {
  wire();
  const r = await fetch("/api/plot");
  const plot = await r.json();
  await Bokeh.embed.embed_item(plot.item, "plots");
  const doc = Bokeh.documents[Bokeh.documents.length - 1];
  live.source = doc.get_model_by_name("live");
  live.xrange = doc.get_model_by_name("xrange");
  live.guidePoint = doc.get_model_by_name("guide_point");
  await Bokeh.embed.embed_item(plot.bode, "bode");
  exp.bode = Bokeh.documents[Bokeh.documents.length - 1].get_model_by_name("bode");
  await setupExperiments();
  $("window").value = String(plot.window_s);
  await refresh();
  if (live.state) live.sampleHz = live.state.sample_hz;
  connect();
  setInterval(refresh, 1000);
}

main();
