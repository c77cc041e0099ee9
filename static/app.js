// RADS dashboard: state over WS /api/stream, commands over REST (bearer token), no build step.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const TOKEN_KEY = "rads-token";
  const HISTORY_S = 10;          // plot window [s]
  const MEAN_WINDOW_S = 3 * 1.42; // "last beats": three beats of the 42 BPM valve model [s]
  const FRAME_INTERVAL_MS = 100;  // annotated frame refresh (10 Hz keeps encoding cheap)

  let token = "";
  let lastState = null;
  const samples = []; // {t, err, speed}
  let userEditingDesired = false;

  // ------------------------------------------------------------------ token
  function loadToken() {
    const m = /(?:^|[#&])token=([^&]+)/.exec(window.location.hash);
    if (m) {
      token = decodeURIComponent(m[1]);
      sessionStorage.setItem(TOKEN_KEY, token);
      window.history.replaceState(null, "", window.location.pathname);
    } else {
      token = sessionStorage.getItem(TOKEN_KEY) || "";
    }
    $("token").value = token;
    showTokenState();
  }
  function showTokenState() {
    const el = $("token-state");
    el.textContent = token ? "token set" : "locked";
    el.classList.toggle("ok", !!token);
  }
  $("token").addEventListener("input", (e) => {
    token = e.target.value.trim();
    sessionStorage.setItem(TOKEN_KEY, token);
    showTokenState();
  });
  $("token-form").addEventListener("submit", (e) => e.preventDefault());

  // ------------------------------------------------------------------ REST
  function say(text, isError) {
    const el = $("msg");
    el.textContent = text;
    el.classList.toggle("err", !!isError);
  }
  function describeError(body, status) {
    if (body && Array.isArray(body.detail)) {
      return body.detail.map((d) => `${(d.loc || []).filter((x) => x !== "body").join(".") || "body"}: ${d.msg}`).join("; ");
    }
    if (body && body.detail) return String(body.detail);
    return `HTTP ${status}`;
  }
  async function send(method, path, body) {
    const headers = { "Content-Type": "application/json" };
    if (token) headers.Authorization = `Bearer ${token}`;
    try {
      const res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
      let data = null;
      try { data = await res.json(); } catch (_) { /* empty body */ }
      if (!res.ok) {
        const hint = res.status === 401 ? " (paste the access token at the top right)" : "";
        say(`${method} ${path} refused: ${describeError(data, res.status)}${hint}`, true);
        return null;
      }
      say(`${method} ${path}: ok${data && data.mode ? ` (mode ${data.mode})` : ""}`, false);
      return data;
    } catch (err) {
      say(`${method} ${path} failed: ${err}`, true);
      return null;
    }
  }

  document.querySelectorAll("button[data-cmd]").forEach((b) => {
    b.addEventListener("click", () => send("POST", `/api/${b.dataset.cmd}`));
  });
  $("ahv").addEventListener("change", async (e) => {
    const wanted = e.target.checked;
    const ok = await send("PUT", "/api/ahv", { enabled: wanted });
    if (!ok && lastState) e.target.checked = lastState.valve_compensation;
  });
  for (const id of ["dx", "dy"]) {
    $(id).addEventListener("focus", () => { userEditingDesired = true; });
    $(id).addEventListener("blur", () => { userEditingDesired = false; });
  }
  $("desired-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const x = parseFloat($("dx").value), y = parseFloat($("dy").value);
    if (!Number.isFinite(x) || !Number.isFinite(y)) { say("desired offset: enter two numbers in mm", true); return; }
    send("PUT", "/api/desired", { x_mm: x, y_mm: y });
  });

  // ------------------------------------------------------------------ rendering
  const fmt = (v, d = 2) => (v === null || v === undefined || !Number.isFinite(v) ? "–" : v.toFixed(d));
  function setText(id, text) { const el = $(id); if (el.textContent !== text) el.textContent = text; }

  function render(s) {
    lastState = s;
    const mode = $("mode");
    setText("mode", s.mode.toUpperCase());
    mode.className = `badge mode-${s.mode}`;
    setText("m-error", fmt(s.error_mm));
    setText("m-rate", fmt(s.loop.rate_hz, 1));
    setText("m-jitter", fmt(s.loop.jitter_p99_ms, 2));
    setText("m-overruns", String(s.loop.overruns));
    setText("m-latency", fmt(s.loop.latency_ms, 0));
    const m = s.measured_tip_mm;
    setText("p-meas-x", m ? fmt(m.x_mm) : "lost"); setText("p-meas-y", m ? fmt(m.y_mm) : "–");
    setText("p-est-x", fmt(s.estimated_tip_mm.x_mm)); setText("p-est-y", fmt(s.estimated_tip_mm.y_mm));
    setText("p-est-z", fmt(s.estimated_tip_mm.z_mm));
    setText("p-ref-x", fmt(s.reference_mm.x_mm)); setText("p-ref-y", fmt(s.reference_mm.y_mm));
    setText("p-des-x", fmt(s.desired_mm.x_mm)); setText("p-des-y", fmt(s.desired_mm.y_mm));
    if (!userEditingDesired && document.activeElement !== $("dx") && document.activeElement !== $("dy")) {
      $("dx").value = s.desired_mm.x_mm.toFixed(2);
      $("dy").value = s.desired_mm.y_mm.toFixed(2);
    }
    $("ahv").checked = s.valve_compensation;
    $("btn-estop").disabled = s.mode === "estop";
    setText("clock", `t = ${s.time_s.toFixed(2)} s · cycle ${s.cycle}`);
    setText("limits", `limits: |p| ≤ ${fmt(s.limits.position_max_mm, 1)} mm, speed ≤ ${fmt(s.limits.speed_max_mm_s, 1)} mm/s (hardware ${fmt(s.limits.hardware_position_max_mm, 1)} mm, ${fmt(s.limits.hardware_speed_max_mm_s, 1)} mm/s)`);
    renderList("regions", s.regions, (r) => {
      const li = document.createElement("li");
      li.innerHTML = `<span>${r.id} · ${r.vertices_mm.length} vertices</span>`;
      const b = document.createElement("button");
      b.textContent = "delete";
      b.addEventListener("click", () => send("DELETE", `/api/regions/${encodeURIComponent(r.id)}`));
      li.appendChild(b);
      return li;
    }, "no forbidden regions", s.regions.map((r) => r.id).join(","));
    renderList("faults", s.faults, (f) => { const li = document.createElement("li"); li.textContent = f; return li; },
      "no active faults", s.faults.join("|"));

    // samples for the plot and the mean error over the last beats
    const prev = samples.length ? samples[samples.length - 1] : null;
    if (!prev || s.time_s > prev.t) {
      let speed = null;
      if (prev && prev.est) {
        const dt = s.time_s - prev.t;
        const dx = s.estimated_tip_mm.x_mm - prev.est.x_mm, dy = s.estimated_tip_mm.y_mm - prev.est.y_mm;
        if (dt > 0) speed = Math.hypot(dx, dy) / dt;
      }
      samples.push({ t: s.time_s, err: s.error_mm, speed, est: s.estimated_tip_mm, tracking: s.mode === "tracking" });
    } else if (s.time_s < prev.t) {
      samples.length = 0; // clock restarted
    }
    while (samples.length && samples[0].t < s.time_s - HISTORY_S) samples.shift();
    const recent = samples.filter((h) => h.t >= s.time_s - MEAN_WINDOW_S && h.err !== null);
    setText("m-mean", recent.length ? fmt(recent.reduce((a, h) => a + h.err, 0) / recent.length) : "–");
    drawPlot();
  }

  const listKeys = {};
  function renderList(id, items, make, emptyText, key) {
    if (listKeys[id] === key) return;
    listKeys[id] = key;
    const ul = $(id);
    ul.textContent = "";
    if (!items.length) {
      const li = document.createElement("li"); li.className = "muted"; li.textContent = emptyText; ul.appendChild(li);
      return;
    }
    items.forEach((it) => ul.appendChild(make(it)));
  }

  function drawPlot() {
    const c = $("plot");
    const w = c.clientWidth, h = c.clientHeight;
    if (c.width !== w * devicePixelRatio) { c.width = w * devicePixelRatio; c.height = h * devicePixelRatio; }
    const g = c.getContext("2d");
    g.setTransform(devicePixelRatio, 0, 0, devicePixelRatio, 0, 0);
    g.clearRect(0, 0, w, h);
    if (samples.length < 2) return;
    const t1 = samples[samples.length - 1].t, t0 = t1 - HISTORY_S;
    const errMax = Math.max(1, ...samples.map((p) => p.err || 0)) * 1.1;
    const spdMax = Math.max(5, ...samples.map((p) => p.speed || 0)) * 1.1;
    const pad = 28;
    g.strokeStyle = "#2a3545"; g.lineWidth = 1; g.fillStyle = "#8595a8"; g.font = "11px sans-serif";
    for (let i = 0; i <= 4; i++) {
      const y = pad / 2 + (h - pad) * (i / 4);
      g.beginPath(); g.moveTo(pad, y); g.lineTo(w - 4, y); g.stroke();
      g.fillText((errMax * (1 - i / 4)).toFixed(1), 2, y + 4);
    }
    const X = (t) => pad + (w - pad - 4) * ((t - t0) / HISTORY_S);
    const line = (key, max, color) => {
      g.strokeStyle = color; g.lineWidth = 1.6; g.beginPath();
      let started = false;
      for (const p of samples) {
        const v = p[key];
        if (v === null || v === undefined) { started = false; continue; }
        const y = pad / 2 + (h - pad) * (1 - Math.min(v, max) / max);
        if (!started) { g.moveTo(X(p.t), y); started = true; } else g.lineTo(X(p.t), y);
      }
      g.stroke();
    };
    line("speed", spdMax, "rgba(245,197,66,0.75)");
    line("err", errMax, "#3fb8d6");
    g.fillStyle = "#8595a8";
    g.fillText(`speed max ${spdMax.toFixed(0)} mm/s`, w - 130, 12);
  }

  // ------------------------------------------------------------------ stream + frame
  let ws = null;
  function connect() {
    const proto = window.location.protocol === "https:" ? "wss" : "ws";
    const q = token ? `&token=${encodeURIComponent(token)}` : "";
    ws = new WebSocket(`${proto}://${window.location.host}/api/stream?rate_hz=10${q}`);
    ws.onopen = () => { $("conn").textContent = "stream: live"; $("conn").className = "conn conn-on"; };
    ws.onmessage = (ev) => { try { render(JSON.parse(ev.data)); } catch (err) { console.error(err); } };
    ws.onclose = () => {
      $("conn").textContent = "stream: reconnecting"; $("conn").className = "conn conn-off";
      setTimeout(connect, 1000);
    };
  }

  const img = $("frame");
  function nextFrame() { setTimeout(() => { img.src = `/api/frame.jpg?t=${Date.now()}`; }, FRAME_INTERVAL_MS); }
  img.addEventListener("load", nextFrame);
  img.addEventListener("error", () => setTimeout(nextFrame, 1000));

  async function loadInfo() {
    try {
      const res = await fetch("/api/info");
      if (!res.ok) return;
      const info = await res.json();
      const a = $("console-link");
      if (info.console_url) { a.href = info.console_url; } else { a.style.display = "none"; }
    } catch (_) { /* ignore */ }
  }

  loadToken();
  loadInfo();
  connect();
})();
