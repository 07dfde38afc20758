// The phone teleop page: hold to move; the phone's turn (or its WebXR pose) rotates, the
// stick and the lift bar translate. It sends its state 50 times a second while open: the
// server holds the arm when these stop for 200 ms.
"use strict";

const $ = (id) => document.getElementById(id);
const SEND_EVERY_MS = 20;
const state = { held: false, stick: [0, 0], lift: 0, orientation: null, xr: null };
let seq = 0;
teledemo.sent = 0;

function sendState() {
  seq += 1;
  const ok = send({
    type: "phone", seq, t: pageNow(), held: state.held, stick: state.stick, lift: state.lift,
    orientation: state.orientation, xr: state.xr, gripper: Number($("gripper").value),
  });
  if (ok) teledemo.sent += 1;
}
teledemo.pause = false; // tests stop the messages with this, as a lost network would
setInterval(() => { if (!teledemo.pause) sendState(); }, SEND_EVERY_MS);

// Hold to move: the dead-man switch and the clutch (each press re-anchors on the server).
const hold = $("hold");
function setHeld(down) {
  if (state.held === down) return;
  state.held = down;
  hold.classList.toggle("held", down);
  hold.textContent = down ? "MOVING" : "HOLD TO MOVE";
  if (!teledemo.pause) sendState();
}
hold.addEventListener("pointerdown", (ev) => {
  hold.setPointerCapture(ev.pointerId);
  setHeld(true);
});
for (const ev of ["pointerup", "pointercancel", "lostpointercapture"]) {
  hold.addEventListener(ev, () => setHeld(false));
}
document.addEventListener("visibilitychange", () => { if (document.hidden) setHeld(false); });
window.addEventListener("blur", () => setHeld(false));
hold.addEventListener("contextmenu", (ev) => ev.preventDefault());

// A pad that springs back: the stick (x right, y up) and the lift bar (up).
function springPad(el, onMove, vertical) {
  const knob = el.querySelector(".knob");
  const place = (x, y) => {
    if (vertical) knob.style.top = `${41 - 41 * y}%`;
    else { knob.style.left = `${36 + 36 * x}%`; knob.style.top = `${36 - 36 * y}%`; }
  };
  const move = (ev) => {
    const r = el.getBoundingClientRect();
    const clamp = (v) => Math.max(-1, Math.min(1, v));
    const x = clamp(((ev.clientX - r.left) / r.width) * 2 - 1);
    const y = clamp(1 - ((ev.clientY - r.top) / r.height) * 2);
    onMove(x, y);
    place(x, y);
  };
  el.addEventListener("pointerdown", (ev) => { el.setPointerCapture(ev.pointerId); move(ev); });
  el.addEventListener("pointermove", (ev) => { if (el.hasPointerCapture(ev.pointerId)) move(ev); });
  for (const name of ["pointerup", "pointercancel"]) {
    el.addEventListener(name, () => { onMove(0, 0); place(0, 0); });
  }
}
springPad($("stick"), (x, y) => { state.stick = [x, y]; }, false);
springPad($("lift"), (_x, y) => { state.lift = y; }, true);

// Device orientation: iOS asks for permission, from a tap.
function listenOrientation() {
  window.addEventListener("deviceorientation", (ev) => {
    if (ev.alpha === null && ev.beta === null && ev.gamma === null) return; // no sensor
    state.orientation = [ev.alpha || 0, ev.beta || 0, ev.gamma || 0];
  });
  $("sensors").textContent = "motion sensors on";
}
$("sensors").addEventListener("click", async () => {
  const ask = window.DeviceOrientationEvent && DeviceOrientationEvent.requestPermission;
  if (ask) {
    try {
      if ((await DeviceOrientationEvent.requestPermission()) !== "granted") {
        note("motion sensors refused: the stick still works", true);
        return;
      }
    } catch (err) {
      note(`motion sensors: ${err}`, true);
      return;
    }
  }
  listenOrientation();
});
if (!(window.DeviceOrientationEvent && DeviceOrientationEvent.requestPermission)) {
  listenOrientation(); // Android and desktop browsers need no prompt
}

// WebXR (Android Chrome): the phone's 6-DoF pose instead of orientation and the stick.
async function offerXr() {
  if (!navigator.xr || !(await navigator.xr.isSessionSupported("immersive-ar"))) return;
  const button = $("xr");
  button.hidden = false;
  button.addEventListener("click", async () => {
    try {
      await startXr(button);
    } catch (err) {
      note(`6-DoF: ${err}`, true);
    }
  });
}

async function startXr(button) {
  const session = await navigator.xr.requestSession("immersive-ar", {
    optionalFeatures: ["dom-overlay"], domOverlay: { root: document.body },
  });
  // Frames come only to a session with a layer to draw in: a transparent WebGL one.
  const gl = document.createElement("canvas").getContext("webgl", { xrCompatible: true });
  session.updateRenderState({ baseLayer: new XRWebGLLayer(session, gl) });
  const space = await session.requestReferenceSpace("local");
  const onFrame = (_t, frame) => {
    const pose = frame.getViewerPose(space);
    if (pose) {
      const p = pose.transform.position, q = pose.transform.orientation;
      state.xr = [p.x, p.y, p.z, q.w, q.x, q.y, q.z];
    }
    session.requestAnimationFrame(onFrame);
  };
  session.requestAnimationFrame(onFrame);
  session.addEventListener("end", () => { state.xr = null; button.textContent = "6-DoF (AR)"; });
  button.textContent = "6-DoF on";
}
offerXr();

teledemo.handlers.episode = (ep) => { $("state").textContent = episodeText(ep); };
teledemo.handlers.snapshot = (snap) => {
  if (snap.episode) $("state").textContent = episodeText(snap.episode);
};
const episodeRequest = (action, extra = {}) => send({ type: "episode", action, ...extra });
$("start").onclick = () => episodeRequest("start");
$("stop").onclick = () => episodeRequest("stop");
$("discard").onclick = () => episodeRequest("discard");
$("success").onclick = () => episodeRequest("label_success");
$("failure").onclick = () => episodeRequest("label_failure");
estopControls($("estop"));

connect("phone", null);
