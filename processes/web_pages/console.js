// The operator console: cameras, the episode, its buttons, and the monitor's figures.
"use strict";

const $ = (id) => document.getElementById(id);
const cameras = {}; // name -> {canvas, label, frames, shownAt}
teledemo.frames = []; // [camera, seq, frame stamp ns, shown ns on the server's clock]
let episode = null;
let episodeAt = 0;

function cameraView(name) {
  if (cameras[name]) return cameras[name];
  const box = document.createElement("div");
  box.className = "camera";
  const canvas = document.createElement("canvas");
  canvas.id = `camera-${name}`;
  const label = document.createElement("div");
  label.className = "label";
  label.textContent = name;
  box.append(canvas, label);
  $("cameras").append(box);
  cameras[name] = { canvas, label, frames: 0, since: performance.now() };
  return cameras[name];
}

async function onFrame(buffer) {
  const headLength = new DataView(buffer).getUint32(0, true);
  const head = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, headLength)));
  const jpeg = new Blob([new Uint8Array(buffer, 4 + headLength)], { type: "image/jpeg" });
  const view = cameraView(head.camera);
  try {
    const bitmap = await createImageBitmap(jpeg);
    if (view.canvas.width !== bitmap.width) {
      view.canvas.width = bitmap.width;
      view.canvas.height = bitmap.height;
    }
    view.canvas.getContext("2d").drawImage(bitmap, 0, 0);
    bitmap.close();
  } finally {
    // Drawn (or undrawable): ask for the next one. One frame per camera is in flight.
    send({ type: "ack", camera: head.camera, seq: head.seq });
  }
  const shownNs = pageNow() * 1e6 - teledemo.clockOffsetNs;
  teledemo.frames.push([head.camera, head.seq, head.stamp_ns, shownNs]);
  if (teledemo.frames.length > 5000) teledemo.frames.splice(0, 1000);
  view.frames += 1;
  const dt = (performance.now() - view.since) / 1000;
  if (dt >= 1) {
    view.label.textContent = `${head.camera}: ${(view.frames / dt).toFixed(0)} fps shown, ` +
      `${((shownNs - head.stamp_ns) / 1e6).toFixed(0)} ms behind`;
    view.frames = 0;
    view.since = performance.now();
  }
}

function showEpisode(ep) {
  if (!ep) return;
  episode = ep;
  episodeAt = performance.now();
  const el = $("state");
  el.textContent = episodeText(ep);
  el.className = ep.state === "recording" ? "recording" : "";
  $("saved").textContent = ep.saved;
  $("ratio").textContent = ep.labelled ? `${ep.succeeded}/${ep.labelled}` +
    ` (${Math.round((100 * ep.succeeded) / ep.labelled)}%)` : "-";
  if (ep.state === "recording" && ep.task) $("state").textContent += `: ${ep.task}`;
}

function tick() {
  if (episode && episode.state === "recording") {
    const t = episode.duration_s + (performance.now() - episodeAt) / 1000;
    $("duration").textContent = `${t.toFixed(1)} s`;
  } else {
    $("duration").textContent = "-";
  }
}
setInterval(tick, 100);

function rows(table, items, cells) {
  const body = $(table).querySelector("tbody");
  body.replaceChildren(...items.map((item) => {
    const tr = document.createElement("tr");
    for (const [text, cls] of cells(item)) {
      const td = document.createElement("td");
      td.textContent = text ?? "-";
      if (cls) td.className = cls;
      tr.append(td);
    }
    return tr;
  }));
}

teledemo.handlers.hello = (msg) => {
  teledemo.client = msg.client;
  teledemo.keys = msg.keys;
  if (!$("task").value) $("task").value = msg.task || "";
  for (const kbd of document.querySelectorAll("kbd[data-key]")) {
    kbd.textContent = msg.keys[kbd.dataset.key]?.key || "";
  }
};

teledemo.handlers.episode = (msg) => showEpisode(msg);

// Who is in control (mapper: control/source), shown once a policy runs in the rig.
const CONTROL_TEXT = { policy: "POLICY in control", human: "HUMAN in control", paused: "PAUSED" };
teledemo.handlers.control = (msg) => {
  const banner = $("control");
  banner.hidden = false;
  banner.className = msg.source;
  $("control-source").textContent = CONTROL_TEXT[msg.source] +
    (msg.source === "human" && msg.device ? ` (${msg.device})` : "");
  $("control-detail").textContent = `${msg.reason} · ${msg.interventions} takeover(s)`;
  $("control-pause-label").textContent = msg.source === "paused" ? "Resume" : "Pause";
};

function controlRequest(action) {
  send({ type: "control", action });
}
$("control-pause").onclick = () => controlRequest("pause_toggle");
$("control-takeover").onclick = () => controlRequest("takeover");
$("control-handback").onclick = () => controlRequest("handback");
const CONTROL_ACTIONS = ["takeover", "handback", "pause", "resume", "pause_toggle"];

teledemo.handlers.snapshot = (snap) => {
  teledemo.snapshot = snap;
  if (snap.episode) {
    showEpisode({ ...snap.episode, message: "" });
    $("disk").textContent = snap.episode.disk;
  }
  $("warnings").replaceChildren(...snap.warnings.map((w) => {
    const li = document.createElement("li");
    li.textContent = w;
    return li;
  }));
  rows("processes", snap.processes, (p) => [
    [p.process], [p.machine],
    [p.state, p.state === "alive" ? "ok" : p.state === "stopped" ? "" : "bad"],
    [p.cpu_percent == null ? null : p.cpu_percent.toFixed(0)],
    [p.loop_hz == null ? null : p.loop_hz.toFixed(0)], [p.missed], [p.scheduling],
  ]);
  rows("topics", snap.topics, (t) => [
    [t.topic], [t.rate_hz.toFixed(1)], [t.expected_hz], [t.dropped],
    [t.problem, t.problem ? "warn" : ""],
  ]);
  $("clocks").textContent = snap.clocks.join("\n");
};

function episodeRequest(action, extra = {}) {
  send({ type: "episode", action, task: $("task").value, ...extra });
}

$("start").onclick = () => episodeRequest("start");
$("stop").onclick = () => episodeRequest("stop");
$("discard").onclick = () => episodeRequest("discard");
$("rerecord").onclick = () => episodeRequest("rerecord");
$("success").onclick = () => episodeRequest("label_success");
$("failure").onclick = () => episodeRequest("label_failure");
estopControls($("estop"));

// The keyboard device's keys (launch.yaml input.keyboard.buttons), each doing what the
// mapper does on it (mapper.events): the server sends both in its hello.
const KEY_NAMES = { enter: "Enter", right: "ArrowRight", left: "ArrowLeft", up: "ArrowUp",
  down: "ArrowDown", backspace: "Backspace", esc: "Escape", space: " ", tab: "Tab" };
document.addEventListener("keydown", (ev) => {
  if (ev.target === $("task") || ev.repeat || !teledemo.keys) return;
  for (const { key, action } of Object.values(teledemo.keys)) {
    if ((KEY_NAMES[key] || key) === ev.key) {
      ev.preventDefault();
      if (CONTROL_ACTIONS.includes(action)) controlRequest(action);
      else episodeRequest(action);
    }
  }
});

connect("console", onFrame);
