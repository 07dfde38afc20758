// Shared by both pages: the socket (token in a cookie), the clock pings and the replies.
"use strict";

// The token came in the address; the server set it as a cookie, so drop it from the
// address bar (and from the history, screenshots and shoulder-surfers).
if (location.search.includes("token=")) {
  history.replaceState(null, "", location.pathname);
}

const pageNow = () => performance.timeOrigin + performance.now(); // ms, this page's clock

const teledemo = (window.teledemo = {
  connected: false,
  clockOffsetNs: 0, // this page's clock minus the server's, as the server measured it
  clockRttNs: 0,
  replies: [],
  handlers: {},
  socket: null,
});

function connect(page, onBinary) {
  const ws = new WebSocket(`wss://${location.host}/ws?page=${page}`);
  ws.binaryType = "arraybuffer";
  teledemo.socket = ws;
  ws.onopen = () => setConnected(true);
  ws.onclose = () => {
    setConnected(false);
    setTimeout(() => connect(page, onBinary), 1000);
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") {
      if (onBinary) onBinary(ev.data);
      return;
    }
    const msg = JSON.parse(ev.data);
    if (msg.type === "ping") {
      send({ type: "pong", id: msg.id, t: pageNow() });
    } else if (msg.type === "clock") {
      teledemo.clockOffsetNs = msg.offset_ns;
      teledemo.clockRttNs = msg.rtt_ns;
    } else if (msg.type === "reply") {
      teledemo.replies.push(msg);
      note(msg.ok ? msg.text : `refused: ${msg.text}`, !msg.ok);
    }
    const handler = teledemo.handlers[msg.type];
    if (handler) handler(msg);
  };
}

function send(msg) {
  const ws = teledemo.socket;
  if (ws && ws.readyState === WebSocket.OPEN) {
    ws.send(JSON.stringify(msg));
    return true;
  }
  return false;
}

function setConnected(up) {
  teledemo.connected = up;
  const el = document.getElementById("link");
  if (el) {
    el.textContent = up ? "connected" : "disconnected";
    el.className = up ? "ok" : "bad";
  }
}

function note(text, bad) {
  const el = document.getElementById("note");
  if (!el) return;
  el.textContent = text;
  el.className = bad ? "bad" : "";
}

function episodeText(ep) {
  if (!ep) return "logger not seen";
  if (ep.state === "recording") return `RECORDING episode ${ep.index}`;
  return `${ep.state}${ep.index >= 0 ? ` (episode ${ep.index})` : ""}`;
}

function estopControls(button) {
  let engaged = false;
  teledemo.handlers.robot = (msg) => {
    engaged = msg.estop;
    teledemo.estop = engaged;
    button.textContent = engaged ? "E-STOP ENGAGED: tap to release" : "E-STOP";
    button.classList.toggle("engaged", engaged);
  };
  button.addEventListener("click", () => send({ type: "estop", engaged: !engaged }));
}
