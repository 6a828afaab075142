// stereo-rcnn web page: posts the form to /detect and draws the JSON answer (no framework, no build step).
// The boxes come from each object's `corners_left` (the 8 corners projected by the server), so the page
// needs no camera model; the bird's-eye view uses `corners` (rect frame, metres). URLs are relative, so the
// page also works behind a reverse proxy that serves the app under a path prefix.
"use strict";

(function () {
  const PALETTE = ["#58a6ff", "#3fb950", "#f0883e", "#bc8cff", "#ff7b72", "#39c5cf", "#e3b341", "#f778ba",
                   "#a5d6ff", "#7ee787"];
  // box edges as corner index pairs (bottom ring 0-3, top ring 4-7, verticals), as service/visualize.py
  const EDGES = [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]];
  const FRONT = [0, 1, 5, 4]; // the heading (+x of the object) face
  const STAGE_COLOURS = {decode: "#8b949e", preprocess: "#39c5cf", network: "#2f81f7", estimate: "#bc8cff",
                         align: "#3fb950", render: "#e3b341"};

  const $ = (id) => document.getElementById(id);
  const form = $("detect-form");
  const els = {
    submit: $("submit"), demo: $("demo"), status: $("form-status"), error: $("error"), empty: $("empty"),
    figure: $("camera-figure"), camera: $("camera"), bev: $("bev"), lower: $("lower"), rows: $("object-rows"),
    summary: $("summary"), timing: $("timing"), badge: $("model-badge"), pill: $("ready-pill"),
    results: $("results"),
  };

  const state = {result: null, image: null, active: -1};

  const colour = (i) => PALETTE[i % PALETTE.length];
  const UNCERTAIN = "#8b949e"; // boxes below the thresholds, drawn dashed when shown
  const fmt = (v, digits) => (typeof v === "number" && isFinite(v) ? v.toFixed(digits) : "–");

  // ---- server status ------------------------------------------------------------------------------
  async function refreshStatus() {
    let ready = false;
    try {
      const r = await fetch("readyz", {cache: "no-store"});
      const body = await r.json();
      ready = r.ok;
      setPill(ready ? "ok" : (body.error && body.error.code === "model_load_failed" ? "bad" : "wait"),
              ready ? "ready" : (body.error ? body.error.message : "not ready"));
    } catch (e) {
      setPill("bad", "server unreachable");
    }
    if (ready) {
      try {
        const m = await (await fetch("v1/model")).json();
        const backend = m.backend && m.backend.name ? ` · ${m.backend.name}` : "";
        els.badge.textContent = `${m.name} ${m.version} · ${m.preset}${backend}`;
        els.badge.title = `model file sha256 ${String(m.sha256).slice(0, 12)}…, classes ${m.classes.join(", ")}`;
      } catch (e) { /* the badge is a nicety; the pill already says ready */ }
    } else {
      setTimeout(refreshStatus, 2000);
    }
  }

  function setPill(kind, text) {
    els.pill.className = `pill pill-${kind}`;
    els.pill.textContent = text;
  }

  // ---- request ------------------------------------------------------------------------------------
  function queryString() {
    const q = new URLSearchParams({format: "json", align: $("align").checked ? "true" : "false"});
    const threshold = $("score-threshold").value.trim();
    if (threshold !== "") q.set("score_threshold", threshold);
    const min3d = $("min-score-3d").value.trim();
    if (min3d !== "") q.set("min_score_3d", min3d);
    return q.toString();
  }

  function missingInputs() {
    return ["left", "right", "calib"].filter((name) => !$(name).files || $(name).files.length === 0);
  }

  async function detect() {
    const missing = missingInputs();
    if (missing.length) {
      showError({code: "missing_field", message: `choose a file for: ${missing.join(", ")}`});
      $(missing[0]).focus();
      return;
    }
    const threshold = $("score-threshold");
    if (!threshold.checkValidity()) {
      showError({code: "invalid_field", message: "score threshold: a number from 0 to 1"});
      threshold.focus();
      return;
    }
    setBusy(true, "Detecting…");
    hideError();
    const leftFile = $("left").files[0];
    let response, body;
    try {
      response = await fetch(`detect?${queryString()}`, {method: "POST", body: new FormData(form)});
      body = await response.json().catch(() => null);
    } catch (e) {
      setBusy(false, "");
      showError({code: "network_error", message: "the server did not answer; is it still running?"});
      return;
    }
    if (!response.ok) {
      setBusy(false, "");
      const err = body && body.error ? body.error : {code: `http_${response.status}`, message: response.statusText};
      showError(err, response.status);
      return;
    }
    try {
      state.image = await loadImage(leftFile);
    } catch (e) {
      state.image = null; // the browser cannot show this file (a 16-bit gray PNG, say): draw on black
    }
    state.result = body;
    state.active = -1;
    setBusy(false, `${body.objects.length} object${body.objects.length === 1 ? "" : "s"} in ` +
                   `${fmt(body.timing_ms && body.timing_ms.total, 0)} ms`);
    render();
    els.results.focus({preventScroll: true});
  }

  function loadImage(file) {
    return new Promise((resolve, reject) => {
      const url = URL.createObjectURL(file);
      const img = new Image();
      img.onload = () => resolve(img);
      img.onerror = () => reject(new Error("cannot display the image"));
      img.src = url;
    });
  }

  async function useDemoPair() {
    setBusy(true, "Loading the demo pair…");
    hideError();
    try {
      for (const [field, name, type] of [["left", "left.png", "image/png"], ["right", "right.png", "image/png"],
                                         ["calib", "calib.txt", "text/plain"]]) {
        const r = await fetch(`demo/${name}`);
        if (!r.ok) throw new Error(`demo/${name} answered ${r.status}`);
        const transfer = new DataTransfer();
        transfer.items.add(new File([await r.blob()], name, {type}));
        $(field).files = transfer.files;
      }
    } catch (e) {
      setBusy(false, "");
      showError({code: "demo_unavailable", message: String(e.message || e)});
      return;
    }
    await detect();
  }

  function setBusy(busy, text) {
    els.submit.disabled = busy;
    els.demo.disabled = busy;
    els.results.setAttribute("aria-busy", busy ? "true" : "false");
    els.status.textContent = text;
    els.status.classList.toggle("busy", busy);
  }

  function showError(err, status) {
    els.error.replaceChildren();
    const title = document.createElement("strong");
    title.textContent = status ? `Error ${status}` : "Error";
    const code = document.createElement("code");
    code.textContent = err.code || "error";
    const msg = document.createElement("span");
    msg.textContent = err.message || "";
    els.error.append(title, " ", code, " · ", msg);
    if (err.field) {
      const field = document.createElement("span");
      field.className = "muted";
      field.textContent = ` (field: ${err.field})`;
      els.error.append(field);
    }
    els.error.hidden = false;
  }

  function hideError() {
    els.error.hidden = true;
    els.error.replaceChildren();
  }

  // ---- drawing ------------------------------------------------------------------------------------
  function render() {
    const res = state.result;
    if (!res) return;
    els.empty.hidden = true;
    els.figure.hidden = false;
    els.lower.hidden = false;
    const dropped = Array.isArray(res.dropped) && res.dropped.length
      ? ` · ${res.dropped.length} dropped (no plausible 3D box)` : "";
    const uncertain = (res.uncertain || []).length ? ` · ${res.uncertain.length} uncertain` : "";
    els.summary.textContent = `${res.objects.length} object${res.objects.length === 1 ? "" : "s"}${uncertain}` +
      `${dropped} · ` +
      `${res.image.width}×${res.image.height} px · ${res.model.name} ${res.model.version}`;
    drawCamera();
    drawBirdsEye();
    fillTable();
    fillTiming(res.timing_ms || {});
  }

  function drawCamera() {
    const res = state.result;
    const canvas = els.camera;
    const w = res.image.width, h = res.image.height;
    canvas.width = w;
    canvas.height = h;
    const ctx = canvas.getContext("2d");
    ctx.fillStyle = "#000";
    ctx.fillRect(0, 0, w, h);
    if (state.image) ctx.drawImage(state.image, 0, 0, w, h);
    const lw = Math.max(1.5, w / 600);
    const font = Math.max(11, Math.round(w / 95));
    shownUncertain().forEach((obj) => {
      const uv = obj.corners_left;
      if (!uv) return;
      ctx.save();
      ctx.setLineDash([6, 5]);
      ctx.strokeStyle = UNCERTAIN;
      ctx.globalAlpha = 0.8;
      ctx.lineWidth = lw;
      ctx.beginPath();
      for (const [a, b] of EDGES) {
        ctx.moveTo(uv[a][0], uv[a][1]);
        ctx.lineTo(uv[b][0], uv[b][1]);
      }
      ctx.stroke();
      ctx.restore();
    });
    res.objects.forEach((obj, i) => {
      const uv = obj.corners_left;
      if (!uv) return; // a corner at or behind the camera plane: nothing sensible to draw
      const active = state.active === i;
      const dim = state.active >= 0 && !active;
      ctx.globalAlpha = dim ? 0.3 : 1;
      ctx.strokeStyle = colour(i);
      ctx.fillStyle = colour(i);
      ctx.lineJoin = "round";
      // front face: translucent fill and a cross, as the --visualize picture
      ctx.globalAlpha = dim ? 0.08 : (active ? 0.35 : 0.2);
      polygon(ctx, FRONT.map((k) => uv[k]));
      ctx.fill();
      ctx.globalAlpha = dim ? 0.3 : 1;
      ctx.lineWidth = active ? lw * 2.2 : lw;
      ctx.beginPath();
      for (const [a, b] of EDGES) {
        ctx.moveTo(uv[a][0], uv[a][1]);
        ctx.lineTo(uv[b][0], uv[b][1]);
      }
      ctx.moveTo(uv[0][0], uv[0][1]); ctx.lineTo(uv[5][0], uv[5][1]);
      ctx.moveTo(uv[1][0], uv[1][1]); ctx.lineTo(uv[4][0], uv[4][1]);
      ctx.stroke();
      if (dim) return; // one highlighted box: the other tags would only clutter it
      // tag above the box
      const xs = uv.map((p) => p[0]), ys = uv.map((p) => p[1]);
      const x0 = Math.max(0, Math.min(...xs)), y0 = Math.max(font + 6, Math.min(...ys));
      const text = `${i + 1} · ${fmt(obj.score, 2)} · ${fmt(obj.location[2], 1)} m`;
      ctx.font = `600 ${font}px system-ui, sans-serif`;
      const tw = ctx.measureText(text).width;
      ctx.globalAlpha = dim ? 0.3 : 0.85;
      ctx.fillRect(x0, y0 - font - 6, tw + 10, font + 6);
      ctx.globalAlpha = dim ? 0.4 : 1;
      ctx.fillStyle = "#0d1117";
      ctx.fillText(text, x0 + 5, y0 - 5);
    });
    ctx.globalAlpha = 1;
    canvas.setAttribute("aria-label", `left image with ${res.objects.length} detected 3D boxes`);
  }

  function polygon(ctx, points) {
    ctx.beginPath();
    points.forEach((p, k) => (k ? ctx.lineTo(p[0], p[1]) : ctx.moveTo(p[0], p[1])));
    ctx.closePath();
  }

  function drawBirdsEye() {
    const res = state.result;
    const canvas = els.bev;
    const size = canvas.width;
    const ctx = canvas.getContext("2d");
    const zs = res.objects.concat(shownUncertain()).map((o) => o.location[2]).filter((z) => isFinite(z));
    const range = Math.max(40, 1.1 * Math.max(0, ...zs));
    const scale = (size - 24) / range;
    const cx = size / 2, cy = size - 12;
    const toPx = (x, z) => [cx + x * scale, cy - z * scale];
    const k = size / 320; // the canvas is drawn at twice its displayed size: scale text and lines
    ctx.fillStyle = "#0b0f14";
    ctx.fillRect(0, 0, size, size);
    // range rings every 10 m, labelled
    ctx.font = `${Math.round(11 * k)}px system-ui, sans-serif`;
    ctx.textAlign = "left";
    const step = range > 80 ? 20 : 10;
    for (let z = step; z <= range; z += step) {
      ctx.strokeStyle = "#30363d";
      ctx.lineWidth = k;
      ctx.beginPath();
      ctx.arc(cx, cy, z * scale, Math.PI, 2 * Math.PI);
      ctx.stroke();
      ctx.fillStyle = "#8b949e";
      ctx.fillText(`${z} m`, cx + 4 * k, cy - z * scale + 13 * k);
    }
    ctx.strokeStyle = "#21262d";
    ctx.beginPath();
    ctx.moveTo(cx, cy); ctx.lineTo(cx, 0);
    ctx.stroke();
    // the camera
    ctx.fillStyle = "#e6edf3";
    ctx.beginPath();
    ctx.moveTo(cx, cy - 9 * k); ctx.lineTo(cx - 6 * k, cy + 3 * k); ctx.lineTo(cx + 6 * k, cy + 3 * k);
    ctx.closePath();
    ctx.fill();
    shownUncertain().forEach((obj) => {
      const c = obj.corners;
      if (!c || c.some((p) => p.some((v) => v === null || !isFinite(v)))) return;
      ctx.save();
      ctx.setLineDash([4 * k, 4 * k]);
      ctx.strokeStyle = UNCERTAIN;
      ctx.lineWidth = 1.2 * k;
      polygon(ctx, [0, 1, 2, 3].map((j) => toPx(c[j][0], c[j][2])));
      ctx.stroke();
      ctx.restore();
    });
    res.objects.forEach((obj, i) => {
      const c = obj.corners;
      if (!c || c.some((p) => p.some((v) => v === null || !isFinite(v)))) return;
      const foot = [0, 1, 2, 3].map((k) => toPx(c[k][0], c[k][2]));
      const active = state.active === i;
      const dim = state.active >= 0 && !active;
      ctx.globalAlpha = dim ? 0.3 : 1;
      ctx.fillStyle = colour(i);
      ctx.strokeStyle = colour(i);
      ctx.globalAlpha = dim ? 0.1 : (active ? 0.45 : 0.25);
      polygon(ctx, foot);
      ctx.fill();
      ctx.globalAlpha = dim ? 0.3 : 1;
      ctx.lineWidth = (active ? 2.2 : 1.3) * k;
      polygon(ctx, foot);
      ctx.stroke();
      ctx.strokeStyle = "#ffffff"; // the front edge
      ctx.lineWidth = (active ? 2.6 : 1.8) * k;
      ctx.beginPath();
      ctx.moveTo(foot[0][0], foot[0][1]); ctx.lineTo(foot[1][0], foot[1][1]);
      ctx.stroke();
      const mid = foot.reduce((a, p) => [a[0] + p[0] / 4, a[1] + p[1] / 4], [0, 0]);
      ctx.fillStyle = colour(i);
      ctx.font = `600 ${Math.round(12 * k)}px system-ui, sans-serif`;
      ctx.fillText(String(i + 1), mid[0] + 9 * k, mid[1] + 4 * k);
    });
    ctx.globalAlpha = 1;
  }

  function cell(text, className) {
    const td = document.createElement("td");
    if (className) td.className = className;
    td.textContent = text;
    return td;
  }

  function fillTable() {
    const objects = state.result.objects;
    els.rows.replaceChildren();
    if (!objects.length) {
      const tr = document.createElement("tr");
      tr.className = "empty-row";
      const td = cell("No object found (try a lower score threshold).");
      td.colSpan = 8;
      tr.append(td);
      els.rows.append(tr);
      return;
    }
    objects.forEach((obj, i) => {
      const tr = document.createElement("tr");
      tr.dataset.objectIndex = String(i);
      tr.tabIndex = 0;
      const d = obj.dimensions;
      const yawDeg = obj.rotation_y * 180 / Math.PI;
      tr.setAttribute("aria-label", `object ${i + 1}: ${obj.class}, score ${fmt(obj.score, 2)}, ` +
        `depth ${fmt(obj.location[2], 1)} metres`);
      const idx = document.createElement("td");
      const sw = document.createElement("span");
      sw.className = "swatch";
      sw.style.background = colour(i);
      idx.append(sw, String(i + 1));
      const score = document.createElement("td");
      const wrap = document.createElement("span");
      wrap.className = "score";
      const bar = document.createElement("span");
      bar.className = "score-bar";
      const fill = document.createElement("i");
      fill.style.width = `${Math.round(100 * Math.min(1, Math.max(0, obj.score)))}%`;
      bar.append(fill);
      wrap.append(bar, fmt(obj.score, 3));
      score.append(wrap);
      const aligned = cell(obj.aligned ? "✓ yes" : "no", obj.aligned ? "yes" : "no");
      // the 3D confidence of a model fitted with `stereo-rcnn fit-confidence` (null otherwise)
      const score3d = cell(obj.score_3d == null ? "–" : fmt(obj.score_3d, 2), "num score3d");
      tr.append(idx, cell(obj.class), score, score3d, cell(fmt(obj.location[2], 2), "num"),
                cell(`${fmt(d.height, 2)} × ${fmt(d.width, 2)} × ${fmt(d.length, 2)}`, "num"),
                cell(fmt(yawDeg, 1), "num"), aligned);
      tr.addEventListener("mouseenter", () => setActive(i));
      tr.addEventListener("mouseleave", () => setActive(-1));
      tr.addEventListener("focus", () => setActive(i));
      tr.addEventListener("blur", () => setActive(-1));
      els.rows.append(tr);
    });
    // uncertain boxes: listed apart, below the objects, never highlighted as one of them
    shownUncertain().forEach((obj, i) => {
      const tr = document.createElement("tr");
      tr.className = "uncertain";
      tr.dataset.uncertainIndex = String(i);
      const d = obj.dimensions;
      tr.append(cell(`u${i + 1}`), cell(obj.class), cell(fmt(obj.score, 3), "num"),
                cell(obj.score_3d == null ? "–" : fmt(obj.score_3d, 2), "num score3d"),
                cell(fmt(obj.location[2], 2), "num"),
                cell(`${fmt(d.height, 2)} × ${fmt(d.width, 2)} × ${fmt(d.length, 2)}`, "num"),
                cell(fmt(obj.rotation_y * 180 / Math.PI, 1), "num"), cell("uncertain", "no"));
      els.rows.append(tr);
    });
  }

  function shownUncertain() {
    const res = state.result;
    return res && $("show-uncertain").checked ? (res.uncertain || []) : [];
  }

  function setActive(i) {
    if (state.active === i) return;
    state.active = i;
    for (const tr of els.rows.querySelectorAll("tr[data-object-index]")) {
      tr.classList.toggle("active", Number(tr.dataset.objectIndex) === i);
    }
    drawCamera();
    drawBirdsEye();
  }

  // hovering a box on the picture highlights its row: the smallest projected box under the pointer wins
  function onCameraMove(ev) {
    const res = state.result;
    if (!res) return;
    const rect = els.camera.getBoundingClientRect();
    const u = (ev.clientX - rect.left) * (els.camera.width / rect.width);
    const v = (ev.clientY - rect.top) * (els.camera.height / rect.height);
    let best = -1, bestArea = Infinity;
    res.objects.forEach((obj, i) => {
      if (!obj.corners_left) return;
      const xs = obj.corners_left.map((p) => p[0]), ys = obj.corners_left.map((p) => p[1]);
      const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
      const area = (x1 - x0) * (y1 - y0);
      if (u >= x0 && u <= x1 && v >= y0 && v <= y1 && area < bestArea) { best = i; bestArea = area; }
    });
    setActive(best);
  }

  function fillTiming(timing) {
    const stages = Object.keys(timing).filter((k) => k !== "total");
    const sum = stages.reduce((a, k) => a + (timing[k] || 0), 0) || 1;
    const bar = document.createElement("div");
    bar.className = "timing-bar";
    bar.setAttribute("aria-hidden", "true");
    const list = document.createElement("dl");
    for (const k of stages) {
      const seg = document.createElement("i");
      seg.style.width = `${(100 * (timing[k] || 0)) / sum}%`;
      seg.style.background = STAGE_COLOURS[k] || "#6e7681";
      seg.title = `${k} ${fmt(timing[k], 1)} ms`;
      bar.append(seg);
      const dt = document.createElement("dt");
      const sw = document.createElement("span");
      sw.className = "swatch";
      sw.style.background = STAGE_COLOURS[k] || "#6e7681";
      dt.append(sw, k);
      const dd = document.createElement("dd");
      dd.textContent = `${fmt(timing[k], 1)} ms`;
      list.append(dt, dd);
    }
    if ("total" in timing) {
      const dt = document.createElement("dt");
      dt.className = "total";
      dt.textContent = "total (server)";
      const dd = document.createElement("dd");
      dd.className = "total";
      dd.textContent = `${fmt(timing.total, 1)} ms`;
      list.append(dt, dd);
    }
    els.timing.replaceChildren(bar, list);
  }

  // ---- wiring -------------------------------------------------------------------------------------
  form.addEventListener("submit", (ev) => {
    ev.preventDefault();
    detect();
  });
  els.demo.addEventListener("click", useDemoPair);
  $("show-uncertain").addEventListener("change", render); // redraws the answer at hand, no new request
  els.camera.addEventListener("mousemove", onCameraMove);
  els.camera.addEventListener("mouseleave", () => setActive(-1));
  refreshStatus();
})();
