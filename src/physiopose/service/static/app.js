// physiopose device page: BlazePose (@mediapipe/pose) in this browser, landmarks to the service's /v1/stream,
// the refined 3D skeleton, body angles and bone ratios back. No image or video frame ever leaves the page: the
// only things sent are the messages of docs/SERVICE.md (JSON start / end; frames in the binary format when the
// service offers it, else JSON) and GET requests.
import * as THREE from "three";
import { OrbitControls } from "/vendor/three/examples/jsm/controls/OrbitControls.js";

const ANGLES = [
  "left_elbow_flexion", "right_elbow_flexion", "left_shoulder_elevation", "right_shoulder_elevation",
  "left_knee_flexion", "right_knee_flexion", "left_hip_flexion", "right_hip_flexion",
];
const BONES = ["ulna", "humerus", "femur", "tibia", "pelvis", "shoulder_width", "spine", "lateral_trunk"];
// BlazePose's 33-landmark skeleton (the pairs of mediapipe's POSE_CONNECTIONS)
const EDGES = [
  [0, 1], [1, 2], [2, 3], [3, 7], [0, 4], [4, 5], [5, 6], [6, 8], [9, 10], [11, 12], [11, 13], [13, 15], [15, 17],
  [15, 19], [15, 21], [17, 19], [12, 14], [14, 16], [16, 18], [16, 20], [16, 22], [18, 20], [11, 23], [12, 24],
  [23, 24], [23, 25], [24, 26], [25, 27], [26, 28], [27, 29], [28, 30], [29, 31], [30, 32], [27, 31], [28, 32],
];
const PLOT_SECONDS = 10;
// what each angle measures (physiopose.engine.angles.ANGLE_DEFINITIONS), shown as the angle rows' tooltips
const DEFINITIONS = {
  elbow_flexion: "180° minus the angle at the elbow between upper arm and forearm: 0° arm straight.",
  shoulder_elevation: "Humerothoracic elevation: upper arm against the trunk's long axis pointing down; 0° hanging, " +
    "90° horizontal, 180° overhead, in any plane.",
  hip_flexion: "Thigh against the trunk's long axis pointing down (not the pelvis): 0° upright, 90° sitting; unsigned.",
  knee_flexion: "180° minus the angle at the knee between thigh and shank: 0° leg straight.",
};
// a change of the tracked person (physiopose.people.person_segments' rule, its constants): the hip mid-point jumps
// more than 1.5 torso lengths (+0.25 per 1/30 s without a person), or the torso's length changes more than x2
// (x1.6 over a gap). See PersonTracker.
const JUMP_TORSO = 1.5, JUMP_PER_GAP_FRAME = 0.25, SIZE_RATIO = 1.6, SIZE_RATIO_NO_GAP = 2.0;
const GAP_FRAME_S = 1 / 30; // the frame the CLI's allowance per missed frame was measured at (30 frames/s)
const COMMON_RATES = [23.976, 24, 25, 29.97, 30, 48, 50, 59.94, 60, 90, 100, 119.88, 120];
const NO_PERSON_FRAMES = 3; // frames without a person before the page says so
const $ = (id) => document.getElementById(id);

// Everything the page counts, readable by tests and benchmarks (window.physiopose).
const stats = {
  captured: 0, // frames given to BlazePose
  detected: 0, // frames in which BlazePose found a person
  sent: 0, // frame messages sent to the service
  unsent: 0, // frames not sent because the service was unreachable (never silently lost: counted here)
  results: 0, // results received
  refined: 0, // results with a refined skeleton
  rateLimited: 0, // frames the service dropped (rate_limited)
  errors: 0, // other error messages
  reconnects: 0,
  sessions: [], // session ids of this run (a reconnect starts a new session)
  fps: null, rttMs: null, e2eMs: null, blazeposeMs: null,
  rttSamples: [], e2eSamples: [], blazeposeSamples: [],
  lastResult: null, // the last result message as received
  shownFrame: null, // the service frame number whose angles are on screen
  page2d: [], // file mode: per source frame, the 33 [x, y] BlazePose gave (for comparisons with Python)
  state: "idle", finished: false, summary: null,
  warnings: [], // [{kind, text}] shown under the state line (a change of person)
  fileFps: null, fileFpsSource: null, // file mode: the rate read from the file, and how
  poseTimestamps: [], // the last timestamps (ms) given to BlazePose, strictly increasing
};
let lastPoseMs = 0; // BlazePose's graph needs strictly increasing timestamps across runs and sources
function nextPoseMs(wanted) {
  const t = Math.max(wanted, lastPoseMs + 1);
  lastPoseMs = t;
  stats.poseTimestamps.push(t);
  if (stats.poseTimestamps.length > 50) stats.poseTimestamps.shift();
  return t;
}

function addWarning(kind, text) {
  stats.warnings.push({ kind, text });
  const ul = $("warnings");
  const li = document.createElement("li");
  li.dataset.kind = kind;
  li.textContent = text;
  ul.appendChild(li);
  ul.hidden = false;
}
function clearWarnings() {
  stats.warnings = [];
  $("warnings").innerHTML = "";
  $("warnings").hidden = true;
}

// Changes of the tracked person, frame by frame: physiopose.people.person_segments' rule, with the time without a
// person in seconds. The CLI allows JUMP_PER_GAP_FRAME more torso lengths per missed frame of the video, limits
// measured on a 30 frames/s recording; the page allows as much per 1/30 s without a person, whatever the rate of
// the frames it is given: the CLI's rule on a 30 frames/s file, and the same allowance per second on a 60
// frames/s file or a camera BlazePose follows at whatever rate it manages. (Counted in frames, a 60 frames/s file
// doubles it: issue 24's switch clip, 3.8 torso lengths after 11 frames without a person, was allowed 4.25.) A
// frame whose torso has no length counts as one without a person, as in person_segments.
class PersonTracker {
  constructor() {
    this.last = null; // the last frame with a person: {hip, torso} (pixels)
    this.missed = 0; // frames without a person since then
    this.missedSince = null; // the time of the first of them
  }

  // one frame: its 33 landmarks (image fractions, or null: no person), its time (s) and the image's size; the
  // reason when the person changes at this frame, else null
  update(lm, t, width, height) {
    const body = lm ? PersonTracker.body(lm, width || 1, height || 1) : null;
    if (!body) {
      if (this.last) {
        if (this.missed === 0) this.missedSince = t;
        this.missed += 1;
      }
      return null;
    }
    const prev = this.last, missed = this.missed;
    // 1/30 s steps without a person (rounded to a millionth: k frames at 30 frames/s are k steps exactly); the
    // missed frames themselves if the frames have no times
    const gapS = missed && Number.isFinite(t) && Number.isFinite(this.missedSince) ? t - this.missedSince : null;
    const steps = gapS === null ? missed : Math.round((gapS / GAP_FRAME_S) * 1e6) / 1e6;
    this.last = body;
    this.missed = 0;
    this.missedSince = null;
    if (!prev) return null;
    const size = Math.max(body.torso, prev.torso);
    const jump = Math.hypot(body.hip[0] - prev.hip[0], body.hip[1] - prev.hip[1]) / size;
    const ratio = size / Math.min(body.torso, prev.torso);
    const over = !missed ? "" : gapS === null ? ` over a ${missed}-frame gap` : ` over ${gapS.toFixed(2)} s without a person`;
    if (jump > JUMP_TORSO + JUMP_PER_GAP_FRAME * steps) return `the hip mid-point jumped ${jump.toFixed(1)} torso lengths${over}`;
    if (ratio > (missed ? SIZE_RATIO : SIZE_RATIO_NO_GAP)) return `the body's size changed x${ratio.toFixed(1)}${over}`;
    return null;
  }

  // the hip mid-point and the torso's length (shoulder mid-point to hip mid-point) in pixels, or null
  static body(lm, w, h) {
    const px = (i) => [lm[i].x * w, lm[i].y * h];
    const mid = (a, b) => [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2];
    const hip = mid(px(23), px(24));
    const sh = mid(px(11), px(12));
    const torso = Math.hypot(sh[0] - hip[0], sh[1] - hip[1]);
    return Number.isFinite(hip[0]) && Number.isFinite(hip[1]) && torso > 0 ? { hip, torso } : null;
  }
}

function personChange(lm, info) {
  if (!run || !run.video) return;
  const why = run.people.update(lm, info.timestamp, run.video.videoWidth, run.video.videoHeight);
  if (!why) return;
  const when = info.timestamp !== undefined ? ` at ${info.timestamp.toFixed(2)} s` : "";
  addWarning("person_change", `The tracked person may have changed${when} (${why}): BlazePose here follows one ` +
    "person, and the service refines whoever it follows as one person (bone ratios are not restarted). If " +
    "several people are in view, record one at a time, or run `physiopose people VIDEO` on the recording.");
}

// a video file's frame rate: the steps between the frames the browser presents while the file plays
// (requestVideoFrameCallback's mediaTime: the frames' own time stamps; a dropped frame only makes a step longer),
// snapped to a common rate (a whole one within 0.5 %, else any within 1 %)
async function measureFileFps(video) {
  if (!video.requestVideoFrameCallback) return null;
  const times = [];
  await new Promise((resolve) => {
    const stop = setTimeout(resolve, 3000);
    const cb = (now, meta) => {
      times.push(meta.mediaTime);
      if (times.length >= 15) { clearTimeout(stop); resolve(); return; }
      video.requestVideoFrameCallback(cb);
    };
    video.requestVideoFrameCallback(cb);
    video.muted = true;
    video.playbackRate = 0.5; // fewer dropped frames on a slow machine
    video.play().catch(() => { clearTimeout(stop); resolve(); });
  });
  video.pause();
  video.playbackRate = 1;
  const steps = [];
  for (let i = 1; i < times.length; i++) if (times[i] - times[i - 1] > 1e-4) steps.push(times[i] - times[i - 1]);
  if (steps.length < 3) return null;
  // the steps of consecutive frames (a dropped frame's step is about twice as long), averaged: a container's
  // millisecond time stamps make 60 frames/s alternate 16 and 17 ms
  const shortest = Math.min(...steps);
  const single = steps.filter((d) => d < 1.5 * shortest);
  const fps = single.length / single.reduce((a, b) => a + b, 0);
  // millisecond time stamps cannot tell 59.94 from 60 over a few frames: a whole rate within 0.5 % wins
  const whole = COMMON_RATES.find((r) => Number.isInteger(r) && Math.abs(fps / r - 1) < 0.005);
  if (whole) return whole;
  const near = COMMON_RATES.find((r) => Math.abs(fps / r - 1) < 0.01);
  return near ?? Math.round(fps * 100) / 100;
}

async function onFileChosen() {
  const f = $("file").files[0];
  if (!f) return;
  const video = $("video");
  video.srcObject = null;
  video.src = URL.createObjectURL(f);
  const ok = await new Promise((resolve) => {
    video.onloadeddata = () => resolve(true);
    video.onerror = () => resolve(false);
  });
  if (!ok) return;
  const fps = await measureFileFps(video);
  stats.fileFps = fps;
  stats.fileFpsSource = fps ? "read from the file" : null;
  if (fps) $("file-fps").value = String(fps);
  $("file-fps-hint").textContent = fps
    ? `${fps} frames/s read from the file (change it to process fewer frames).`
    : "This browser cannot read the file's frame rate: check the fps box (every frame is processed at its rate).";
}
window.physiopose = stats;
stats.PersonTracker = PersonTracker; // the person-change rule, for tests on given landmarks

// --- state banner ---------------------------------------------------------------------------------------------
function setState(state, text, level) {
  const el = $("state");
  el.className = "state " + (level || "idle");
  el.dataset.state = state;
  el.textContent = text;
  stats.state = state;
}

// --- the API key: this browser only ---------------------------------------------------------------------------
const KEY_ITEM = "physiopose.api_key";
function loadKey() {
  const k = localStorage.getItem(KEY_ITEM);
  if (k) { $("remember").checked = true; return k; }
  return sessionStorage.getItem(KEY_ITEM) || "";
}
function saveKey(k) {
  sessionStorage.setItem(KEY_ITEM, k);
  if ($("remember").checked) localStorage.setItem(KEY_ITEM, k); else localStorage.removeItem(KEY_ITEM);
}
function apiKey() { return $("key").value.trim(); }

class HttpError extends Error {
  constructor(status, detail) { super(detail); this.status = status; }
}

async function api(path) {
  let r;
  try {
    r = await fetch(path, { headers: { "X-API-Key": apiKey() }, cache: "no-store" });
  } catch (e) {
    throw new HttpError(0, "the service is unreachable");
  }
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail || detail; } catch (e) { /* not JSON */ }
    throw new HttpError(r.status, detail);
  }
  return r;
}

function httpState(e) {
  if (e.status === 401) setState("key_rejected", "Key rejected: the service does not accept this API key.", "error");
  else if (e.status === 429) setState("rate_limited", "Rate limited: too many failed attempts from this address; wait a minute.", "error");
  else if (e.status === 0) setState("unreachable", "Server unreachable: is `physiopose serve` running?", "error");
  else setState("error", `Service error ${e.status}: ${e.message}`, "error");
}

// --- participants ---------------------------------------------------------------------------------------------
async function connect() {
  saveKey(apiKey());
  if (!apiKey()) { setState("no_key", "Enter an API key first.", "warn"); return false; }
  try {
    const ids = (await (await api("/v1/participants")).json()).participants;
    const sel = $("participant");
    const keep = sel.value;
    sel.length = 1;
    for (const id of ids) { sel.add(new Option(id, id)); addedHere.delete(id); } // stored now: look them up
    if (ids.includes(keep)) sel.value = keep;
    setState("ready", `Connected: ${ids.length} participant(s). Pick a source and press Start.`, "idle");
    $("start").disabled = false;
    await showStoredRatios();
    return true;
  } catch (e) {
    httpState(e);
    $("start").disabled = true;
    return false;
  }
}

const addedHere = new Set(); // participants added in this page, not yet stored: nothing to ask the service
async function showStoredRatios() {
  const id = $("participant").value;
  const el = $("stored-ratios");
  if (!id) { el.textContent = "Anonymous: starts from the paper's initial ratios, nothing is stored."; return; }
  if (addedHere.has(id)) { el.textContent = "New participant: created by the first session."; return; }
  try {
    const p = await (await api(`/v1/participants/${encodeURIComponent(id)}`)).json();
    const r = p.bone_ratios.ratios;
    el.textContent = `Learnt over ${p.frames_total} frames in ${p.sessions} session(s), reused: ` +
      BONES.map((b) => `${b} ${r[b].toFixed(3)}`).join(", ");
  } catch (e) {
    el.textContent = e.status === 404 ? "New participant: created by the first session." : `(${e.message})`;
  }
}

function addParticipant() {
  const id = $("new-participant").value.trim();
  if (!/^[A-Za-z0-9][A-Za-z0-9._:@-]{0,127}$/.test(id)) {
    setState("bad_participant", "Participant ids are 1-128 letters, digits and . _ : @ - (use a pseudonym).", "warn");
    return;
  }
  const sel = $("participant");
  if (![...sel.options].some((o) => o.value === id)) { sel.add(new Option(id, id)); addedHere.add(id); }
  sel.value = id;
  $("new-participant").value = "";
  showStoredRatios();
}

// --- cameras --------------------------------------------------------------------------------------------------
async function listCameras() {
  if (!navigator.mediaDevices || !navigator.mediaDevices.enumerateDevices) return;
  const sel = $("camera");
  const keep = sel.value;
  const devices = (await navigator.mediaDevices.enumerateDevices()).filter((d) => d.kind === "videoinput");
  sel.length = 1;
  devices.forEach((d, i) => sel.add(new Option(d.label || `camera ${i + 1}`, d.deviceId)));
  if ([...sel.options].some((o) => o.value === keep)) sel.value = keep;
}

async function openCamera(video) {
  const deviceId = $("camera").value;
  const constraints = { video: deviceId ? { deviceId: { exact: deviceId } } : { width: 1280, height: 720 }, audio: false };
  let stream;
  try {
    stream = await navigator.mediaDevices.getUserMedia(constraints);
  } catch (e) {
    if (e.name === "NotAllowedError" || e.name === "SecurityError") {
      setState("no_camera_permission", "No camera permission: allow the camera for this site in the browser's settings, or choose a video file.", "error");
    } else if (e.name === "NotFoundError" || e.name === "OverconstrainedError") {
      setState("no_camera", "No camera found: connect one, pick another, or choose a video file.", "error");
    } else {
      setState("camera_error", `The camera could not be opened: ${e.name} ${e.message}`, "error");
    }
    return null;
  }
  video.srcObject = stream;
  await video.play();
  listCameras();
  const rate = stream.getVideoTracks()[0].getSettings().frameRate;
  return { stream, fps: rate && rate > 20 ? rate : 30 };
}

// --- BlazePose ------------------------------------------------------------------------------------------------
let software = null;
function softwareWebGL() {
  if (software === null) software = detectSoftwareWebGL();
  return software;
}
function detectSoftwareWebGL() {
  try {
    const gl = document.createElement("canvas").getContext("webgl");
    const info = gl && gl.getExtension("WEBGL_debug_renderer_info");
    const name = info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : "";
    return !gl || /swiftshader|llvmpipe|software/i.test(name);
  } catch (e) { return true; }
}

let pose = null;
let poseKey = "";
let onPose = null;
function getPose() {
  const complexity = Number($("model").value);
  const inference = $("inference").value;
  // without a GPU (WebGL in software), the CPU (WebAssembly, XNNPACK) runs BlazePose ~10x faster
  const cpu = inference === "cpu" || (inference === "auto" && softwareWebGL());
  const key = `${complexity}/${cpu}`;
  if (pose && poseKey === key) return pose;
  if (pose) pose.close();
  // eslint-disable-next-line no-undef
  pose = new Pose({ locateFile: (f) => `/vendor/pose/${f}` });
  pose.setOptions({ modelComplexity: complexity, smoothLandmarks: true, enableSegmentation: false, useCpuInference: cpu });
  pose.onResults((r) => onPose && onPose(r));
  poseKey = key;
  return pose;
}

// --- the binary frame format (docs/SERVICE.md "Binary frames", physiopose.service.wire) -------------------------
// little-endian: an 8-byte header (magic, dtype byte 4 = float32, flags 0, uint16 count), then each field for
// every frame of the message. The page sends one frame per message (a live camera: no frame waits for others).
const N_LM = 33;
const FRAMES_MAGIC = [0x50, 0x50, 0x46, 0x31]; // "PPF1"

function encodeFrame(frame) {
  const buf = new ArrayBuffer(8 + 16 + N_LM * 6 * 4);
  const dv = new DataView(buf);
  FRAMES_MAGIC.forEach((c, i) => dv.setUint8(i, c));
  dv.setUint8(4, 4);
  dv.setUint8(5, 0);
  dv.setUint16(6, 1, true);
  dv.setBigInt64(8, BigInt(frame.seq), true);
  dv.setFloat64(16, frame.timestamp_s ?? NaN, true);
  let off = 24;
  const put = (v) => { dv.setFloat32(off, v ?? NaN, true); off += 4; };
  const person = frame.normalized !== null;
  for (let i = 0; i < N_LM; i++) { put(person ? frame.normalized[i][0] : NaN); put(person ? frame.normalized[i][1] : NaN); }
  for (let i = 0; i < N_LM; i++) for (let d = 0; d < 3; d++) put(person ? frame.world[i][d] : NaN);
  for (let i = 0; i < N_LM; i++) put(person ? frame.visibility[i] : NaN);
  return buf;
}

function decodeResults(buf) {
  // a results message ("PPR1") as the JSON protocol's result objects, one per frame
  const dv = new DataView(buf);
  const size = dv.getUint8(4);
  const k = dv.getUint16(6, true);
  const getF = size === 4 ? (o) => dv.getFloat32(o, true) : (o) => dv.getFloat64(o, true);
  const num = (v) => (Number.isNaN(v) ? null : v);
  let off = 8;
  const field = (bytes) => { const at = off; off += bytes * k; return at; };
  const frameAt = field(8), seqAt = field(8), tsAt = field(8);
  const worldAt = field(size * N_LM * 3), camAt = field(size * N_LM * 3);
  const anglesAt = field(size * ANGLES.length), ratiosAt = field(size * BONES.length);
  const costAt = field(size), msAt = field(size), itAt = field(4), detAt = field(1), swAt = field(2);
  const points = (at, j) => {
    const out = [];
    for (let i = 0; i < N_LM; i++) {
      const b = at + (j * N_LM + i) * 3 * size;
      out.push([getF(b), getF(b + size), getF(b + 2 * size)]);
    }
    return out;
  };
  const results = [];
  for (let j = 0; j < k; j++) {
    const detected = dv.getUint8(detAt + j) === 1;
    const seq = Number(dv.getBigInt64(seqAt + 8 * j, true));
    const angles = {};
    ANGLES.forEach((a, i) => { angles[a] = num(getF(anglesAt + (j * ANGLES.length + i) * size)); });
    const ratios = {};
    BONES.forEach((b, i) => { ratios[b] = getF(ratiosAt + (j * BONES.length + i) * size); });
    results.push({
      type: "result",
      frame: Number(dv.getBigInt64(frameAt + 8 * j, true)),
      seq: seq === -1 ? null : seq,
      timestamp_s: num(dv.getFloat64(tsAt + 8 * j, true)),
      detected,
      world: detected ? points(worldAt, j) : null,
      camera_frame: detected ? points(camAt, j) : null,
      angles,
      bone_ratios: ratios,
      swapped: [dv.getUint8(swAt + 2 * j) === 1, dv.getUint8(swAt + 2 * j + 1) === 1],
      cost: num(getF(costAt + j * size)),
      iterations: dv.getInt32(itAt + 4 * j, true),
      server_ms: getF(msAt + j * size),
    });
  }
  return results;
}

// --- the stream -----------------------------------------------------------------------------------------------
class Stream {
  constructor(startMessage) {
    this.startMessage = startMessage;
    this.ws = null;
    this.open = false; // started and accepting frames
    this.stopping = false;
    this.retry = 0;
    this.timer = null;
    this.sentAt = new Map(); // seq -> [performance.now() at capture, at send]
    this.endResolve = null;
    this.ready = new Promise((resolve) => { this.readyResolve = resolve; }); // the first "started"
    this.connect();
  }

  url() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    // browsers cannot set headers on a WebSocket: the key goes in the query (the service redacts it in logs)
    return `${proto}//${location.host}/v1/stream?record=1&api_key=${encodeURIComponent(apiKey())}`;
  }

  connect() {
    this.timer = null;
    let ws;
    try { ws = new WebSocket(this.url()); } catch (e) { this.reconnect(); return; }
    this.ws = ws;
    this.binary = false; // until a "started" offers the binary format
    ws.binaryType = "arraybuffer";
    ws.onopen = () => ws.send(JSON.stringify(this.startMessage));
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") this.message(JSON.parse(ev.data));
      else for (const m of decodeResults(ev.data)) this.message(m);
    };
    ws.onclose = (ev) => this.closed(ev);
  }

  message(m) {
    if (m.type === "started") {
      this.open = true;
      this.binary = !!(m.binary && m.binary.version === 1 && m.binary.dtypes.includes("float32"));
      stats.protocol = this.binary ? "binary" : "json";
      this.retry = 0;
      stats.sessions.push(m.session_id);
      this.readyResolve();
      showRatios(m.bone_ratios.ratios);
      setState("running", `Streaming (session ${m.session_id.slice(0, 8)}${m.resumed ? ", learnt ratios reused" : ""}).`, "running");
    } else if (m.type === "result") {
      const t = this.sentAt.get(m.seq);
      this.sentAt.delete(m.seq);
      onResult(m, t);
    } else if (m.type === "error") {
      if (m.seq !== null && m.seq !== undefined) this.sentAt.delete(m.seq); // nothing will come back for it
      if (m.code === "rate_limited") {
        stats.rateLimited += 1;
        setState("rate_limited", `Rate limited: the service dropped ${stats.rateLimited} frame(s) (more frames/s than it allows).`, "warn");
      } else {
        stats.errors += 1;
        if (m.fatal) this.fatal = m;
        else console.warn("service error", m.code, m.message);
      }
    } else if (m.type === "ended") {
      stats.endedFrames = (stats.endedFrames || 0) + m.frames;
    }
  }

  closed(ev) {
    this.open = false;
    this.ws = null;
    this.sentAt.clear(); // frames in flight on a closed stream get no result
    const reason = ev.reason || "";
    if (this.stopping) { if (this.endResolve) this.endResolve(); return; }
    if (reason.startsWith("unauthorized") || reason.startsWith("key_revoked")) {
      setState("key_rejected", `Key rejected by the service (${reason.split(":")[0]}). Enter a valid key and start again.`, "error");
      stopRun(false);
      return;
    }
    if (reason.startsWith("too_many_auth_failures")) {
      setState("rate_limited", "Rate limited: too many failed authentications from this address; retrying in a minute.", "error");
      this.reconnect(60000);
      return;
    }
    if (reason.startsWith("too_many_streams")) {
      setState("rate_limited", "Rate limited: this key has too many open streams; retrying.", "error");
    }
    this.reconnect();
  }

  reconnect(delay) {
    stats.reconnects += 1;
    const wait = delay || Math.min(10000, 500 * 2 ** this.retry);
    this.retry += 1;
    if (stats.state !== "rate_limited" || !delay) {
      setState("unreachable", `Server unreachable: reconnecting in ${(wait / 1000).toFixed(1)} s; ${stats.unsent} frame(s) not sent so far.`, "error");
    }
    this.timer = setTimeout(() => this.connect(), wait);
  }

  send(frame, tCapture) {
    if (!this.open || this.ws.readyState !== WebSocket.OPEN) {
      stats.unsent += 1;
      if (stats.state === "unreachable") {
        setState("unreachable", `Server unreachable: reconnecting; ${stats.unsent} frame(s) not sent so far.`, "error");
      }
      return false;
    }
    this.sentAt.set(frame.seq, [tCapture, performance.now()]);
    this.ws.send(this.binary ? encodeFrame(frame) : JSON.stringify(frame));
    stats.sent += 1;
    return true;
  }

  async end() {
    this.stopping = true;
    if (this.timer) clearTimeout(this.timer);
    if (!this.ws) return;
    const closed = new Promise((resolve) => { this.endResolve = resolve; });
    if (this.ws.readyState === WebSocket.OPEN) this.ws.send(JSON.stringify({ type: "end" }));
    else this.ws.close();
    // the service stores the state and the session's record, then closes (1000)
    await Promise.race([closed, new Promise((r) => setTimeout(r, 10000))]);
  }
}

// --- drawing --------------------------------------------------------------------------------------------------
function drawOverlay(image, landmarks) {
  const c = $("overlay");
  if (c.width !== image.width || c.height !== image.height) { c.width = image.width; c.height = image.height; }
  const g = c.getContext("2d");
  g.drawImage(image, 0, 0, c.width, c.height);
  if (!landmarks) return;
  g.lineWidth = Math.max(2, c.width / 320);
  g.strokeStyle = "#3cf";
  g.beginPath();
  for (const [a, b] of EDGES) {
    g.moveTo(landmarks[a].x * c.width, landmarks[a].y * c.height);
    g.lineTo(landmarks[b].x * c.width, landmarks[b].y * c.height);
  }
  g.stroke();
  g.fillStyle = "#fc3";
  for (const p of landmarks) {
    if (p.visibility < 0.5) continue;
    g.fillRect(p.x * c.width - 2, p.y * c.height - 2, 4, 4);
  }
}

const view3d = { ok: false };
function init3d() {
  const el = $("three");
  try {
    const renderer = new THREE.WebGLRenderer({ antialias: true });
    renderer.setSize(el.clientWidth, el.clientHeight);
    el.appendChild(renderer.domElement);
    const scene = new THREE.Scene();
    scene.background = new THREE.Color(0x111111);
    const camera = new THREE.PerspectiveCamera(45, el.clientWidth / el.clientHeight, 0.05, 50);
    camera.position.set(1.6, 0.6, 2.6);
    const controls = new OrbitControls(camera, renderer.domElement);
    controls.target.set(0, 0, 0);
    controls.update();
    const grid = new THREE.GridHelper(2, 10, 0x444444, 0x333333);
    grid.position.y = -0.95;
    scene.add(grid);
    const positions = new Float32Array(EDGES.length * 2 * 3);
    const geom = new THREE.BufferGeometry();
    geom.setAttribute("position", new THREE.BufferAttribute(positions, 3));
    const lines = new THREE.LineSegments(geom, new THREE.LineBasicMaterial({ color: 0x66ddff }));
    lines.visible = false;
    scene.add(lines);
    Object.assign(view3d, { ok: true, renderer, scene, camera, controls, geom, positions, lines });
    controls.addEventListener("change", () => renderer.render(scene, camera));
    renderer.render(scene, camera);
  } catch (e) {
    $("three-msg").textContent = `3D view unavailable (WebGL: ${e.message})`;
  }
}

function draw3d(world) {
  if (!view3d.ok) return;
  if (world) {
    const p = view3d.positions;
    let k = 0;
    for (const [a, b] of EDGES) {
      for (const i of [a, b]) {
        // BlazePose world axes (x right, y down, z away from the camera) -> three.js (y up, z towards the viewer)
        p[k++] = world[i][0]; p[k++] = -world[i][1]; p[k++] = -world[i][2];
      }
    }
    view3d.geom.attributes.position.needsUpdate = true;
    view3d.lines.visible = true;
  } else {
    view3d.lines.visible = false;
  }
  view3d.renderer.render(view3d.scene, view3d.camera);
}

// angle rows, plots and bone ratios
const history = Object.fromEntries(ANGLES.map((a) => [a, []]));
function initTables() {
  const tb = $("angles").tBodies[0];
  for (const a of ANGLES) {
    const tr = tb.insertRow();
    const name = tr.insertCell();
    name.textContent = a.replaceAll("_", " ");
    name.title = DEFINITIONS[a.slice(a.indexOf("_") + 1)];
    const v = tr.insertCell();
    v.className = "value";
    v.id = `angle-${a}`;
    v.textContent = "–";
    const c = document.createElement("canvas");
    c.width = 200; c.height = 28;
    c.id = `plot-${a}`;
    tr.insertCell().appendChild(c);
  }
  const rb = $("ratios").tBodies[0];
  for (const b of BONES) {
    const tr = rb.insertRow();
    tr.insertCell().textContent = b.replaceAll("_", " ");
    const v = tr.insertCell();
    v.className = "num";
    v.id = `ratio-${b}`;
    v.textContent = "–";
  }
}

function showRatios(r) {
  for (const b of BONES) if (r[b] !== undefined && r[b] !== null) $(`ratio-${b}`).textContent = r[b].toFixed(4);
}

let plotsDirty = false;
function drawPlots() {
  plotsDirty = false;
  for (const a of ANGLES) {
    const c = $(`plot-${a}`);
    const g = c.getContext("2d");
    g.clearRect(0, 0, c.width, c.height);
    const h = history[a];
    if (h.length < 2) continue;
    const t1 = h[h.length - 1][0];
    g.strokeStyle = "#2a7";
    g.beginPath();
    let pen = false;
    for (const [t, v] of h) {
      if (v === null) { pen = false; continue; }
      const x = c.width * (1 - (t1 - t) / PLOT_SECONDS);
      const y = c.height * (1 - Math.max(0, Math.min(180, v)) / 180);
      if (pen) g.lineTo(x, y); else g.moveTo(x, y);
      pen = true;
    }
    g.stroke();
  }
}

function median(xs) {
  if (!xs.length) return null;
  const s = [...xs].sort((a, b) => a - b);
  return s[Math.floor(s.length / 2)];
}
function pushSample(list, v) { list.push(v); if (list.length > 300) list.shift(); }

function onResult(m, times) {
  stats.results += 1;
  stats.lastResult = m;
  if (m.detected) stats.refined += 1;
  draw3d(m.world);
  const now = performance.now();
  if (times) {
    pushSample(stats.rttSamples, now - times[1]);
    if (m.detected) pushSample(stats.e2eSamples, now - times[0]); // frame taken -> refined skeleton drawn
    stats.rttMs = median(stats.rttSamples);
    stats.e2eMs = median(stats.e2eSamples);
  }
  const t = m.timestamp_s ?? m.frame / 30;
  for (const a of ANGLES) {
    const v = m.angles[a];
    const el = $(`angle-${a}`);
    el.textContent = v === null || v === undefined ? "–" : v.toFixed(1);
    el.dataset.value = v === null || v === undefined ? "" : String(v);
    el.dataset.frame = String(m.frame);
    const h = history[a];
    h.push([t, v ?? null]);
    while (h.length && h[0][0] < t - PLOT_SECONDS) h.shift();
  }
  stats.shownFrame = m.frame;
  stats.shownSession = stats.sessions[stats.sessions.length - 1];
  showRatios(m.bone_ratios);
  if (!plotsDirty) { plotsDirty = true; requestAnimationFrame(drawPlots); }
  $("rtt").textContent = stats.rttMs === null ? "–" : stats.rttMs.toFixed(0);
  $("e2e").textContent = stats.e2eMs === null ? "–" : stats.e2eMs.toFixed(0);
  showCounts();
}

function showCounts() {
  $("counts").textContent = `${stats.captured} taken, ${stats.detected} with a person, ${stats.sent} sent, ` +
    `${stats.refined} refined, ${stats.unsent} not sent (server unreachable), ${stats.rateLimited} rate-limited`;
}

// --- a run ----------------------------------------------------------------------------------------------------
let run = null;

function frameMessage(r, seq, timestamp) {
  const lm = r.poseLandmarks;
  const wl = r.poseWorldLandmarks;
  if (!lm || !wl) return { type: "frame", seq, timestamp_s: timestamp, normalized: null, world: null, visibility: null };
  const r6 = (v) => Math.round(v * 1e6) / 1e6;
  return {
    type: "frame",
    seq,
    timestamp_s: timestamp,
    normalized: lm.map((p) => [r6(p.x), r6(p.y)]),
    world: wl.map((p) => [r6(p.x), r6(p.y), r6(p.z)]),
    visibility: lm.map((p) => r6(Math.min(1, Math.max(0, p.visibility ?? 0)))),
  };
}

function handlePose(r, info) {
  stats.captured += 1;
  const found = !!(r.poseLandmarks && r.poseWorldLandmarks);
  if (found) { stats.detected += 1; run.missing = 0; } else run.missing += 1;
  drawOverlay(r.image, r.poseLandmarks);
  personChange(found ? r.poseLandmarks : null, info);
  if (info.index !== undefined) {
    stats.page2d[info.index] = found ? r.poseLandmarks.map((p) => [p.x, p.y]) : null;
  }
  const msg = frameMessage(r, run.seq++, info.timestamp);
  run.stream.send(msg, info.tCapture);
  if (run.missing >= NO_PERSON_FRAMES && run.stream.open) {
    setState("no_person", "No person in view: step into the camera's view (whole body if possible).", "warn");
  } else if (found && stats.state === "no_person") {
    setState("running", "Streaming.", "running");
  }
  showCounts();
}

function nextFrame(video) {
  // a new camera frame (requestVideoFrameCallback), or 100 ms at most; never a busy loop. Resolves with the time
  // the camera captured the frame when the browser says (metadata.captureTime), else null.
  return new Promise((resolve) => {
    let done = false;
    const finish = (now, meta) => {
      if (done) return;
      done = true;
      const t = meta && meta.captureTime;
      resolve(t && t <= performance.now() && performance.now() - t < 1000 ? t : null);
    };
    if (video.requestVideoFrameCallback) video.requestVideoFrameCallback(finish);
    setTimeout(finish, 100);
  });
}

async function cameraLoop(video) {
  while (run && run.active) {
    const captured = await nextFrame(video);
    if (!run || !run.active) break;
    if (video.readyState < 2) continue;
    const tSend = performance.now();
    const tCapture = captured ?? tSend; // end to end counts from the camera's capture time when known
    run.pending = { tCapture, timestamp: (tSend - run.t0) / 1000 };
    await getPose().send({ image: video }, nextPoseMs(tSend));
    const now = performance.now();
    pushSample(stats.blazeposeSamples, now - tSend);
    if (captured !== null) stats.captureTimes = (stats.captureTimes || 0) + 1;
    stats.blazeposeMs = median(stats.blazeposeSamples);
    run.frameTimes.push(now);
    while (run.frameTimes.length > 30) run.frameTimes.shift();
    if (run.frameTimes.length > 1) {
      stats.fps = (run.frameTimes.length - 1) / ((now - run.frameTimes[0]) / 1000);
      $("fps").textContent = stats.fps.toFixed(1);
    }
  }
}

function seek(video, t) {
  return new Promise((resolve) => {
    video.addEventListener("seeked", () => resolve(), { once: true });
    video.currentTime = t;
  });
}

async function fileLoop(video, fps) {
  const n = Math.floor(video.duration * fps + 1e-6);
  stats.fileFrames = n;
  const t0 = performance.now();
  const base = lastPoseMs + 1000; // the file's time line after anything BlazePose saw before (another run)
  for (let i = 0; i < n && run && run.active; i++) {
    await seek(video, (i + 0.5) / fps); // the middle of frame i's display interval: exactly frame i
    const tCapture = performance.now();
    run.pending = { tCapture, timestamp: i / fps, index: i };
    await getPose().send({ image: video }, nextPoseMs(base + (i * 1000) / fps));
    stats.fps = (i + 1) / ((performance.now() - t0) / 1000);
    $("fps").textContent = stats.fps.toFixed(1);
  }
}

async function startRun() {
  if (run) return;
  saveKey(apiKey());
  $("summary").hidden = true;
  clearWarnings();
  const video = $("video");
  const source = document.querySelector("input[name=source]:checked").value;
  let fps = 30;
  let width;
  let height;
  let media = null;
  if (source === "file") {
    const f = $("file").files[0];
    if (!f) { setState("no_file", "Choose a video file first.", "warn"); return; }
    video.srcObject = null;
    video.src = URL.createObjectURL(f); // a local object URL: the file is read by this browser only
    await new Promise((resolve, reject) => {
      video.onloadeddata = resolve;
      video.onerror = () => reject(new Error("this browser cannot decode the file"));
    }).catch((e) => {
      setState("bad_file", `Cannot play the file: ${e.message} (browsers play H.264 MP4 and VP8/VP9 WebM, not OpenCV's mp4v).`, "error");
    });
    if (!video.videoWidth) return;
    fps = Number($("file-fps").value) || 30;
  } else {
    media = await openCamera(video);
    if (!media) return;
    fps = media.fps;
  }
  width = video.videoWidth;
  height = video.videoHeight;
  const participant = $("participant").value || undefined;
  if (participant) addedHere.delete(participant); // this session creates it: look it up from now on
  const start = { type: "start", fps, camera: { width, height } };
  if (participant) start.participant_id = participant;
  Object.assign(stats, {
    captured: 0, detected: 0, sent: 0, unsent: 0, results: 0, refined: 0, rateLimited: 0, errors: 0,
    reconnects: 0, sessions: [], page2d: [], finished: false, summary: null, rttSamples: [], e2eSamples: [],
    blazeposeSamples: [],
  });
  for (const a of ANGLES) history[a].length = 0;
  run = { active: true, seq: 0, t0: performance.now(), missing: 0, frameTimes: [], media, source, video,
    people: new PersonTracker() };
  run.stream = new Stream(start);
  setState("connecting", "Connecting to the service…", "idle");
  onPose = (r) => handlePose(r, run.pending);
  $("start").disabled = true;
  $("stop").disabled = false;
  // BlazePose starts once the service has started the session (or after 15 s: then frames are counted as not sent)
  await Promise.race([run.stream.ready, new Promise((r) => setTimeout(r, 15000))]);
  try {
    if (source === "file") {
      await fileLoop(video, fps);
      if (run && run.active) await stopRun(true);
    } else {
      await cameraLoop(video);
    }
  } catch (e) {
    setState("error", `BlazePose failed: ${e.message || e}`, "error");
    await stopRun(false);
  }
}

async function stopRun(summary = true) {
  if (!run) return;
  const r = run;
  r.active = false;
  await r.stream.end();
  if (r.media) for (const t of r.media.stream.getTracks()) t.stop();
  run = null;
  onPose = null;
  $("start").disabled = false;
  $("stop").disabled = true;
  if (summary && stats.sessions.length) await showSummary();
  stats.finished = true;
  if (stats.state !== "key_rejected" && stats.state !== "error") {
    setState("stopped", `Stopped. ${stats.sent} frame(s) sent, ${stats.refined} refined, ${stats.unsent} not sent.`, "idle");
  }
}

async function showSummary() {
  // the summary and the files come from the service, from what it refined
  const id = stats.sessions[stats.sessions.length - 1];
  let s;
  try {
    s = await (await api(`/v1/sessions/${id}`)).json();
  } catch (e) {
    $("summary").hidden = false;
    $("summary-text").textContent = `No summary from the service: ${e.message}`;
    return;
  }
  stats.summary = s;
  $("summary").hidden = false;
  $("summary-text").textContent = `${s.frames} frames answered by the service, ${s.frames_detected} refined (a person in view), over ` +
    `${s.duration_s.toFixed(1)} s` + (stats.sessions.length > 1 ? `, last of ${stats.sessions.length} sessions (reconnects)` : "") +
    (s.truncated ? "; the record was truncated at the service's limit" : "") + "." +
    (stats.warnings.length ? ` Warnings during the session: ${stats.warnings.length} (listed under the state line).` : "") +
    " This page follows one person: several people in view at once are not detected here.";
  const tb = $("rom").tBodies[0];
  tb.innerHTML = "";
  for (const a of ANGLES) {
    const v = s.range_of_motion_deg[a];
    const tr = tb.insertRow();
    const name = tr.insertCell();
    name.textContent = a.replaceAll("_", " ");
    name.title = DEFINITIONS[a.slice(a.indexOf("_") + 1)];
    for (const k of ["min", "max", "range"]) {
      const td = tr.insertCell();
      td.className = "num";
      td.textContent = v ? v[k].toFixed(1) : "–";
    }
  }
  const d = $("downloads");
  d.innerHTML = "Download: ";
  for (const name of ["landmarks.csv", "landmarks.csv.meta.json", "refined.trc", "angles.mot"]) {
    const b = document.createElement("button");
    b.className = "secondary";
    b.textContent = name;
    b.dataset.name = name;
    b.onclick = () => download(id, name);
    d.appendChild(b);
  }
}

async function download(id, name) {
  try {
    const blob = await (await api(`/v1/sessions/${id}/${name}`)).blob(); // received from the service
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = `${id.slice(0, 8)}-${name}`;
    a.click();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
  } catch (e) { httpState(e); }
}

// --- wiring ---------------------------------------------------------------------------------------------------
initTables();
init3d();
$("key").value = loadKey();
$("connect").onclick = connect;
$("forget").onclick = () => {
  sessionStorage.removeItem(KEY_ITEM); localStorage.removeItem(KEY_ITEM); $("key").value = "";
  $("start").disabled = true; setState("idle", "Key forgotten. Enter an API key to start.", "idle");
};
$("participant").onchange = showStoredRatios;
$("file").onchange = onFileChosen;
$("add-participant").onclick = addParticipant;
$("start").onclick = startRun;
$("stop").onclick = () => stopRun(true);
if (navigator.mediaDevices) listCameras().catch(() => {});
if ($("key").value) connect();
window.physiopose.api = { connect, startRun, stopRun };
