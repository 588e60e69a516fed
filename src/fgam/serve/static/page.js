// The operators' page: polls the server's JSON API and redraws itself, without a reload.
// A server with a token: open the page as /#token=THE_TOKEN (the fragment never leaves
// the browser); it is sent as "Authorization: Bearer" on every request.
"use strict";

const POLL_MS = 1000;
const token = new URLSearchParams(location.hash.slice(1)).get("token");
let shownId = null;
let imageUrl = null;

function headers() {
  return token ? { Authorization: "Bearer " + token } : {};
}

async function getJSON(path) {
  const r = await fetch(path, { headers: headers(), cache: "no-store" });
  if (!r.ok) throw new Error(path + ": HTTP " + r.status);
  return r.json();
}

function text(id, value) {
  document.getElementById(id).textContent = value;
}

function fmt(v, digits) {
  return v === null || v === undefined ? "-" : Number(v).toFixed(digits);
}

function fillCounts(table, counts) {
  const body = table.tBodies[0];
  body.replaceChildren();
  const entries = Object.entries(counts);
  if (!entries.length) {
    const td = body.insertRow().insertCell();
    td.textContent = "none";
    td.className = "muted";
  }
  for (const [reason, n] of entries) {
    const row = body.insertRow();
    row.insertCell().textContent = reason;
    row.insertCell().textContent = n;
  }
}

function showStats(s) {
  text("requests", s.requests);
  text("ok", s.ok);
  text("alarm", s.alarm);
  text("refused", s.refused);
  text("ok-rate", s.ok_rate === null ? "-" : (100 * s.ok_rate).toFixed(1) + " %");
  const l = s.latency_ms;
  text("latency", l.n ? `${fmt(l.p50, 1)} / ${fmt(l.p90, 1)} / ${fmt(l.p99, 1)}` : "-");
  fillCounts(document.getElementById("alarms"), s.alarms_by_reason);
  fillCounts(document.getElementById("refusals"), s.refused_by_reason);
}

async function showResult(row) {
  const state = document.getElementById("last-state");
  state.textContent = row.status === "ok" ? "OK" : "ALARM: " + (row.message || "");
  state.className = "state " + row.status;
  text("last-id", "#" + row.id);
  const body = document.getElementById("last-points").tBodies[0];
  body.replaceChildren();
  (row.points_px || []).forEach((p, i) => {
    const mm = row.points_mm ? row.points_mm[i] : [null, null];
    const cells = [i, fmt(p[0], 2), fmt(p[1], 2), fmt(mm[0], 2), fmt(mm[1], 2),
                   fmt(row.scores ? row.scores[i] : null, 3)];
    const tr = body.insertRow();
    for (const c of cells) tr.insertCell().textContent = c;
  });
  const when = new Date(row.time * 1000).toLocaleString();
  text("last-meta", `${when} · station ${row.station || "-"} · ${row.protocol} · ` +
       `${fmt(row.latency_ms, 1)} ms`);
  const img = document.getElementById("last-image");
  const r = await fetch(`/v1/results/${row.id}/overlay.png`, { headers: headers(), cache: "no-store" });
  if (r.ok) {
    const url = URL.createObjectURL(await r.blob());
    img.onload = () => { img.dataset.id = String(row.id); };
    img.src = url;
    img.style.display = "block";
    if (imageUrl) URL.revokeObjectURL(imageUrl);
    imageUrl = url;
  } else {
    img.style.display = "none";
  }
}

async function tick() {
  try {
    const s = await getJSON("/v1/stats");
    showStats(s);
    const last = (await getJSON("/v1/results?limit=1&status=answered"))[0];
    if (last && last.id !== shownId) {
      shownId = last.id;
      await showResult(last);
    }
    text("conn", "updated " + new Date().toLocaleTimeString());
  } catch (e) {
    text("conn", "no connection: " + e.message);
  }
  setTimeout(tick, POLL_MS);
}

tick();
