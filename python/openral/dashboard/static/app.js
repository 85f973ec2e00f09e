// The openral dashboard: the live video (multipart JPEG read with fetch, so each picture's
// X-Capture-Ns header is known), the results of the same capture time drawn over it, and the
// tables and buttons fed by /events and /api/tools. No library, nothing loaded from elsewhere.
// A robot of several cameras gets a camera selector: the video, the boxes (results whose
// sensor_id is that camera's), the skill line and the buttons are the chosen camera's.
//
// A picture usually arrives before its result (the detector takes its time), so while a skill
// runs each picture waits, at most HOLD_MS, for the result of its own capture time — or for a
// later result, which says the detector skipped it; then it is drawn with the latest result at
// or before it. The video lags by the detector's latency; the boxes belong to what is shown.
"use strict";

const COLOURS = ["#e6194b", "#3cb44b", "#ffe119", "#0082c8", "#f58231", "#911eb4", "#46f0f0",
  "#f032e6", "#d2f53c", "#fabebe"];
const MATCH_WINDOW_NS = 1e9;  // a result older than this is not drawn on a picture
const HOLD_MIN_MS = 150, HOLD_MAX_MS = 1500;
const canvas = document.getElementById("video");
const ctx = canvas.getContext("2d");
const $ = (id) => document.getElementById(id);
// On an address other than loopback the server needs its token: the page it served carries it,
// and every request from here sends it back (a header where fetch can, the query for events).
const TOKEN = (document.querySelector('meta[name="openral-token"]') || {}).content || "";
const AUTH = TOKEN ? { Authorization: `Bearer ${TOKEN}` } : {};

// Results by capture time, oldest first (the last few seconds).
const results = [];
let shown = null;  // {bitmap, captureNs, srcW, srcH}
const pending = [];  // pictures waiting for their result, oldest first
let lastStatus = null;
let holdMs = 0;  // 0: no skill running, nothing to wait for
let chosen = null;  // the camera shown (null until the first status: the server's first)
let videoAbort = null;  // ends the video of the camera shown before

function camera() {
  return chosen || (lastStatus && lastStatus.sensor_id);
}

function several() {
  return !!lastStatus && (lastStatus.video_cameras || []).length > 1;
}

function resultFor(captureNs) {
  let best = null;
  for (const r of results) {
    const t = r.stamp;
    if (t === captureNs) return r;
    if (t < captureNs && captureNs - t <= BigInt(MATCH_WINDOW_NS)) best = r;
  }
  return best;
}

function draw() {
  if (!shown) return;
  const { bitmap, captureNs, srcW, srcH } = shown;
  if (canvas.width !== bitmap.width || canvas.height !== bitmap.height) {
    canvas.width = bitmap.width;
    canvas.height = bitmap.height;
  }
  ctx.drawImage(bitmap, 0, 0);
  const r = resultFor(captureNs);
  // The camera picture is letterboxed into the video: map its pixels onto the canvas.
  const s = Math.min(canvas.width / srcW, canvas.height / srcH);
  const ox = (canvas.width - srcW * s) / 2, oy = (canvas.height - srcH * s) / 2;
  ctx.lineWidth = 3;
  ctx.font = "14px sans-serif";
  for (const d of (r ? r.detections : [])) {
    const c = COLOURS[d.class_id % COLOURS.length];
    const x = ox + d.bbox.x * s, y = oy + d.bbox.y * s;
    ctx.strokeStyle = c;
    ctx.strokeRect(x, y, d.bbox.width * s, d.bbox.height * s);
    const text = `${d.label} ${d.confidence.toFixed(2)}`;
    const w = ctx.measureText(text).width + 6;
    ctx.fillStyle = c;
    ctx.fillRect(x, Math.max(0, y - 16), w, 16);
    ctx.fillStyle = "#000";
    ctx.fillText(text, x + 3, Math.max(12, y - 3));
  }
  const exact = r && r.stamp === captureNs;
  const n = r ? r.detections.length : 0;
  $("frameinfo").textContent = `picture ${captureNs} · ` +
    (r ? `${n} object${n === 1 ? "" : "s"} from ${r.model_id}` +
      (exact ? " (this picture)" : " (latest before it)") : "no result for it");
  $("objects").dataset.camera = r ? r.sensor_id : "";
  fill("objects", (r ? r.detections : []).map((d) => [d.label, +d.confidence.toFixed(2),
    [d.bbox.x, d.bbox.y, d.bbox.width, d.bbox.height].map((v) => Math.round(v)).join(", ")]));
}

// Shows the newest picture that may be shown now (see the top); older waiting ones are skipped.
function flush() {
  const now = performance.now();
  const newest = results.length ? results[results.length - 1].stamp : -1n;
  let ready = -1;
  for (let i = 0; i < pending.length; i++) {
    const p = pending[i];
    const has = results.some((r) => r.stamp === p.captureNs);
    if (holdMs === 0 || has || newest > p.captureNs || now - p.at > holdMs) ready = i;
  }
  if (ready < 0) return;
  const taken = pending.splice(0, ready + 1);
  const pic = taken.pop();
  for (const old of taken) old.bitmap.close();
  if (shown && shown !== pic) shown.bitmap.close();
  shown = pic;
  draw();
}
setInterval(flush, 50);

// -- the video -------------------------------------------------------------------------------

function indexOf(buf, pattern, from) {
  outer: for (let i = from; i <= buf.length - pattern.length; i++) {
    for (let j = 0; j < pattern.length; j++) if (buf[i + j] !== pattern[j]) continue outer;
    return i;
  }
  return -1;
}

const CRLF2 = new TextEncoder().encode("\r\n\r\n");

async function video() {
  for (;;) {
    videoAbort = new AbortController();
    const cam = chosen;
    const url = cam ? `/video.mjpg?camera=${encodeURIComponent(cam)}` : "/video.mjpg";
    try {
      const res = await fetch(url, { cache: "no-store", headers: AUTH, signal: videoAbort.signal });
      const reader = res.body.getReader();
      let buf = new Uint8Array(0);
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        const joined = new Uint8Array(buf.length + value.length);
        joined.set(buf);
        joined.set(value, buf.length);
        buf = joined;
        for (;;) {
          const end = indexOf(buf, CRLF2, 0);
          if (end < 0) break;
          const head = new TextDecoder().decode(buf.subarray(0, end));
          const h = {};
          for (const line of head.split("\r\n")) {
            const k = line.indexOf(":");
            if (k > 0) h[line.slice(0, k).trim().toLowerCase()] = line.slice(k + 1).trim();
          }
          const len = parseInt(h["content-length"], 10);
          if (buf.length < end + 4 + len + 2) break;
          const jpeg = buf.slice(end + 4, end + 4 + len);
          buf = buf.slice(end + 4 + len + 2);
          const [srcW, srcH] = (h["x-source-size"] || "0x0").split("x").map(Number);
          const bitmap = await createImageBitmap(new Blob([jpeg], { type: "image/jpeg" }));
          pending.push({ bitmap, captureNs: BigInt(h["x-capture-ns"]), at: performance.now(),
            srcW: srcW || bitmap.width, srcH: srcH || bitmap.height });
          while (pending.length > 64) pending.shift().bitmap.close();
          flush();
        }
      }
    } catch (e) {
      if (cam === chosen) $("frameinfo").textContent = `video: ${e}`;
    }
    if (cam === chosen) await new Promise((r) => setTimeout(r, 1000));  // else: switched
  }
}

// -- results and status ----------------------------------------------------------------------

function cells(tr, values) {
  for (const v of values) {
    const td = document.createElement("td");
    td.textContent = v;
    if (typeof v === "number") td.className = "n";
    tr.appendChild(td);
  }
}

function fill(tableId, rows) {
  const body = document.querySelector(`#${tableId} tbody`);
  body.replaceChildren(...rows.map((values) => {
    const tr = document.createElement("tr");
    cells(tr, values);
    return tr;
  }));
}

function onObjects(raw) {
  const meta = JSON.parse(raw);
  if (!lastStatus || meta.sensor_id !== camera()) return;  // another camera's
  // Nanoseconds since 1970 do not fit a double: the stamp is read from the text, exactly.
  meta.stamp = BigInt(/"stamp_ns"\s*:\s*(\d+)/.exec(raw)[1]);
  results.push(meta);
  const oldest = meta.stamp - 5000000000n;
  while (results.length > 256 || (results.length && results[0].stamp < oldest)) {
    results.shift();
  }
  results.sort((a, b) => (a.stamp < b.stamp ? -1 : 1));
  if (shown && meta.stamp === shown.captureNs) draw();
  flush();
}

let skillsKnown = "";

// Shows another camera: its video from now on, none of the other camera's pictures or boxes.
function choose(cam) {
  if (cam === camera()) return;
  chosen = cam;
  results.length = 0;
  while (pending.length) pending.shift().bitmap.close();
  if (shown) shown.bitmap.close();
  shown = null;
  $("frameinfo").textContent = "no picture yet";
  fill("objects", []);
  if (videoAbort) videoAbort.abort();
  if (lastStatus) onStatus(lastStatus);
}

function cameraSelector(st) {
  const sel = $("cameras");
  const cams = st.video_cameras || [st.sensor_id];
  sel.hidden = cams.length < 2;
  if ([...sel.options].map((o) => o.value).join(",") !== cams.join(",")) {
    sel.replaceChildren(...cams.map((c) => {
      const o = document.createElement("option");
      o.value = o.textContent = c;
      return o;
    }));
  }
  sel.value = camera();
}

function onStatus(st) {
  lastStatus = st;
  cameraSelector(st);
  const cam = (st.cameras || []).find((c) => c.sensor_id === camera());
  $("camera").textContent = cam && several()
    ? `${cam.sensor_id} · ${cam.source} · ${cam.state} · ${st.viewers} viewer` +
      `${st.viewers === 1 ? "" : "s"} (every camera)`
    : `${st.sensor_id} · ${st.source} · ${st.state} · ` +
      `${st.viewers} viewer${st.viewers === 1 ? "" : "s"}`;
  const view = cam && several() ? cam : st;  // the legs and branches of the camera shown
  fill("legs", view.legs.map((l) => [l.name, l.received, l.gaps, l.fps, l.p99_ms]));
  fill("branches", view.branches.map((b) => [b.name, b.received, b.dropped, b.rate_limited,
    b.delivered]));
  const sk = st.skill && several() ? (st.skill.cameras || {})[camera()] : st.skill;
  if (sk) {
    const r = sk.runner;
    $("skill").textContent = `${sk.skill || "none"} · ${sk.state}` +
      (sk.stop_reason ? ` (${sk.stop_reason})` : "") +
      (r ? ` · ${r.fps.toFixed(1)} Hz · infer p50 ${r.inference_ms_p50.toFixed(1)} / p99 ` +
        `${r.inference_ms_p99.toFixed(1)} ms · ${r.frames_processed} frames` : "") +
      (sk.last_error ? ` · ${sk.last_error}` : "");
    $("skill").dataset.state = sk.state;
    // Wait for results as long as the detector takes (frame to result, p99), within bounds.
    holdMs = sk.state === "running" && r
      ? Math.min(HOLD_MAX_MS, Math.max(HOLD_MIN_MS, 1.5 * r.total_ms_p99)) : 0;
  }
  const offered = (st.skills || []).filter((s) => s.offered && s.kind === "detector");
  const key = offered.map((s) => s.name).join(",");
  if (key !== skillsKnown) {
    skillsKnown = key;
    const sel = $("skills");
    const keep = sel.value || (sk && sk.skill);
    sel.replaceChildren(...offered.map((s) => {
      const o = document.createElement("option");
      o.value = o.textContent = s.name;
      o.title = s.description;
      return o;
    }));
    if (keep) sel.value = keep;
  }
}

function events() {
  const es = new EventSource(TOKEN ? `/events?token=${encodeURIComponent(TOKEN)}` : "/events");
  es.addEventListener("open", () => { $("conn").textContent = "live"; $("conn").className = "good"; });
  es.addEventListener("error", () => { $("conn").textContent = "offline"; $("conn").className = "bad"; });
  es.addEventListener("objects", (e) => onObjects(e.data));
  es.addEventListener("status", (e) => onStatus(JSON.parse(e.data)));
}

// -- the buttons: the planner's own tools ----------------------------------------------------

async function tool(name, args) {
  const res = await fetch(`/api/tools/${name}`, {
    method: "POST",
    headers: { "Content-Type": "application/json", ...AUTH },
    body: JSON.stringify(args),
  });
  const out = await res.json();
  $("message").textContent = out.ok ? out.did : `${out.error.message} [${out.error.code}]` +
    (out.error.fix ? ` — ${out.error.fix}` : "");
  $("message").className = out.ok ? "good" : "bad";
  if (out.status && lastStatus) onStatus({ ...lastStatus, skill: out.status });
  return out;
}

// With several cameras, the buttons act on the camera shown (one camera: as before, no camera).
function onCamera(args) {
  return several() ? { ...args, camera: camera() } : args;
}

$("cameras").addEventListener("change", () => choose($("cameras").value));
$("execute").addEventListener("click", () => {
  const args = onCamera({ skill: $("skills").value });
  const goal = $("goal").value.trim();
  if (goal) args.goal_params_json = goal;
  tool("ExecuteSkill", args);
});
$("cancel").addEventListener("click", () => tool("CancelSkill", onCamera({ reason: "dashboard" })));

events();
video();
