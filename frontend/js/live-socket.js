// The live WebSocket (/api/live?token=): subscribe JSON, binary TILF frames of min/max buckets, JSON
// broadcasts (run state, alarms, timing, operator events). Wire protocol: backend/services/live.py.
// Reconnects by itself: a lost link is reported to the page (never silently ignored) and retried.

const MAGIC = 0x464c4954; // "TILF" read as a little-endian u32
const HEADER_BYTES = 40;

// Decode one binary frame. Views on the frame's ArrayBuffer, no copies: the arrays are aligned by design.
export function decodeFrame(buf) {
  if (buf.byteLength < HEADER_BYTES) throw new Error(`frame too short (${buf.byteLength} bytes)`);
  const dv = new DataView(buf);
  if (dv.getUint32(0, true) !== MAGIC) throw new Error("frame: bad magic");
  const version = dv.getUint16(4, true);
  if (version !== 1) throw new Error(`frame: version ${version} not understood`);
  const C = dv.getUint16(6, true);
  const n = dv.getUint32(8, true);
  if (buf.byteLength !== HEADER_BYTES + 8 * n + 8 * n * C) throw new Error("frame: size does not match n, C");
  const f = {
    C, n,
    seq: dv.getUint32(12, true),
    framesDropped: dv.getUint32(16, true),
    bucketsDropped: dv.getUint32(20, true),
    wallTime: dv.getFloat64(24, true),
    sub: dv.getUint32(32, true),
    bucketTicks: dv.getUint32(36, true),
    t: new Float64Array(buf, HEADER_BYTES, n),
    min: new Array(C),
    max: new Array(C),
  };
  const base = HEADER_BYTES + 8 * n;
  for (let c = 0; c < C; c++) {
    f.min[c] = new Float32Array(buf, base + 8 * n * c, n);
    f.max[c] = new Float32Array(buf, base + 8 * n * c + 4 * n, n);
  }
  return f;
}

export class LiveSocket {
  // handlers: onFrame(frame, subscribed), onMessage(obj), onStatus(status, detail)
  constructor(token, handlers) {
    this.token = token;
    this.h = handlers;
    this.ws = null;
    this.request = null; // the last subscribe request, re-sent on reconnect
    this.subscribed = null; // the server's "subscribed" reply in force
    this.retryMs = 500;
    this.closed = false;
    this.stats = { frames: 0, buckets: 0, seqGaps: 0, serverFramesDropped: 0, serverBucketsDropped: 0,
      messages: 0, badFrames: 0, reconnects: 0, latencyS: null };
    this._nextSeq = 0;
  }

  connect() {
    if (this.closed) return;
    const proto = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${proto}://${location.host}/api/live?token=${encodeURIComponent(this.token)}`);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    this.h.onStatus("connecting");
    ws.onopen = () => {
      this.retryMs = 500;
      this.h.onStatus("open");
      if (this.request) ws.send(JSON.stringify(this.request));
    };
    ws.onmessage = (ev) => this._onMessage(ev.data);
    ws.onclose = (ev) => {
      this.subscribed = null;
      if (this.closed) return;
      if (ev.code === 4401) {
        this.h.onStatus("unauthorized", ev.reason || "token refused");
        return; // no retry: the token is not valid
      }
      this.h.onStatus("lost", ev.reason || `connection closed (code ${ev.code})`);
      this.stats.reconnects++;
      setTimeout(() => this.connect(), this.retryMs);
      this.retryMs = Math.min(this.retryMs * 2, 5000);
    };
  }

  // channels: list of signal names; the subscription replaces the previous one
  subscribe(channels, pointsPerS = 50, maxFrameHz = 60) {
    this.request = { type: "subscribe", channels, points_per_s: pointsPerS, max_frame_hz: maxFrameHz };
    if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(JSON.stringify(this.request));
  }

  close() {
    this.closed = true;
    if (this.ws) this.ws.close();
  }

  _onMessage(data) {
    if (typeof data === "string") {
      let msg;
      try {
        msg = JSON.parse(data);
      } catch {
        return;
      }
      this.stats.messages++;
      if (msg.type === "subscribed") {
        this.subscribed = msg;
        this._nextSeq = 0;
      }
      this.h.onMessage(msg);
      return;
    }
    let f;
    try {
      f = decodeFrame(data);
    } catch (e) {
      this.stats.badFrames++;
      console.warn("live:", e.message);
      return;
    }
    const sub = this.subscribed;
    if (!sub || f.sub !== sub.subscription) return; // a frame of a subscription already replaced
    if (f.seq !== this._nextSeq) this.stats.seqGaps += (f.seq - this._nextSeq) >>> 0;
    this._nextSeq = (f.seq + 1) >>> 0;
    this.stats.frames++;
    this.stats.buckets += f.n;
    this.stats.serverFramesDropped = f.framesDropped;
    this.stats.serverBucketsDropped = f.bucketsDropped;
    this.stats.latencyS = Date.now() / 1000 - f.wallTime;
    this.h.onFrame(f, sub);
  }
}
