// Stride study dashboard: signs in with an admin, manager or analyst key (kept in this tab's
// sessionStorage and sent only as a bearer header to this origin), reads GET /experiments/{id}/report
// and draws it as inline SVG; runs POST /experiments/{id}/evaluate for candidate policies; lists the
// experiment's keys and audit log. GET /key says what the key's role may call: the page shows only that.
"use strict";

const KEY = "stride.key";
const COLORS = ["#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#76b7b2", "#edc948", "#b07aa1", "#9c755f"];
const SVG = "http://www.w3.org/2000/svg";
const $ = (id) => document.getElementById(id);
let report = null;
let me = null; // GET /key: the key's role and the operations it may call

function can(operation) { return Boolean(me && me.operations.includes(operation)); }

function say(text) { $("message").textContent = text || ""; }

async function api(path, options = {}) {
  const key = sessionStorage.getItem(KEY);
  const headers = { Authorization: "Bearer " + key, Accept: "application/json" };
  if (options.body) headers["Content-Type"] = "application/json";
  const r = await fetch(path, { ...options, headers, credentials: "omit", referrerPolicy: "no-referrer" });
  const body = await r.json();
  if (!r.ok) throw Object.assign(new Error(body.detail || body.title || r.statusText), { status: r.status });
  return body;
}

function fmt(x, digits = 1) {
  return x === null || x === undefined ? "n/a" : Number(x).toFixed(digits);
}

function cell(row, text, tag = "td") {
  const c = document.createElement(tag);
  c.textContent = text;
  row.appendChild(c);
  return c;
}

function table(el, head, rows) {
  el.replaceChildren();
  const h = el.createTHead().insertRow();
  head.forEach((t) => cell(h, t, "th"));
  const body = el.createTBody();
  rows.forEach((r) => { const tr = body.insertRow(); r.forEach((t) => cell(tr, t)); });
}

function node(tag, attrs, parent) {
  const n = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) n.setAttribute(k, v);
  if (parent) parent.appendChild(n);
  return n;
}

// A chart frame: x = study days, y = [lo, hi]; returns the svg and the scales.
function frame(el, days, lo, hi, yLabel) {
  const W = 520, H = 220, L = 48, R = 10, T = 10, B = 28;
  el.replaceChildren();
  const svg = node("svg", { viewBox: `0 0 ${W} ${H}`, role: "img" }, el);
  const first = days[0], last = days[days.length - 1];
  const span = Math.max(last - first, 1);
  const x = (d) => L + ((d - first) / span) * (W - L - R);
  const y = (v) => T + (1 - (v - lo) / (hi - lo || 1)) * (H - T - B);
  node("line", { x1: L, x2: W - R, y1: H - B, y2: H - B, stroke: "#888" }, svg);
  node("line", { x1: L, x2: L, y1: T, y2: H - B, stroke: "#888" }, svg);
  for (const v of [lo, (lo + hi) / 2, hi]) {
    node("text", { x: L - 4, y: y(v) + 4, "text-anchor": "end", "font-size": 10 }, svg).textContent = fmt(v, hi - lo < 5 ? 2 : 0);
  }
  for (const d of [first, Math.round((first + last) / 2), last]) {
    node("text", { x: x(d), y: H - B + 14, "text-anchor": "middle", "font-size": 10 }, svg).textContent = d;
  }
  node("text", { x: W / 2, y: H - 2, "text-anchor": "middle", "font-size": 10 }, svg).textContent = "study day";
  node("text", { x: L + 6, y: T + 10, "font-size": 10, fill: "#555" }, svg).textContent = yLabel;
  return { svg, x, y, step: (W - L - R) / Math.max(days.length, 1) };
}

function line(f, points, color, cls) {
  const pts = points.filter((p) => p[1] !== null);
  node("polyline", { points: pts.map(([d, v]) => `${f.x(d)},${f.y(v)}`).join(" "), fill: "none", stroke: color, "stroke-width": 1.5 }, f.svg);
  for (const [d, v] of pts) node("circle", { cx: f.x(d), cy: f.y(v), r: 2.2, fill: color, class: cls, "data-day": d, "data-value": v }, f.svg);
}

function drawArms(days, arms) {
  const f = frame($("chart-arms"), days.map((d) => d.day), 0, 1, "share");
  const w = Math.max(f.step * 0.9, 1);
  for (const d of days) {
    let acc = 0;
    d.arm_shares.forEach((s, i) => {
      node("rect", { x: f.x(d.day) - w / 2, y: f.y(acc + s), width: w, height: f.y(acc) - f.y(acc + s),
        fill: COLORS[i % COLORS.length], class: "bar", "data-day": d.day, "data-arm": i, "data-value": s }, f.svg);
      acc += s;
    });
  }
  $("legend").replaceChildren(...arms.map((name, i) => {
    const s = document.createElement("span");
    const sw = document.createElement("i");
    sw.className = "c" + (i % COLORS.length);
    s.append(sw, name);
    return s;
  }));
}

function drawSteps(days) {
  const rows = days.filter((d) => d.mean_steps !== null);
  const lo = rows.map((d) => Math.max(d.mean_steps - 1.96 * (d.se || 0), 0)), hi = rows.map((d) => d.mean_steps + 1.96 * (d.se || 0));
  if (!rows.length) { $("chart-steps").textContent = "no rewards yet"; return; }
  const f = frame($("chart-steps"), days.map((d) => d.day), Math.min(...lo), Math.max(...hi), "steps");
  rows.forEach((d, i) => node("line", { x1: f.x(d.day), x2: f.x(d.day), y1: f.y(lo[i]), y2: f.y(hi[i]), stroke: "#9ab",
    class: "interval", "data-day": d.day }, f.svg));
  line(f, rows.map((d) => [d.day, d.mean_steps]), "#4e79a7", "mean");
}

function drawRewards(days) {
  const f = frame($("chart-rewards"), days.map((d) => d.day), 0, 1, "posted");
  line(f, days.map((d) => [d.day, 1 - d.missing_share]), "#59a14f", "rate");
}

function drawPropensity(days) {
  const f = frame($("chart-propensity"), days.map((d) => d.day), 0, 1, "probability");
  line(f, days.map((d) => [d.day, d.mean_propensity]), "#4e79a7", "mean-propensity");
  line(f, days.map((d) => [d.day, d.min_propensity]), "#e15759", "min-propensity");
}

function summary(r, v) {
  const items = [["Players", r.players], ["Decisions", r.decisions], ["Rewards", r.rewards],
    ["Missing share", fmt(r.missing_share, 3)], ["Version shown", v.version], ["Current version", r.current_version]];
  const dl = document.createElement("dl");
  for (const [k, val] of items) {
    const div = document.createElement("div");
    const dt = document.createElement("dt"), dd = document.createElement("dd");
    dt.textContent = k; dd.textContent = val; dd.dataset.key = k.toLowerCase().replaceAll(" ", "_");
    div.append(dt, dd); dl.appendChild(div);
  }
  $("summary").replaceChildren(dl);
}

// The report's context section: one table per feature, one row per level.
function showContext(r) {
  const features = r.context || [];
  $("context-section").hidden = features.length === 0;
  const arms = r.arms.map((a) => a.name);
  $("context").replaceChildren(...features.map((f) => {
    const fig = document.createElement("figure");
    const caption = document.createElement("figcaption");
    caption.textContent = `${f.name} (${f.kind})`;
    const t = document.createElement("table");
    t.dataset.feature = f.name;
    table(t, ["Level", "Decisions", "Rewards", "Mean steps", "SE", ...arms.map((a) => "share " + a),
      ...arms.map((a) => "mean " + a)],
    f.levels.map((l) => [l.level, l.decisions, l.rewards, fmt(l.mean_steps), fmt(l.se),
      ...l.arm_shares.map((s) => fmt(s, 3)), ...l.arm_mean_steps.map((m) => fmt(m))]));
    fig.append(caption, t);
    return fig;
  }));
}

function show() {
  const v = report.versions.find((x) => String(x.version) === $("version").value) || report.versions[0];
  if (!v) { $("main").hidden = true; say("This experiment has no decisions yet."); return; }
  $("main").hidden = false;
  summary(report, v);
  drawArms(v.days, v.arms);
  drawSteps(v.days);
  drawRewards(v.days);
  drawPropensity(v.days);
  table($("arms"), ["Arm", "Decisions", "Rewards", "Mean steps", "SE", "Delivery reports", "Delivered"],
    report.arms.map((a) => [a.name, a.decisions, a.rewards, fmt(a.mean_steps), fmt(a.se), a.delivery_reports,
      fmt(a.delivery_rate, 3)]));
  showContext(report);
  table($("delivery"), ["Day", "Reports", "Delivered", ...v.arms.map((a) => "delivered " + a)],
    v.days.map((d) => [d.day, d.delivery_reports, fmt(d.delivery_rate, 3), ...d.arm_delivery_rates.map((r) => fmt(r, 3))]));
  table($("days"), ["Day", "Decisions", "Rewards", "Missing", "Mean steps", "SE", ...v.arms.map((a) => "share " + a), "Min p", "Mean p"],
    v.days.map((d) => [d.day, d.decisions, d.rewards, fmt(d.missing_share, 3), fmt(d.mean_steps), fmt(d.se),
      ...d.arm_shares.map((s) => fmt(s, 3)), fmt(d.min_propensity, 3), fmt(d.mean_propensity, 3)]));
}

async function loadExperiment() {
  const id = $("experiment").value;
  if (!id) return;
  say("");
  report = await api(`/experiments/${id}/report`);
  const exp = await api(`/experiments/${id}`);
  $("version").replaceChildren(...report.versions.map((v) => new Option(`v${v.version}`, v.version)));
  if (report.versions.length) $("version").value = report.versions[report.versions.length - 1].version;
  const own = { name: "logging policy", strategy: exp.strategy, oracle: exp.oracle, forced_pulls: exp.forced_pulls,
    min_propensity: exp.min_propensity };
  const greedy = { name: "greedy with floor 0.05", strategy: { kind: "egreedy", epsilon: 0 }, oracle: exp.oracle,
    forced_pulls: exp.forced_pulls, min_propensity: 0.05 };
  $("candidates").value = JSON.stringify([own, greedy], null, 1);
  table($("evaluation"), [], []);
  $("evaluation-summary").textContent = "";
  if (can("list_keys")) {
    const keys = await api(`/experiments/${id}/keys`);
    table($("keys"), ["Id", "Role", "Label", "Created", "Expires", "Revoked"],
      keys.map((k) => [k.id, k.role, k.label || "", k.created_at, k.expires_at || "never", k.revoked ? "yes" : "no"]));
  }
  if (can("list_audit")) {
    const audit = await api(`/experiments/${id}/audit?limit=500`);
    table($("audit"), ["When", "Key", "Role", "Action", "Object", "Version", "Changed"],
      audit.items.reverse().map((a) => [a.at, a.key_id, a.role, a.action, a.object_id || "",
        a.version_before === a.version_after ? fmt(a.version_after, 0) : `${fmt(a.version_before, 0)} → ${fmt(a.version_after, 0)}`,
        a.changed ? "yes" : "no"]));
  }
  show();
}

async function start() {
  me = await api("/key");
  if (!can("report")) {
    throw Object.assign(new Error(`A ${me.role} key cannot read the study: sign in with an admin, manager or analyst key.`),
      { status: 403 });
  }
  $("whoami").textContent = `${me.role} key ${me.id}` + (me.experiment_id === null ? "" : ` (experiment #${me.experiment_id})`) +
    (me.expires_at ? `, expires ${me.expires_at}` : "");
  $("evaluate-section").hidden = !can("evaluate");
  $("keys-section").hidden = !can("list_keys");
  $("audit-section").hidden = !can("list_audit");
  const list = await api("/experiments?limit=500");
  $("signin").hidden = true;
  $("session").hidden = false;
  $("experiment").replaceChildren(...list.items.map((e) => new Option(`${e.name} (#${e.id})`, e.id)));
  if (list.items.length) await loadExperiment(); else say("No experiments yet.");
}

function estimate(e) {
  return e.estimate === null ? "not identifiable" : `${fmt(e.estimate)} [${fmt(e.ci95 && e.ci95[0])}, ${fmt(e.ci95 && e.ci95[1])}]`;
}

async function evaluate(event) {
  event.preventDefault();
  let candidates;
  try { candidates = JSON.parse($("candidates").value); } catch (err) { say("Candidates: " + err.message); return; }
  say("Evaluating…");
  const body = { candidates };
  if ($("version").value) body.version = Number($("version").value);
  const r = await api(`/experiments/${$("experiment").value}/evaluate`, { method: "POST", body: JSON.stringify(body) });
  say("");
  $("evaluation-summary").textContent = `${r.decisions} decisions of ${r.players} players evaluated` +
    (r.excluded_without_probabilities ? ` (${r.excluded_without_probabilities} without a logged distribution left out)` : "") +
    `; logged mean steps ${fmt(r.logged.mean_steps)} (SE ${fmt(r.logged.se)}).`;
  table($("evaluation"), ["Candidate", "IPS", "SNIPS", "DR", "DR SE", "ESS", "Unsupported share"],
    r.candidates.map((c) => [c.name, estimate(c.ips), estimate(c.snips), estimate(c.dr), fmt(c.dr.se, 2), fmt(c.ess, 0),
      fmt(c.unsupported_share, 3)]));
}

function guard(fn) {
  return (...args) => fn(...args).catch((err) => {
    say(err.message);
    if (err.status === 401 || err.status === 403) signOut();
  });
}

function signOut() {
  sessionStorage.removeItem(KEY);
  me = null;
  $("signin").hidden = false;
  $("session").hidden = true;
  $("main").hidden = true;
}

document.addEventListener("DOMContentLoaded", () => {
  $("signin").addEventListener("submit", guard(async (event) => {
    event.preventDefault();
    sessionStorage.setItem(KEY, $("key").value);
    $("key").value = "";
    await start();
  }));
  $("signout").addEventListener("click", () => { signOut(); say(""); });
  $("experiment").addEventListener("change", guard(loadExperiment));
  $("version").addEventListener("change", () => show());
  $("evaluate").addEventListener("submit", guard(evaluate));
  if (sessionStorage.getItem(KEY)) guard(start)();
});
