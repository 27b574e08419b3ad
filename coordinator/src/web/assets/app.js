// fetalfarm's pages: plain JavaScript, no libraries. Each page polls the JSON API
// (docs/WEB.md) and redraws; the objective plots are inline SVG drawn here, the tracing
// plots SVG rendered by the coordinator.
"use strict";

// Errors are shown on the page too (and the browser test asserts there are none).
(function () {
  const box = () => document.getElementById("console-errors");
  function show(msg) {
    const b = box();
    if (!b) return;
    b.hidden = false;
    b.textContent += msg + "\n";
  }
  window.addEventListener("error", (e) => show("error: " + e.message));
  window.addEventListener("unhandledrejection", (e) => show("unhandled: " + (e.reason && e.reason.message || e.reason)));
})();

const POLL_MS = 2000;
const SVG_NS = "http://www.w3.org/2000/svg";
const FINAL = new Set(["done", "failed", "cancelled"]);

function $(id) { return document.getElementById(id); }

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") e.className = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children) {
    if (c === null || c === undefined) continue;
    e.append(c instanceof Node ? c : String(c));
  }
  return e;
}

function svgEl(tag, attrs) {
  const e = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  return e;
}

function setStatus(text, error) {
  const s = $("status");
  if (!s) return;
  s.textContent = text;
  s.classList.toggle("error", !!error);
}

class Unauthorized extends Error {}

async function api(path, opts) {
  const o = Object.assign({ credentials: "same-origin", headers: {} }, opts || {});
  o.headers = Object.assign({ "X-Requested-With": "fetalfarm", "Accept": "application/json" }, o.headers);
  const r = await fetch(path, o);
  if (r.status === 401) throw new Unauthorized("log in");
  if (r.status === 204) return null;
  let body = null;
  try { body = await r.json(); } catch (_) { body = null; }
  if (!r.ok) throw new Error((body && body.error) || (r.status + " " + r.statusText));
  return body;
}

function toLogin() {
  const next = location.pathname + location.search;
  location.href = "/login?next=" + encodeURIComponent(next);
}

function fmtSeconds(s) {
  if (s === null || s === undefined || !isFinite(s)) return "–";
  if (s < 60) return s.toFixed(1) + " s";
  const m = Math.floor(s / 60), r = Math.round(s - 60 * m);
  if (m < 60) return m + " min " + r + " s";
  return Math.floor(m / 60) + " h " + (m % 60) + " min";
}

function fmtNum(v, digits) {
  if (v === null || v === undefined || !isFinite(v)) return "–";
  return Number(v).toFixed(digits === undefined ? 1 : digits);
}

function fmtSci(v) {
  if (v === null || v === undefined || !isFinite(v)) return "–";
  return Number(v).toExponential(3);
}

function fmtInt(v) {
  return (v === null || v === undefined) ? "–" : Number(v).toLocaleString("en");
}

function bar(fraction, label) {
  const f = Math.max(0, Math.min(1, fraction || 0));
  const b = el("div", { class: "bar", role: "progressbar", "aria-valuemin": "0", "aria-valuemax": "100", "aria-valuenow": String(Math.round(100 * f)) });
  const fill = el("span");
  fill.style.width = (100 * f).toFixed(1) + "%";
  b.append(fill);
  return el("div", {}, b, label ? el("span", { class: "bar-label" }, label) : null);
}

function td(label, content, cls) {
  return el("td", { "data-label": label, class: cls }, content);
}

async function whoami() {
  const w = await api("/api/whoami");
  const box = $("who");
  if (box) {
    box.replaceChildren(w.user + " (" + w.role + ")");
    if (w.token_required) {
      box.append(el("button", {
        type: "button",
        onclick: async () => { await api("/api/logout", { method: "POST" }); toLogin(); },
      }, "Log out"));
    }
  }
  return w;
}

async function cancelJob(id, button) {
  if (!confirm("Cancel job " + id + "?")) return;
  button.disabled = true;
  try {
    await api("/api/jobs/" + encodeURIComponent(id) + "/cancel", { method: "POST" });
  } catch (e) {
    setStatus("Cancel failed: " + e.message, true);
    button.disabled = false;
  }
}

function cancelButton(j) {
  if (FINAL.has(j.state)) return "";
  const b = el("button", { type: "button", class: "danger" }, "Cancel");
  b.addEventListener("click", () => cancelJob(j.id, b));
  return b;
}

async function deleteJob(id, button) {
  if (!confirm("Delete job " + id + " and everything stored for it? This cannot be undone.")) return;
  button.disabled = true;
  try {
    await api("/api/jobs/" + encodeURIComponent(id) + "/delete", { method: "POST" });
    if (location.pathname !== "/") location.href = "/";
  } catch (e) {
    setStatus("Delete failed: " + e.message, true);
    button.disabled = false;
  }
}

// Cancel while a job is not ended; delete once it has.
function actionButton(j) {
  if (!FINAL.has(j.state)) return cancelButton(j);
  const b = el("button", { type: "button", class: "danger" }, "Delete");
  b.addEventListener("click", () => deleteJob(j.id, b));
  return b;
}

// Polls `f` every POLL_MS until it returns true (done); shows errors; sends to the login.
function poll(f) {
  let stopped = false;
  async function tick() {
    if (stopped) return;
    try {
      if (await f()) { stopped = true; return; }
    } catch (e) {
      if (e instanceof Unauthorized) { toLogin(); return; }
      setStatus("Error: " + e.message + " (retrying)", true);
    }
    setTimeout(tick, POLL_MS);
  }
  tick();
}

// ------------------------------------------------------------------ jobs

function jobsPage() {
  poll(async () => {
    const r = await api("/api/jobs");
    const body = $("jobs").tBodies[0];
    body.replaceChildren(...r.jobs.slice().reverse().map((j) => {
      const frac = j.stages_total ? j.stages_done / j.stages_total : 0;
      return el("tr", { "data-job": j.id, "data-state": j.state },
        td("Job", el("a", { href: "/jobs/" + encodeURIComponent(j.id) }, j.id)),
        td("Name", j.name + " · " + j.method + ", case " + j.case + ", " + j.guesses + " guesses"),
        td("State", el("span", { class: "state state-" + j.state, title: j.error || "" }, j.state)),
        td("Progress", bar(frac, j.stages_done + "/" + j.stages_total + " stages")),
        td("Forward runs", fmtInt(j.evaluations), "num"),
        td("Elapsed", fmtSeconds(j.seconds), "num"),
        td("Owner", j.owner || "–"),
        td("", actionButton(j)));
    }));
    const running = r.jobs.filter((j) => !FINAL.has(j.state)).length;
    setStatus(r.jobs.length + " jobs, " + running + " queued or running · updated " + new Date().toLocaleTimeString("en-GB"));
    return false;
  });
}

// ------------------------------------------------------------------ one job

const STAGE_CLASS = { "psi": "psi", "psi+lm": "lm", "enkf": "enkf", "enkf+lm": "lm" };

// The objective over iterations of a guess, stage after stage, on a log scale.
function objectivePlot(trace) {
  const W = 320, H = 110, L = 44, R = 6, T = 8, B = 18;
  const pts = [];
  let k = 0;
  for (const s of trace) {
    for (const v of s.values) {
      if (v !== null && isFinite(v) && v > 0) pts.push([k, Math.log10(v), s.method]);
      k += 1;
    }
  }
  const svg = svgEl("svg", { viewBox: `0 0 ${W} ${H}`, class: "objective", role: "img", "aria-label": "objective over iterations" });
  svg.append(svgEl("line", { x1: L, y1: H - B, x2: W - R, y2: H - B, class: "axis" }));
  svg.append(svgEl("line", { x1: L, y1: T, x2: L, y2: H - B, class: "axis" }));
  if (pts.length === 0) {
    const t = svgEl("text", { x: L + 8, y: H / 2 });
    t.textContent = "no iterations yet";
    svg.append(t);
    return svg;
  }
  let lo = Math.min(...pts.map((p) => p[1])), hi = Math.max(...pts.map((p) => p[1]));
  if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
  const n = Math.max(k - 1, 1);
  const x = (i) => L + (W - L - R) * i / n;
  const y = (v) => T + (H - T - B) * (hi - v) / (hi - lo);
  let start = 0;
  while (start < pts.length) {
    let end = start;
    while (end + 1 < pts.length && pts[end + 1][2] === pts[start][2]) end++;
    const seg = pts.slice(Math.max(start - 1, 0), end + 1);
    svg.append(svgEl("polyline", {
      points: seg.map((p) => x(p[0]).toFixed(1) + "," + y(p[1]).toFixed(1)).join(" "),
      fill: "none", "stroke-width": 1.8, class: STAGE_CLASS[pts[start][2]] || "psi",
    }));
    start = end + 1;
  }
  for (const [v, yy] of [[hi, T + 8], [lo, H - B]]) {
    const t = svgEl("text", { x: 2, y: yy });
    t.textContent = "1e" + v.toFixed(1);
    svg.append(t);
  }
  const t = svgEl("text", { x: W - R - 60, y: H - 4 });
  t.textContent = k + " iterations";
  svg.append(t);
  return svg;
}

function guessCard(g) {
  const stages = g.stages.map((s) => s.method + " " + fmtSci(s.objective) + " (" + s.iterations + " it., " + s.termination + ")").join("; ");
  return el("div", { class: "guess", "data-guess": String(g.guess), "data-state": g.state },
    el("h3", {}, el("span", {}, "Guess " + g.guess), el("span", { class: "state state-" + (g.state === "done" ? "done" : "running") }, g.stage + " · " + g.state)),
    bar(g.fraction, "best " + fmtSci(g.best)),
    objectivePlot(g.trace),
    stages ? el("div", { class: "meta" }, stages) : null);
}

function paramTable(rows, truthKnown) {
  const hasInt = rows.some((r) => r.interval95);
  const hasSd = rows.some((r) => r.sd_log !== null && r.sd_log !== undefined);
  const head = ["Parameter", "Free", truthKnown ? "Truth" : null, "Best estimate", truthKnown ? "Error %" : null,
    "Mean", "σ %", truthKnown ? "x̄ %" : null, hasInt ? "95% interval" : null, hasSd ? "sd (log)" : null].filter((h) => h !== null);
  const thead = el("thead", {}, el("tr", {}, ...head.map((h, i) => el("th", { class: i > 1 ? "num" : null }, h))));
  const tbody = el("tbody");
  for (const r of rows) {
    const err = (r.truth && isFinite(r.truth)) ? 100 * (r.estimate - r.truth) / r.truth : null;
    const cells = [r.name, r.free ? "yes" : "fixed"];
    if (truthKnown) cells.push(fmtSig(r.truth));
    cells.push(fmtSig(r.estimate));
    if (truthKnown) cells.push(fmtNum(err, 2));
    cells.push(fmtSig(r.mean), fmtNum(r.sigma, 2));
    if (truthKnown) cells.push(fmtNum(r.xbar, 2));
    if (hasInt) cells.push(r.interval95 ? "[" + fmtSig(r.interval95[0]) + ", " + fmtSig(r.interval95[1]) + "]" : "–");
    if (hasSd) cells.push(fmtNum(r.sd_log, 3));
    tbody.append(el("tr", { class: r.free ? null : "fixed" }, ...cells.map((c, i) => el("td", { class: i > 1 ? "num" : null }, c))));
  }
  return [thead, tbody];
}

function fmtSig(v) {
  if (v === null || v === undefined || !isFinite(v)) return "–";
  return Number(v).toPrecision(4);
}

// Any JSON (the results' identifiability section) as nested tables and lists.
function renderValue(v) {
  if (Array.isArray(v)) {
    if (v.length && v.every((x) => x && typeof x === "object" && !Array.isArray(x))) {
      const keys = [...new Set(v.flatMap((x) => Object.keys(x)))];
      return el("table", { class: "params" },
        el("thead", {}, el("tr", {}, ...keys.map((k) => el("th", {}, k)))),
        el("tbody", {}, ...v.map((x) => el("tr", {}, ...keys.map((k) => el("td", {}, renderScalar(x[k])))))));
    }
    return el("span", {}, v.map(renderScalar).join(", "));
  }
  if (v && typeof v === "object") {
    return el("dl", {}, ...Object.entries(v).flatMap(([k, x]) => [el("dt", {}, k), el("dd", {}, renderValue(x))]));
  }
  return el("span", {}, renderScalar(v));
}

function renderScalar(x) {
  if (typeof x === "number") return Number.isInteger(x) ? String(x) : fmtSig(x);
  if (x === null || x === undefined) return "–";
  if (typeof x === "object") return JSON.stringify(x);
  return String(x);
}

function jobPage() {
  const id = decodeURIComponent(location.pathname.replace(/^\/jobs\//, ""));
  document.title = "fetalfarm · " + id;
  let fitKey = null, paramKey = null, filesShown = false;
  async function drawFit(j) {
    const key = j.best ? j.best.guess + ":" + j.best.objective : null;
    if (key === fitKey && key !== null) return;
    const f = await api("/api/jobs/" + encodeURIComponent(id) + "/fit");
    const box = $("fit");
    if (!f.best) {
      $("fit-note").textContent = "No estimate yet.";
      box.replaceChildren();
      return;
    }
    fitKey = j.best ? key : null;
    $("fit-note").textContent = "Target (black) against the best estimate so far (red): guess " + f.best.guess + ", " + f.best.method + ", objective " + fmtSci(f.best.objective) + ". Observed tracings only; one cycle.";
    box.replaceChildren(...f.plots.map((p) => {
      const d = el("div", { "data-tracing": p.tracing });
      d.innerHTML = p.svg; // SVG rendered by the coordinator from its own numbers
      return d;
    }));
  }
  poll(async () => {
    const j = await api("/api/jobs/" + encodeURIComponent(id));
    $("title").textContent = j.name + " · " + j.id;
    const s = $("summary");
    s.dataset.state = j.state;
    const item = (k, v) => el("div", {}, el("span", {}, k), v);
    s.replaceChildren(...[
      item("State", el("span", { class: "state state-" + j.state }, j.state)),
      item("Progress", bar(j.stages_total ? j.stages_done / j.stages_total : 0, j.stages_done + "/" + j.stages_total + " stages")),
      item("Forward runs", fmtInt(j.evaluations)),
      item("Elapsed", fmtSeconds(j.seconds)),
      item("Method", j.method + " (" + j.metric + "), seed " + j.seed),
      item("Case", j.case + ": " + j.observed.length + " tracings"),
      item("Free parameters", j.free.length === 72 ? "all 72" : j.free.join(", ")),
      item("Owner", j.owner || "–"),
      j.error ? item("Error", j.error) : null,
      el("div", { class: "actions" }, actionButton(j)),
    ].filter((x) => x !== null));
    $("guesses").replaceChildren(...j.guess_list.map(guessCard));
    await drawFit(j);
    const pk = JSON.stringify(j.parameters);
    if (pk !== paramKey) {
      paramKey = pk;
      const t = $("params");
      if (j.parameters.length) {
        t.replaceChildren(...paramTable(j.parameters, j.truth_known));
        const n = j.guess_list.filter((g) => g.state === "done").length;
        $("params-note").textContent = "Final-stage estimates of " + n + " finished guess" + (n === 1 ? "" : "es") +
          ": best estimate (lowest objective), mean, σ (100·sd/mean)" + (j.truth_known ? ", error and x̄ (mean signed % error) against the truth" : "") + ".";
      } else {
        t.replaceChildren();
        $("params-note").textContent = "Once a guess has finished its last stage.";
      }
    }
    if (j.identifiability) {
      $("ident-section").hidden = false;
      $("ident").replaceChildren(renderValue(j.identifiability));
    }
    if (j.files.length && !filesShown) {
      filesShown = true;
      $("files").replaceChildren(...j.files.map((n) => el("li", {},
        el("a", { href: "/api/jobs/" + encodeURIComponent(id) + "/files/" + encodeURIComponent(n), download: j.id + "-" + n }, n))));
    }
    setStatus(FINAL.has(j.state) ? "Job " + j.state + "." : "Updating every " + POLL_MS / 1000 + " s · " + new Date().toLocaleTimeString("en-GB"));
    return FINAL.has(j.state) && (j.state !== "done" || filesShown);
  });
}

// ------------------------------------------------------------------ workers

function workersPage() {
  poll(async () => {
    const r = await api("/api/workers");
    $("workers").tBodies[0].replaceChildren(...r.workers.map((w) => el("tr", { "data-worker": w.id },
      td("Worker", w.name + " (" + w.id + ")"),
      td("Slots", w.slots, "num"),
      td("Running", w.running, "num"),
      td("Tasks done", fmtInt(w.tasks_done), "num"),
      td("Forward runs", fmtInt(w.evaluations), "num"),
      td("Runs/s", fmtNum(w.runs_per_second, 1), "num"),
      td("Last seen", fmtSeconds(w.last_seen_seconds) + " ago", "num"),
      td("Up", fmtSeconds(w.up_seconds), "num"))));
    setStatus(r.workers.length + " workers, " + r.slots + " slots; tasks " + r.tasks_queued + " queued, " + r.tasks_running + " running · updated " + new Date().toLocaleTimeString("en-GB"));
    return false;
  });
}

// ------------------------------------------------------------------ login

function loginPage() {
  const next = new URLSearchParams(location.search).get("next") || "/";
  const safe = next.startsWith("/") && !next.startsWith("//") ? next : "/";
  $("login").addEventListener("submit", async (e) => {
    e.preventDefault();
    setStatus("Checking…");
    try {
      await api("/api/login", {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ token: $("token").value }),
      });
      location.href = safe;
    } catch (err) {
      setStatus(err instanceof Unauthorized ? "Wrong token." : "Error: " + err.message, true);
    }
  });
}

document.addEventListener("DOMContentLoaded", async () => {
  const page = document.body.dataset.page;
  if (page === "login") { loginPage(); return; }
  try {
    await whoami();
  } catch (e) {
    if (e instanceof Unauthorized) { toLogin(); return; }
    setStatus("Error: " + e.message, true);
  }
  if (page === "jobs") jobsPage();
  else if (page === "job") jobPage();
  else if (page === "workers") workersPage();
});
