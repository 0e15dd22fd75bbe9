// gsdt live viewer: frames from a <video> (webcam or local file) go to the tracking service over its WebSocket as
// JPEG; each result's boxes, ids and trails are drawn over the video. Plain JS, no build step, same origin only.
"use strict";

(() => {
  const IN_FLIGHT = 1; // frames sent and not yet answered: one, so frames never pile up in the server's queue
  const TRAIL_POINTS = 30; // centres kept per id
  const TRAIL_FORGET = 90; // results after which an id not seen again is forgotten (keeps the map bounded)
  const STATS_WINDOW = 30; // results over which results/s and latencies are averaged
  const MAX_SIDE = 960; // frames are scaled down to this longest side before JPEG encoding
  const JPEG_QUALITY = 0.85;
  const SUBPROTOCOL = "gsdt.v1";
  const KEY_PREFIX = "gsdt.key.";
  // Closes after which the session lives on (a replica stopping: 1012; the store not answering: 1013): the viewer
  // opens the stream of the same session again, through the same origin (behind a balancer, another replica,
  // which loads the session from the store), after each of these delays in turn; a failed attempt (1006: nothing
  // listens yet) waits for the next. A session that did not survive (4404: one replica, no store) is replaced by
  // a new one, whose ids start again.
  const RESUME_CODES = new Set([1012, 1013]);
  const RESUME_DELAYS_MS = [100, 250, 500, 1000, 2000, 3000, 5000, 5000, 5000, 8000]; // ~25 s in all
  const CLOSE_MEANINGS = {
    1000: "the stream ended",
    1003: "the server refused the stream's query",
    1006: "the connection was lost (server down, or the handshake was refused)",
    1009: "a frame was too large for the server",
    1011: "the server failed on a frame",
    1012: "the server is stopping (a restart)",
    1013: "the session is on another replica and the session store does not answer: try again shortly",
    4401: "unauthorized: enter a valid API key",
    4404: "the session is gone (deleted, or evicted after being idle)",
    4409: "another stream is already attached to this session",
  };

  const $ = (id) => document.getElementById(id);
  const ui = {
    camera: $("camera"), file: $("file"), pause: $("pause"), stop: $("stop"),
    threshold: $("threshold"), thresholdValue: $("threshold-value"), thresholdReset: $("threshold-reset"),
    cameraMotion: $("camera-motion"),
    key: $("key"), error: $("error"), video: $("video"), overlay: $("overlay"), state: $("state"),
    fps: $("fps"), rtt: $("rtt"), serverMs: $("server-ms"), tracks: $("tracks"), frameIndex: $("frame-index"),
    line: $("line"), lineClear: $("line-clear"), count: $("count"), frame: $("frame"),
    session: $("session"), note: $("note"),
  };
  const overlay = ui.overlay.getContext("2d");
  const capture = document.createElement("canvas");
  const captureCtx = capture.getContext("2d");

  const viewer = {
    source: null, // "camera" | "file" | null
    media: null, // the webcam's MediaStream
    fileUrl: null,
    sessionId: null,
    ws: null,
    resuming: null, // {attempt, timer} while the stream is being opened again after a restart; null otherwise
    resumes: 0, // streams opened again after a restart (in this page)
    generation: 0, // bumped by every (re)start and stop: callbacks of an older stream see a stale number
    paused: false,
    ending: false, // the file ended and {"type": "end"} was sent
    encoding: false,
    retry: null, // the timer of pump() waiting for the video's first picture
    inFlight: [], // {sentAt, width, height} of each frame sent and not answered, oldest first
    threshold: null, // null: the model's own threshold
    cameraMotion: false, // the session's camera_motion
    counters: [], // the session's counting lines (SessionOptions.counters), in the sent frames' pixels
    drawing: null, // while a line is being drawn: {start: [x, y] | null}
    results: 0, boxesDrawn: 0, frameErrors: 0, tracksDrawn: 0, dropped: 0,
    lastResult: null, // the result drawn now
    idsSeen: new Set(),
    trails: new Map(), // id -> {points: [[x, y], ...], lastSeen: result number}
    resultTimes: [], rtts: [], serverMs: [],
  };

  // -- colours: a stable, distinct colour per id (golden-angle hues) ---------------------------------------------

  const colours = new Map();
  function colourFor(id) {
    let rgb = colours.get(id);
    if (rgb === undefined) {
      const h = ((id * 137.508) % 360) / 360, s = 0.9, l = 0.55;
      const q = l < 0.5 ? l * (1 + s) : l + s - l * s, p = 2 * l - q;
      const channel = (t) => {
        t = (t + 1) % 1;
        const v = t < 1 / 6 ? p + (q - p) * 6 * t : t < 1 / 2 ? q : t < 2 / 3 ? p + (q - p) * (2 / 3 - t) * 6 : p;
        return Math.round(v * 255);
      };
      rgb = [channel(h + 1 / 3), channel(h), channel(h - 1 / 3)];
      colours.set(id, rgb);
    }
    return rgb;
  }
  const css = (rgb, alpha = 1) => `rgba(${rgb[0]}, ${rgb[1]}, ${rgb[2]}, ${alpha})`;

  // -- display ---------------------------------------------------------------------------------------------------

  function setState(state) {
    document.body.dataset.state = state;
    ui.state.textContent = state;
    const running = viewer.source !== null;
    ui.pause.disabled = !running;
    ui.stop.disabled = !running;
    ui.pause.textContent = viewer.paused ? "Resume" : "Pause";
  }

  function showError(message) {
    ui.error.textContent = message;
    ui.error.hidden = false;
  }

  function clearError() {
    ui.error.textContent = "";
    ui.error.hidden = true;
  }

  function publishCounters() {
    const d = document.body.dataset;
    d.results = String(viewer.results);
    d.tracksDrawn = String(viewer.tracksDrawn);
    d.boxesDrawn = String(viewer.boxesDrawn);
    d.idsSeen = String(viewer.idsSeen.size);
    d.frameErrors = String(viewer.frameErrors);
    d.resumes = String(viewer.resumes);
  }

  const mean = (xs) => xs.reduce((a, b) => a + b, 0) / xs.length;
  function pushBounded(list, value) {
    list.push(value);
    if (list.length > STATS_WINDOW) list.shift();
  }

  function showStats(result) {
    const times = viewer.resultTimes;
    if (times.length >= 2) {
      const span = (times[times.length - 1] - times[0]) / 1000;
      ui.fps.textContent = span > 0 ? ((times.length - 1) / span).toFixed(1) : "–";
    }
    ui.rtt.textContent = viewer.rtts.length ? `${mean(viewer.rtts).toFixed(0)} ms` : "–";
    ui.serverMs.textContent = viewer.serverMs.length ? `${mean(viewer.serverMs).toFixed(0)} ms` : "–";
    ui.tracks.textContent = String(result.tracks.length);
    ui.frameIndex.textContent = String(result.frame_index);
    const counts = result.counts || [];
    ui.count.textContent = counts.length ? `${counts[0].entered} / ${counts[0].exited}` : "–";
  }

  function resetStats() {
    viewer.resultTimes = [];
    viewer.rtts = [];
    viewer.serverMs = [];
    viewer.trails.clear();
    viewer.lastResult = null;
    for (const el of [ui.fps, ui.rtt, ui.serverMs, ui.tracks, ui.frameIndex, ui.count]) el.textContent = "–";
    overlay.clearRect(0, 0, ui.overlay.width, ui.overlay.height);
  }

  function fitOverlay() {
    const w = ui.video.videoWidth, h = ui.video.videoHeight;
    if (w && h && (ui.overlay.width !== w || ui.overlay.height !== h)) {
      ui.overlay.width = w;
      ui.overlay.height = h;
    }
  }

  function draw(result, frame) {
    fitOverlay();
    const W = ui.overlay.width, H = ui.overlay.height;
    const sx = W / frame.width, sy = H / frame.height;
    const line = Math.max(2, Math.round(W / 320));
    const font = Math.max(12, Math.round(W / 45));
    overlay.clearRect(0, 0, W, H);
    // trails first, under the boxes
    for (const t of result.tracks) {
      const [x1, y1, x2, y2] = t.box;
      let trail = viewer.trails.get(t.track_id);
      if (trail === undefined) {
        trail = { points: [] };
        viewer.trails.set(t.track_id, trail);
      }
      trail.points.push([((x1 + x2) / 2) * sx, y2 * sy]); // the feet: where a person walks
      if (trail.points.length > TRAIL_POINTS) trail.points.shift();
      trail.lastSeen = viewer.results;
    }
    for (const [id, trail] of viewer.trails) {
      if (viewer.results - trail.lastSeen > TRAIL_FORGET) viewer.trails.delete(id);
    }
    overlay.lineCap = "round";
    overlay.lineJoin = "round";
    for (const t of result.tracks) {
      const points = viewer.trails.get(t.track_id).points;
      const rgb = colourFor(t.track_id);
      for (let i = 1; i < points.length; i++) {
        overlay.strokeStyle = css(rgb, 0.25 + 0.6 * (i / points.length));
        overlay.lineWidth = line;
        overlay.beginPath();
        overlay.moveTo(points[i - 1][0], points[i - 1][1]);
        overlay.lineTo(points[i][0], points[i][1]);
        overlay.stroke();
      }
    }
    overlay.font = `600 ${font}px system-ui, sans-serif`;
    overlay.textBaseline = "top";
    drawCounters(result.counts || [], sx, sy, line, font);
    for (const t of result.tracks) {
      const rgb = colourFor(t.track_id);
      const x = t.box[0] * sx, y = t.box[1] * sy, w = (t.box[2] - t.box[0]) * sx, h = (t.box[3] - t.box[1]) * sy;
      overlay.setLineDash(t.state === "tentative" ? [line * 3, line * 2] : []);
      overlay.strokeStyle = css(rgb);
      overlay.lineWidth = line;
      overlay.strokeRect(x, y, w, h);
      overlay.setLineDash([]);
      const label = `${t.track_id}  ${t.score.toFixed(2)}`;
      const tw = overlay.measureText(label).width + 8, th = font + 6;
      const ly = y - th >= 0 ? y - th : y;
      overlay.fillStyle = css(rgb);
      overlay.fillRect(x - line / 2, ly, tw, th);
      overlay.fillStyle = "#111";
      overlay.fillText(label, x + 4 - line / 2, ly + 3);
      viewer.idsSeen.add(t.track_id);
    }
    viewer.tracksDrawn = result.tracks.length;
    viewer.boxesDrawn += result.tracks.length;
    viewer.lastResult = result;
  }

  function drawCounters(counts, sx, sy, line, font) {
    // The session's counting lines, with their totals (this frame's result) beside their first point; with the
    // moving-camera switch on, where the result says the line now stands in the image (it keeps its place in the
    // scene).
    const totals = new Map(counts.map((c) => [c.name, c]));
    for (const c of viewer.counters) {
      const t = totals.get(c.name);
      const [[x1, y1], [x2, y2]] = t !== undefined && t.points ? t.points : c.points;
      overlay.strokeStyle = "rgba(255, 221, 0, 0.95)";
      overlay.lineWidth = line + 1;
      overlay.setLineDash([line * 4, line * 2]);
      overlay.beginPath();
      overlay.moveTo(x1 * sx, y1 * sy);
      overlay.lineTo(x2 * sx, y2 * sy);
      overlay.stroke();
      overlay.setLineDash([]);
      if (t !== undefined) {
        const label = `in ${t.entered}  out ${t.exited}`;
        const tw = overlay.measureText(label).width + 8, th = font + 6;
        overlay.fillStyle = "rgba(20, 20, 20, 0.75)";
        overlay.fillRect(x1 * sx + 4, y1 * sy + 4, tw, th);
        overlay.fillStyle = "rgba(255, 221, 0, 0.95)";
        overlay.fillText(label, x1 * sx + 8, y1 * sy + 7);
      }
    }
  }

  function framePoint(event) {
    // Where a click on the video lands in the pixels of the frames sent (scaled as pump() scales them).
    const rect = ui.video.getBoundingClientRect();
    const video = ui.video;
    const scale = Math.min(1, MAX_SIDE / Math.max(video.videoWidth, video.videoHeight));
    const width = Math.round(video.videoWidth * scale), height = Math.round(video.videoHeight * scale);
    const x = ((event.clientX - rect.left) / rect.width) * width;
    const y = ((event.clientY - rect.top) / rect.height) * height;
    return [Math.round(Math.min(Math.max(x, 0), width) * 10) / 10, Math.round(Math.min(Math.max(y, 0), height) * 10) / 10];
  }

  async function patchSession(changes) {
    // The live session takes `changes` from its next frame on (PATCH /v1/sessions/{id}). "applied"; "none" (no
    // session); "moved" (stopped or restarted meanwhile: a session opened since has the page's options); or the
    // error of a refused call to the session that is still the page's.
    const sessionId = viewer.sessionId;
    if (sessionId === null) return "none";
    try {
      await api("PATCH", `v1/sessions/${encodeURIComponent(sessionId)}`, changes);
      return viewer.sessionId === sessionId ? "applied" : "moved";
    } catch (err) {
      return viewer.sessionId === sessionId ? err : "moved";
    }
  }

  async function applyCounters(counters) {
    // The session counts on them from its next frame on; a session opened later is opened with them.
    viewer.counters = counters;
    ui.lineClear.disabled = counters.length === 0;
    const outcome = await patchSession({ counters });
    if (outcome === "applied") {
      ui.note.textContent = counters.length ? "counting line set: tracks crossing it are counted, both ways"
        : "counting line cleared";
    } else if (outcome instanceof Error) {
      showError(outcome.message);
    }
  }

  // -- the service -----------------------------------------------------------------------------------------------

  const apiKey = () => ui.key.value.trim();

  async function api(method, path, body) {
    const headers = {};
    const key = apiKey();
    if (key) headers["Authorization"] = `Bearer ${key}`;
    if (body !== undefined) headers["Content-Type"] = "application/json";
    let response;
    try {
      response = await fetch(new URL(path, document.baseURI), {
        method, headers, body: body === undefined ? undefined : JSON.stringify(body),
        keepalive: method === "DELETE", // a session closed as the page goes away is still deleted
      });
    } catch (err) {
      throw new Error(`${method} /${path}: the server cannot be reached (${err.message})`);
    }
    if (!response.ok) {
      let detail = response.statusText;
      try {
        const e = await response.json();
        detail = `${e.error}: ${e.detail}`;
      } catch (_) { /* not JSON: keep the status text */ }
      throw new Error(`${method} /${path} -> ${response.status} ${detail}`);
    }
    return response.status === 204 ? null : response.json();
  }

  function base64url(text) {
    let binary = "";
    for (const byte of new TextEncoder().encode(text)) binary += String.fromCharCode(byte);
    return btoa(binary).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
  }

  function streamUrl(sessionId) {
    const url = new URL(`v1/sessions/${encodeURIComponent(sessionId)}/stream`, document.baseURI);
    url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
    return url;
  }

  function dropStream() {
    // Forget the current stream and its session (the server forgets it too: DELETE, errors ignored).
    const ws = viewer.ws, sessionId = viewer.sessionId;
    viewer.ws = null;
    viewer.sessionId = null;
    viewer.inFlight = [];
    viewer.ending = false;
    stopResuming();
    if (ws !== null) {
      ws.onopen = ws.onmessage = ws.onclose = ws.onerror = null;
      if (ws.readyState === WebSocket.OPEN || ws.readyState === WebSocket.CONNECTING) ws.close(1000, "viewer");
    }
    if (sessionId !== null) {
      api("DELETE", `v1/sessions/${encodeURIComponent(sessionId)}`).catch(() => {});
    }
    ui.session.textContent = "–";
  }

  async function openStream() {
    const generation = ++viewer.generation;
    dropStream();
    resetStats();
    clearError();
    setState("connecting");
    const options = viewer.threshold === null ? {} : { det_thresh: viewer.threshold };
    if (viewer.counters.length) options.counters = viewer.counters;
    if (viewer.cameraMotion) options.camera_motion = true;
    let info;
    try {
      info = await api("POST", "v1/sessions", options);
    } catch (err) {
      if (generation === viewer.generation) fail(err.message);
      return;
    }
    if (generation !== viewer.generation) { // stopped or restarted meanwhile
      api("DELETE", `v1/sessions/${encodeURIComponent(info.session_id)}`).catch(() => {});
      return;
    }
    viewer.sessionId = info.session_id;
    ui.session.textContent = info.session_id.slice(0, 8);
    connectStream();
  }

  function connectStream() {
    // The WebSocket of the current session (opened first, or again after a restart).
    const protocols = [SUBPROTOCOL];
    const key = apiKey();
    if (key) protocols.push(KEY_PREFIX + base64url(key));
    const ws = new WebSocket(streamUrl(viewer.sessionId), protocols);
    ws.binaryType = "arraybuffer";
    viewer.ws = ws;
    ws.onopen = () => {
      setState(viewer.paused ? "paused" : "streaming");
      pump();
    };
    ws.onmessage = (event) => onMessage(event);
    ws.onclose = (event) => onClose(event);
  }

  function resumed() {
    // The first answer on a stream opened again: the session carried on (the server accepts a stream before it
    // looks the session up, so an open stream alone does not say so: a lost session closes it with 4404).
    viewer.resumes += 1;
    ui.note.textContent = `the server restarted: session ${viewer.sessionId.slice(0, 8)} carried on ` +
      `(reconnected after ${viewer.resuming.attempt} attempt${viewer.resuming.attempt === 1 ? "" : "s"})`;
    stopResuming();
    clearError();
  }

  function stopResuming() {
    if (viewer.resuming !== null && viewer.resuming.timer !== null) clearTimeout(viewer.resuming.timer);
    viewer.resuming = null;
  }

  function resume(event) {
    // Open the session's stream again after the next delay; false when every attempt has been made.
    const attempt = viewer.resuming === null ? 0 : viewer.resuming.attempt;
    if (attempt >= RESUME_DELAYS_MS.length) return false;
    const generation = viewer.generation;
    viewer.resuming = {
      attempt: attempt + 1,
      timer: setTimeout(() => {
        if (generation !== viewer.generation || viewer.resuming === null) return; // stopped meanwhile
        viewer.resuming.timer = null;
        connectStream();
      }, RESUME_DELAYS_MS[attempt]),
    };
    setState("reconnecting");
    ui.note.textContent = `${CLOSE_MEANINGS[event.code] || `closed ${event.code}`}: reconnecting to session ` +
      `${viewer.sessionId.slice(0, 8)} (attempt ${attempt + 1} of ${RESUME_DELAYS_MS.length})`;
    return true;
  }

  function onMessage(event) {
    if (typeof event.data !== "string") return; // results are JSON text (the default format)
    let message;
    try {
      message = JSON.parse(event.data);
    } catch (_) {
      showError(`the server sent a message that is not JSON: ${event.data.slice(0, 80)}`);
      return;
    }
    const now = performance.now();
    if (viewer.resuming !== null && (message.type === "result" || message.type === "error")) resumed();
    if (message.type === "result") {
      const dropped = (message.dropped_frames || []).length; // none while IN_FLIGHT <= the server's queue
      viewer.dropped += dropped;
      for (let i = 0; i < dropped; i++) viewer.inFlight.shift();
      const frame = viewer.inFlight.shift();
      if (frame === undefined) return;
      viewer.results += 1;
      pushBounded(viewer.resultTimes, now);
      pushBounded(viewer.rtts, now - frame.sentAt);
      if (message.timings_ms && message.timings_ms.total !== undefined) {
        pushBounded(viewer.serverMs, message.timings_ms.total);
      }
      draw(message, frame);
      showStats(message);
    } else if (message.type === "error") {
      viewer.inFlight.shift();
      viewer.frameErrors += 1;
      showError(`frame refused: ${message.error}: ${message.detail}`);
    } else if (message.type === "end") {
      ui.note.textContent = `stream ended: ${message.frames_processed} frames processed, ` +
        `${message.frames_dropped} dropped`;
    }
    publishCounters();
    pump();
  }

  function onClose(event) {
    const ended = viewer.ending && event.code === 1000;
    viewer.ws = null;
    viewer.inFlight = [];
    if (ended) {
      setState("ended");
      return;
    }
    const carryOn = viewer.source !== null && viewer.sessionId !== null;
    if (carryOn && (RESUME_CODES.has(event.code) || (viewer.resuming !== null && event.code === 1006))) {
      if (resume(event)) return;
    } else if (carryOn && viewer.resuming !== null && event.code === 4404) {
      // the session did not survive the restart (one replica, sessions in its memory): a new one
      const lost = viewer.sessionId.slice(0, 8);
      viewer.sessionId = null; // gone: nothing to delete
      openStream().then(() => {
        ui.note.textContent = `the server restarted without session ${lost} (no session store): ` +
          "a new session, ids start again";
      });
      return;
    }
    stopResuming();
    const meaning = CLOSE_MEANINGS[event.code] || "";
    let reason = event.reason;
    try {
      const parsed = JSON.parse(reason);
      reason = Object.entries(parsed).map(([k, v]) => `${k}=${v}`).join(" ");
    } catch (_) { /* a plain reason */ }
    fail(`WebSocket closed: code ${event.code}${reason ? ` (${reason})` : ""}${meaning ? ` - ${meaning}` : ""}`);
  }

  function fail(message) {
    showError(message);
    setState("error");
  }

  // -- frames ----------------------------------------------------------------------------------------------------

  function pump() {
    const ws = viewer.ws, video = ui.video;
    if (ws === null || ws.readyState !== WebSocket.OPEN || viewer.paused || viewer.ending || viewer.encoding) return;
    if (viewer.inFlight.length >= IN_FLIGHT) return;
    if (viewer.source === "file" && video.ended) {
      viewer.ending = true;
      ws.send(JSON.stringify({ type: "end" })); // the server answers what is queued, says "end", closes
      return;
    }
    if (video.readyState < HTMLMediaElement.HAVE_CURRENT_DATA || !video.videoWidth) {
      if (viewer.retry === null) { // no picture yet: look again soon (one timer, however often pump is called)
        viewer.retry = setTimeout(() => { viewer.retry = null; pump(); }, 30);
      }
      return;
    }
    const scale = Math.min(1, MAX_SIDE / Math.max(video.videoWidth, video.videoHeight));
    const width = Math.round(video.videoWidth * scale), height = Math.round(video.videoHeight * scale);
    if (capture.width !== width || capture.height !== height) {
      capture.width = width;
      capture.height = height;
    }
    captureCtx.drawImage(video, 0, 0, width, height);
    viewer.encoding = true;
    const generation = viewer.generation;
    capture.toBlob((blob) => {
      viewer.encoding = false;
      if (generation !== viewer.generation || viewer.ws !== ws || ws.readyState !== WebSocket.OPEN) {
        // this frame's stream is gone; a stream opened meanwhile found the encoder busy and sent nothing, and no
        // answer will come to ask again: it gets a frame of its own now
        pump();
        return;
      }
      if (viewer.paused) return; // paused while encoding: this frame is not sent
      if (blob === null) {
        fail("the browser could not encode the frame as JPEG");
        return;
      }
      viewer.inFlight.push({ sentAt: performance.now(), width, height });
      ws.send(blob);
    }, "image/jpeg", JPEG_QUALITY);
  }

  // -- sources ---------------------------------------------------------------------------------------------------

  function stopSource() {
    if (viewer.media !== null) {
      for (const track of viewer.media.getTracks()) track.stop();
      viewer.media = null;
    }
    ui.video.pause();
    ui.video.srcObject = null;
    ui.video.removeAttribute("src");
    ui.video.controls = false;
    if (viewer.fileUrl !== null) {
      URL.revokeObjectURL(viewer.fileUrl);
      viewer.fileUrl = null;
    }
    viewer.source = null;
  }

  async function startCamera() {
    stop();
    clearError();
    if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      fail("this browser gives no camera here: the webcam needs a secure context (https, or http on localhost); " +
        "a video file works anyway");
      return;
    }
    try {
      viewer.media = await navigator.mediaDevices.getUserMedia({
        video: { width: { ideal: 640 }, height: { ideal: 480 } }, audio: false,
      });
    } catch (err) {
      fail(`the webcam could not be opened: ${err.name}: ${err.message}`);
      return;
    }
    viewer.source = "camera";
    ui.video.srcObject = viewer.media;
    try {
      await ui.video.play();
    } catch (err) {
      fail(`the webcam does not play: ${err.message}`);
      return;
    }
    await openStream();
  }

  async function startFile(file) {
    stop();
    clearError();
    viewer.source = "file";
    viewer.fileUrl = URL.createObjectURL(file);
    ui.video.src = viewer.fileUrl;
    ui.video.controls = true;
    try {
      await ui.video.play();
    } catch (err) {
      const detail = ui.video.error ? ui.video.error.message || `media error ${ui.video.error.code}` : err.message;
      fail(`${file.name} does not play in this browser: ${detail}`);
      return;
    }
    await openStream();
  }

  function stop() {
    viewer.generation += 1;
    dropStream();
    stopSource();
    viewer.paused = false;
    resetStats();
    ui.note.textContent = "";
    setState("idle");
  }

  function togglePause() {
    if (viewer.source === null) return;
    viewer.paused = !viewer.paused;
    if (viewer.source === "file") {
      if (viewer.paused) ui.video.pause(); else ui.video.play().catch(() => {});
    }
    if (!viewer.paused && viewer.ws === null && viewer.resuming === null) {
      openStream(); // the stream closed meanwhile (e.g. the idle session was evicted): a new session
      return;
    }
    // while the stream is being opened again the state stays "reconnecting" (the reopened stream sets its own)
    setState(viewer.resuming !== null ? "reconnecting" : viewer.paused ? "paused" : "streaming");
    pump();
  }

  // -- controls --------------------------------------------------------------------------------------------------

  function showThreshold() {
    ui.thresholdValue.textContent = viewer.threshold === null ? "model default" : viewer.threshold.toFixed(2);
  }

  async function applyThreshold(value) {
    // The threshold is the tracker's (det_thresh: detections at or below it neither start nor continue tracks).
    // A live session takes it from its next frame on (PATCH), its tracks and ids going on; without one (or where
    // the session is gone) the next session is opened with it.
    viewer.threshold = value;
    showThreshold();
    if (viewer.source === null) return;
    const label = value === null ? "model default" : value.toFixed(2);
    const outcome = await patchSession({ det_thresh: value });
    if (outcome === "applied") ui.note.textContent = `threshold ${label}: from the next frame, ids go on`;
    if (outcome === "applied" || outcome === "moved") return;
    openStream();
    ui.note.textContent = `threshold ${label}: new session, ids restart`;
  }

  async function applyCameraMotion(on) {
    // camera_motion: the session follows the camera's own motion from its next frames on (PATCH); a session
    // opened later is opened with it.
    viewer.cameraMotion = on;
    const outcome = await patchSession({ camera_motion: on });
    if (outcome === "applied") ui.note.textContent = on ? "moving camera: the tracks follow the image's motion"
      : "fixed camera: camera motion off";
    else if (outcome instanceof Error) showError(outcome.message);
  }

  ui.camera.addEventListener("click", () => { startCamera(); });
  ui.file.addEventListener("change", () => {
    const file = ui.file.files && ui.file.files[0];
    if (file) startFile(file);
  });
  ui.line.addEventListener("click", () => {
    viewer.drawing = { start: null };
    ui.frame.classList.add("drawing");
    ui.note.textContent = "click the line's two ends on the video (its right-hand side, walking from the first " +
      "point to the second, is 'in')";
  });
  ui.lineClear.addEventListener("click", () => applyCounters([]));
  ui.frame.addEventListener("click", (event) => {
    if (viewer.drawing === null || !ui.video.videoWidth) return;
    const point = framePoint(event);
    if (viewer.drawing.start === null) {
      viewer.drawing.start = point;
      return;
    }
    const start = viewer.drawing.start;
    viewer.drawing = null;
    ui.frame.classList.remove("drawing");
    if (start[0] === point[0] && start[1] === point[1]) return; // one point twice: no line
    applyCounters([{ name: "line", kind: "line", points: [start, point] }]);
  });
  ui.pause.addEventListener("click", togglePause);
  ui.stop.addEventListener("click", stop);
  ui.threshold.addEventListener("input", () => {
    ui.thresholdValue.textContent = Number(ui.threshold.value).toFixed(2);
  });
  ui.threshold.addEventListener("change", () => applyThreshold(Number(ui.threshold.value)));
  ui.thresholdReset.addEventListener("click", () => applyThreshold(null));
  ui.cameraMotion.addEventListener("change", () => applyCameraMotion(ui.cameraMotion.checked));
  ui.video.addEventListener("loadedmetadata", fitOverlay);
  ui.video.addEventListener("playing", pump);
  ui.video.addEventListener("ended", pump);
  ui.video.addEventListener("play", () => {
    // a file played again after its stream ended: a new stream
    if (viewer.source === "file" && viewer.ws === null && document.body.dataset.state === "ended") openStream();
  });
  ui.video.addEventListener("error", () => {
    if (viewer.source === "file") {
      const e = ui.video.error;
      fail(`the video cannot be decoded: ${e ? e.message || `media error ${e.code}` : "unknown error"}`);
    }
  });
  window.addEventListener("pagehide", () => {
    viewer.generation += 1;
    dropStream();
  });

  showThreshold();
  setState("idle");
  publishCounters();
  // for tests and the curious: the colour an id is drawn in, and the live state
  window.gsdtViewer = { colourFor, viewer };
})();
