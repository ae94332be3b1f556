// BiView-Touch live view: /layout once, then the state pushed on /events (server-sent events), drawn on canvas.
// No dependencies. Element ids the tests read: phase-<hand>, stale-<hand>, hand-<hand>[data-stale].
"use strict";
const HANDS = ["left", "right"];
const COLOURS = [[13, 16, 40], [40, 70, 200], [30, 190, 220], [250, 220, 60], [240, 60, 40]];
const SERIES_COLOURS = ["#ffffff", "#ff7a45", "#ffc53d", "#73d13d", "#40a9ff", "#b37feb"];
let layout = null;
let latest = null;
let drawn = -1;
let lastMessage = 0;

function colour(v) {  // v in [0, 1] -> css rgb along COLOURS
  const x = Math.min(1, Math.max(0, Number.isFinite(v) ? v : 0)) * (COLOURS.length - 1);
  const i = Math.min(COLOURS.length - 2, Math.floor(x)), f = x - i, a = COLOURS[i], b = COLOURS[i + 1];
  return `rgb(${a.map((c, k) => Math.round(c + f * (b[k] - c))).join(",")})`;
}

function fmt(v, digits = 2, unit = "") {
  return v === null || v === undefined || !Number.isFinite(v) ? "n/a" : v.toFixed(digits) + unit;
}

function setText(id, text) { const el = document.getElementById(id); if (el) el.textContent = text; }

function buildHands() {
  const tpl = document.getElementById("hand-template");
  for (const hand of HANDS) {
    const sec = document.getElementById(`hand-${hand}`);
    sec.appendChild(tpl.content.cloneNode(true));
    sec.querySelector(".hand-name").textContent = hand;
    sec.querySelector(".phase").id = `phase-${hand}`;
    sec.querySelector(".stale-badge").id = `stale-${hand}`;
    const probs = sec.querySelector(".probs");
    for (const c of layout.phases) {
      const row = document.createElement("div");
      row.className = "prob";
      row.dataset.phase = c;
      row.innerHTML = `<span>${c}</span><div class="bar"><div style="width:0%"></div></div><span class="p">-</span>`;
      probs.appendChild(row);
    }
  }
}

function heatTransform(canvas, mirror) {  // layout metres -> canvas pixels (y up), left hand mirrored
  const [[x0, y0], [x1, y1]] = layout.bounds;
  const w = canvas.width, h = canvas.height, pad = 8;
  const s = Math.min((w - 2 * pad) / (x1 - x0), (h - 2 * pad) / (y1 - y0));
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  return (p) => [w / 2 + (mirror ? -1 : 1) * (p[0] - cx) * s, h / 2 - (p[1] - cy) * s, s];
}

function drawHeat(canvas, hand, taxels, scale) {
  const g = canvas.getContext("2d");
  g.clearRect(0, 0, canvas.width, canvas.height);
  const tf = heatTransform(canvas, hand === "left" && layout.mirror_left);
  g.lineWidth = 1.5;
  for (const reg of layout.regions) {  // region outlines
    g.beginPath();
    reg.outline.forEach((p, i) => { const [x, y] = tf(p); if (i) g.lineTo(x, y); else g.moveTo(x, y); });
    g.closePath();
    g.fillStyle = "rgba(255,255,255,0.04)";
    g.fill();
    g.strokeStyle = "rgba(160,175,200,0.55)";
    g.stroke();
  }
  const r = Math.max(1.5, layout.radius * tf(layout.coordinates[0])[2] * 0.95);
  layout.coordinates.forEach((p, i) => {
    const [x, y] = tf(p);
    g.beginPath();
    g.arc(x, y, r, 0, 2 * Math.PI);
    g.fillStyle = taxels ? colour(taxels[i] / (scale || 1)) : "#2a303c";
    g.fill();
  });
  g.fillStyle = "#9aa3b5";
  g.font = "9px system-ui";
  g.textAlign = "center";
  for (const reg of layout.regions) { const [x, y] = tf(reg.centroid); g.fillText(reg.name.replace("_", " "), x, y); }
}

function drawPlot(canvas, hand, history, span) {
  const g = canvas.getContext("2d"), w = canvas.width, h = canvas.height;
  g.clearRect(0, 0, w, h);
  g.strokeStyle = "#2a303c";
  g.beginPath();
  for (const y of [0, 0.5, 1]) { g.moveTo(0, h - y * (h - 10) - 5); g.lineTo(w, h - y * (h - 10) - 5); }
  g.stroke();
  const names = Object.keys(history.series).filter((n) => n.startsWith(`${hand}/`));
  names.forEach((name, k) => {
    const ys = history.series[name];
    g.strokeStyle = SERIES_COLOURS[k % SERIES_COLOURS.length];
    g.lineWidth = name.endsWith("/contact") ? 2 : 1.2;
    g.beginPath();
    let started = false;
    history.t.forEach((t, i) => {
      if (ys[i] === null) return;
      const x = w + (t / span) * w, y = h - ys[i] * (h - 10) - 5;
      if (started) g.lineTo(x, y); else { g.moveTo(x, y); started = true; }
    });
    g.stroke();
  });
  return names;
}

function renderHand(hand, st) {
  const sec = document.getElementById(`hand-${hand}`), hs = st.hands[hand];
  const stale = hs.stale || hs.node_flags_stale;
  sec.classList.toggle("stale", stale);
  sec.dataset.stale = String(stale);
  const badge = document.getElementById(`stale-${hand}`);
  badge.hidden = !stale;
  badge.textContent = hs.frame_age_s === null ? "STALE: no frame yet" : `STALE: no frame for ${fmt(hs.frame_age_s, 1)} s`;
  drawHeat(sec.querySelector("canvas.heat"), hand, hs.taxels, hs.full_scale);
  setText(`phase-${hand}`, hs.phase || "(no prediction yet)");
  for (const row of sec.querySelectorAll(".prob")) {
    const p = hs.phase_probs[row.dataset.phase];
    row.querySelector(".bar > div").style.width = `${Math.round(100 * (p || 0))}%`;
    row.querySelector(".p").textContent = fmt(p);
    row.classList.toggle("top", row.dataset.phase === hs.phase);
  }
  const trans = Object.entries(hs.transition).map(([k, v]) => `${k} ${fmt(v)}`).join("  ");
  sec.querySelector(".numbers").textContent = `contact ${fmt(hs.contact)} | transition ${trans || "n/a"} | force ${fmt(hs.force, 2, " N")}`;
  const names = drawPlot(sec.querySelector("canvas.plot"), hand, st.history, st.settings.history_s);
  sec.querySelector(".legend").innerHTML = names.map((n, k) =>
    `<span style="color:${SERIES_COLOURS[k % SERIES_COLOURS.length]}">${n.slice(hand.length + 1)}</span>`).join("") +
    `<span>last ${st.settings.history_s} s</span>`;
  sec.querySelector(".glove-info").textContent = `glove ${fmt(hs.rate_hz, 1, " Hz")}, ${hs.frames} frames` +
    (hs.errors ? `, ${hs.errors} undecodable (last: ${hs.last_error})` : "");
}

function renderNode(st) {
  const n = st.node, p = st.prediction;
  const lvl = document.getElementById("node-level");
  lvl.className = `badge level-${n.level}`;
  lvl.textContent = `node: ${n.level_name}`;
  setText("model-id", n.model_id || "-");
  setText("runtime", n.runtime || "n/a (no ~/model_info)");
  setText("latency", `${fmt(n.latency_ms.p50, 1)} / ${fmt(n.latency_ms.p99, 1)} ms`);
  setText("inference", fmt(n.inference_ms.p50, 1, " ms"));
  setText("pred-rate", p.stale ? `stalled (${p.count} so far)` : `${fmt(p.rate_hz, 1, " Hz")}, ${p.count}`);
  const rows = n.statuses.map((s) => `<tr><td>${s.name}</td><td><span class="badge level-${s.level}">${s.level_name}` +
    `</span></td><td>${s.message.replace(/[<>&]/g, (c) => ({ "<": "&lt;", ">": "&gt;", "&": "&amp;" })[c])}</td></tr>`);
  document.getElementById("diag-rows").innerHTML = rows.join("") || "<tr><td colspan=3>no /diagnostics yet</td></tr>";
}

function render() {
  if (latest && latest.seq !== drawn && layout) {
    drawn = latest.seq;
    for (const hand of HANDS) renderHand(hand, latest);
    renderNode(latest);
  }
  const live = Date.now() - lastMessage < 2000;
  const conn = document.getElementById("conn");
  conn.textContent = live ? "live" : "disconnected";
  conn.className = `badge ${live ? "level-0" : "level-2"}`;
  requestAnimationFrame(render);
}

function accept(st) { latest = st; lastMessage = Date.now(); }

async function start() {
  layout = await (await fetch("layout")).json();
  buildHands();
  accept(await (await fetch("state")).json());
  const es = new EventSource("events");
  es.onmessage = (e) => accept(JSON.parse(e.data));
  setInterval(async () => {  // no push for a while (a proxy buffering the stream): poll instead
    if (Date.now() - lastMessage > 1500) { try { accept(await (await fetch("state")).json()); } catch (err) { /* retry */ } }
  }, 500);
  requestAnimationFrame(render);
}

start();
