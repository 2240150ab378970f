// The sparsebtf console: the same /v1 API as curl, from the browser. No build step, no CDN.
"use strict";
const $ = (id) => document.getElementById(id);
const CHUNK = 4 << 20;
const state = { uploads: JSON.parse(localStorage.getItem("sbtf-uploads") || "[]"), jobs: {}, watching: new Set(),
  job: null, report: null, light: { theta: 0, phi: 0 }, view: { theta: 0, phi: 0 }, images: {}, seq: 0 };

// -- the API -------------------------------------------------------------------------------
function headers(extra = {}) {
  const t = $("token").value.trim();
  return t ? { ...extra, Authorization: `Bearer ${t}` } : extra;
}
async function api(path, opts = {}) {
  const r = await fetch(path, { ...opts, headers: headers(opts.headers || {}) });
  if (!r.ok) {
    let msg = `${r.status} ${r.statusText}`;
    try { const p = await r.json(); msg = `${p.title}: ${p.detail}`; } catch (e) { /* not problem+json */ }
    throw new Error(msg);
  }
  return r;
}
const json = async (path, opts) => (await api(path, opts)).json();
function showError(err) {
  const box = $("error");
  box.textContent = String(err.message || err);
  box.hidden = false;
  setTimeout(() => { box.hidden = true; }, 8000);
}
const guard = (fn) => async (...args) => { try { return await fn(...args); } catch (e) { showError(e); } };

// -- uploads: chunked, resumable from HEAD's offset, checksummed in the browser ------------------
async function checksum(file, report) {
  const h = new Sha256();
  for (let at = 0; at < file.size; at += CHUNK) {
    h.update(new Uint8Array(await file.slice(at, at + CHUNK).arrayBuffer()));
    report(Math.min(file.size, at + CHUNK) / file.size);
  }
  return h.hex();
}
function remember(u) {
  state.uploads = [u.id, ...state.uploads.filter((x) => x !== u.id)].slice(0, 50);
  localStorage.setItem("sbtf-uploads", JSON.stringify(state.uploads));
}
const upload = guard(async (file) => {
  const bar = $("upload-progress"), status = $("upload-status");
  bar.hidden = false;
  const key = `sbtf-file:${file.name}:${file.size}:${file.lastModified}`;
  let id = localStorage.getItem(key), offset = 0;
  if (id) {  // resume: the server says how much it has
    const r = await fetch(`/v1/uploads/${id}`, { method: "HEAD", headers: headers() });
    if (r.ok) offset = Number(r.headers.get("Upload-Offset") || 0); else id = null;
  }
  if (!id) {
    status.textContent = `checksumming ${file.name}...`;
    const sha256 = await checksum(file, (f) => { bar.value = f; });
    const u = await json("/v1/uploads", { method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ size: file.size, filename: file.name, sha256 }) });
    id = u.id;
    localStorage.setItem(key, id);
  }
  remember({ id });
  let u = await json(`/v1/uploads/${id}`), drops = 0;
  while (offset < file.size && u.state === "receiving") {
    const end = Math.min(file.size, offset + CHUNK);
    status.textContent = `uploading ${file.name}: ${(offset / 2 ** 20).toFixed(1)} of ${(file.size / 2 ** 20).toFixed(1)} MiB`;
    try {
      u = await json(`/v1/uploads/${id}`, { method: "PATCH", body: file.slice(offset, end),
        headers: { "Content-Range": `bytes ${offset}-${end - 1}/${file.size}` } });
      offset = u.offset;
    } catch (e) {  // a dropped connection: ask the server where it stands and go on from there
      if (!(e instanceof TypeError) || ++drops > 5) throw e;
      await new Promise((ok) => setTimeout(ok, 1000 * drops));
      const r = await fetch(`/v1/uploads/${id}`, { method: "HEAD", headers: headers() });
      if (r.ok) offset = Number(r.headers.get("Upload-Offset") || offset);
    }
    bar.value = offset / file.size;
  }
  localStorage.removeItem(key);
  status.textContent = `${file.name}: ${u.state}${u.error ? ` (${u.error})` : ""}`;
  bar.hidden = true;
  await refreshUploads();
});
async function refreshUploads() {
  if (!ready()) return;
  const rows = [];
  for (const id of state.uploads) {
    try { rows.push(await json(`/v1/uploads/${id}`)); } catch (e) { /* expired or deleted */ }
  }
  state.uploads = rows.map((u) => u.id);
  localStorage.setItem("sbtf-uploads", JSON.stringify(state.uploads));
  $("upload-list").tBodies[0].replaceChildren(...rows.map((u) => {
    const tr = document.createElement("tr");
    const m = u.meta || {};
    tr.innerHTML = `<td>${u.id}</td><td>${u.filename || ""}</td><td>${u.state}</td>` +
      `<td>${m.width ? `${m.width} x ${m.height}` : ""}</td><td>${m.lights ? `${m.lights} x ${m.views}` : ""}</td><td></td>`;
    tr.lastChild.append(button("delete", guard(async () => { await api(`/v1/uploads/${u.id}`, { method: "DELETE" }); await refreshUploads(); })));
    return tr;
  }));
  const sel = document.querySelector("#job-form [name=upload_id]");
  sel.replaceChildren(...rows.filter((u) => u.state === "ready" && u.format !== "ensemble").map((u) => new Option(`${u.filename || u.id}`, u.id)));
}

// -- jobs: submit, a live list (server-sent events), cancel and delete ---------------------------
function button(text, fn) { const b = document.createElement("button"); b.textContent = text; b.onclick = fn; return b; }
const submit = guard(async (ev) => {
  ev.preventDefault();
  const f = new FormData($("job-form")), body = {};
  for (const [k, v] of f.entries()) if (v !== "") body[k] = v;
  for (const k of ["preset", "dictionaries", "samples", "max_outer", "patch", "screen"]) if (k in body) body[k] = Number(body[k]);
  if ("eps" in body) body.eps = Number(body.eps);
  if ("tau" in body) { body.tau = body.tau.split(",").map(Number); delete body.preset; }
  const j = await json("/v1/jobs", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
  $("job-status").textContent = `job ${j.id} queued`;
  state.jobs[j.id] = j;
  drawJobs();
  watch(j.id);
});
async function watch(jid) {  // EventSource cannot send a token: read the event stream with fetch
  if (state.watching.has(jid)) return;
  state.watching.add(jid);
  try {
    const r = await api(`/v1/jobs/${jid}/events`);
    const reader = r.body.getReader(), dec = new TextDecoder();
    let buf = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buf += dec.decode(value, { stream: true });
      let cut;
      while ((cut = buf.indexOf("\n\n")) >= 0) {
        const line = buf.slice(0, cut).split("\n").find((l) => l.startsWith("data: "));
        buf = buf.slice(cut + 2);
        if (line) { const j = JSON.parse(line.slice(6)); state.jobs[j.id] = j; drawJobs(); }
      }
    }
  } catch (e) { /* the job was deleted, or the connection dropped: the next refresh shows it */ }
  state.watching.delete(jid);
}
async function refreshJobs() {
  if (!ready()) return;
  try {
    for (const j of await json("/v1/jobs")) {
      state.jobs[j.id] = j;
      if (j.state === "queued" || j.state === "running") watch(j.id);
    }
    for (const id of Object.keys(state.jobs)) if (!state.jobs[id].seen) state.jobs[id].seen = true;
    drawJobs();
  } catch (e) { showError(e); }
}
function drawJobs() {
  const rows = Object.values(state.jobs).sort((a, b) => b.created - a.created).map((j) => {
    const tr = document.createElement("tr");
    tr.dataset.job = j.id;
    tr.dataset.state = j.state;
    const t = Object.entries(j.timings || {}).map(([k, v]) => `${k} ${v.toFixed(1)} s`).join(", ");
    const eta = j.eta_seconds != null ? `${j.eta_seconds.toFixed(0)} s` : "";
    tr.innerHTML = `<td>${j.id}</td><td>${j.upload_id}</td><td class="state">${j.state}</td><td>${j.stage}</td>` +
      `<td><progress max="1" value="${j.progress}"></progress></td><td>${eta}</td><td class="timings">${t}</td><td></td>`;
    const act = tr.lastChild;
    if (j.state === "succeeded") act.append(button("open", () => openJob(j.id)));
    if (j.state === "failed") act.append(Object.assign(document.createElement("span"), { className: "err", textContent: j.error || "" }));
    act.append(button(j.state === "queued" || j.state === "running" ? "cancel" : "delete", guard(async () => {
      await api(`/v1/jobs/${j.id}`, { method: "DELETE" });
      if (j.state !== "queued" && j.state !== "running") delete state.jobs[j.id];
      await refreshJobs();
    })));
    return tr;
  });
  $("job-list").tBodies[0].replaceChildren(...rows);
}

// -- a job's report ------------------------------------------------------------------------
const openJob = guard(async (jid) => {
  state.job = state.jobs[jid];
  state.report = await json(`/v1/jobs/${jid}/report`);
  const r = state.report, s = r.storage || {};
  $("report").hidden = false;
  $("report-job").textContent = jid;
  const rows = [["MSE", r.mse?.toExponential(3)], ["PSNR", `${r.psnr?.toFixed(2)} dB`], ["PU2-PSNR", `${r.pu2_psnr?.toFixed(2)} dB`],
    ["sigma against PCA", r.sigma_pca?.toFixed(3)], ["sigma, dictionaries shared", r.sigma_pca_shared_dictionaries?.toFixed(3)],
    ...Object.entries(s).filter(([, v]) => typeof v === "number").map(([k, v]) => [k.replace(/_/g, " "), v]),
    ...Object.entries(s.sections || {}).map(([k, v]) => [`  section ${k}`, `${v} bytes`]), ["backend", r.backend?.name]];
  $("metrics").innerHTML = `<table>${rows.filter((x) => x[1] !== undefined).map(([k, v]) => `<tr><th>${k}</th><td>${v}</td></tr>`).join("")}</table>`;
  const png = await api(`/v1/jobs/${jid}/report.png`);
  $("report-png").src = URL.createObjectURL(await png.blob());
  drawHeatmap();
  const d = r.directions;
  state.light = { theta: d.light.theta_deg[0], phi: d.light.phi_deg[0] };
  state.view = { theta: d.view.theta_deg[0], phi: d.view.phi_deg[0] };
  $("viewer").hidden = false;
  drawPickers();
  await render();
});
function colormap(t) {  // 0..1 -> black, red, yellow, white
  t = Math.max(0, Math.min(1, t));
  const k = (x) => Math.round(255 * Math.max(0, Math.min(1, x)));
  return [k(3 * t), k(3 * t - 1), k(3 * t - 2)];
}
function drawHeatmap() {
  const map = state.report.per_image.mse_map, L = map.length, V = map[0].length, cv = $("heatmap");
  cv.width = V; cv.height = L;
  const logs = map.flat().map((v) => Math.log10(Math.max(v, 1e-30)));
  const lo = Math.min(...logs), hi = Math.max(...logs);
  const img = cv.getContext("2d").createImageData(V, L);
  logs.forEach((v, i) => { const c = colormap(hi > lo ? (v - lo) / (hi - lo) : 0); img.data.set([...c, 255], 4 * i); });
  cv.getContext("2d").putImageData(img, 0, 0);
  cv.title = `log10 MSE ${lo.toFixed(1)} .. ${hi.toFixed(1)}`;
}

// -- the viewer ------------------------------------------------------------------------------
function pickerGeometry(cv) { return { c: cv.width / 2, R: cv.width / 2 - 6 }; }
function drawPicker(cv, dirs, at) {
  const g = cv.getContext("2d"), { c, R } = pickerGeometry(cv);
  g.clearRect(0, 0, cv.width, cv.height);
  g.strokeStyle = "#888"; g.beginPath(); g.arc(c, c, R, 0, 2 * Math.PI); g.stroke();
  g.fillStyle = "#6af";
  dirs.theta_deg.forEach((t, i) => {
    const r = (t / 90) * R, p = (dirs.phi_deg[i] * Math.PI) / 180;
    g.fillRect(c + r * Math.cos(p) - 1, c - r * Math.sin(p) - 1, 2, 2);
  });
  const r = (at.theta / 90) * R, p = (at.phi * Math.PI) / 180;
  g.strokeStyle = "#f40"; g.lineWidth = 2; g.beginPath(); g.arc(c + r * Math.cos(p), c - r * Math.sin(p), 5, 0, 2 * Math.PI); g.stroke();
  g.lineWidth = 1;
}
function drawPickers() {
  const d = state.report.directions;
  drawPicker($("pick-light"), d.light, state.light);
  drawPicker($("pick-view"), d.view, state.view);
  $("light-label").textContent = `theta ${state.light.theta.toFixed(1)}, phi ${state.light.phi.toFixed(1)}`;
  $("view-label").textContent = `theta ${state.view.theta.toFixed(1)}, phi ${state.view.phi.toFixed(1)}`;
}
function nearest(dirs, at) {  // the sampled direction closest on the sphere
  const v = (t, p) => { t *= Math.PI / 180; p *= Math.PI / 180; return [Math.sin(t) * Math.cos(p), Math.sin(t) * Math.sin(p), Math.cos(t)]; };
  const a = v(at.theta, at.phi);
  let best = 0, bd = -2;
  dirs.theta_deg.forEach((t, i) => { const b = v(t, dirs.phi_deg[i]); const d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; if (d > bd) { bd = d; best = i; } });
  return best;
}
function pick(cv, which) {
  const set = (ev) => {
    const rect = cv.getBoundingClientRect(), { c, R } = pickerGeometry(cv);
    const x = ((ev.clientX - rect.left) * cv.width) / rect.width - c, y = c - ((ev.clientY - rect.top) * cv.height) / rect.height;
    const theta = Math.min(90, (Math.hypot(x, y) / R) * 90), phi = ((Math.atan2(y, x) * 180) / Math.PI + 360) % 360;
    state[which] = { theta, phi };
    drawPickers();
  };
  let down = false;
  cv.addEventListener("pointerdown", (ev) => { down = true; set(ev); });
  cv.addEventListener("pointermove", (ev) => { if (down) set(ev); });
  cv.addEventListener("pointerup", (ev) => { down = false; set(ev); render(); });
}
async function floats(path) {
  const r = await api(path);
  const [h, w] = r.headers.get("X-Image-Shape").split(",").map(Number);
  return { w, h, data: new Float32Array(await r.arrayBuffer()) };
}
const render = guard(async () => {
  if (!state.report) return;
  const seq = ++state.seq, d = state.report.directions, j = state.job, interp = $("interp").value;
  const li = nearest(d.light, state.light), vi = nearest(d.view, state.view);
  // The difference is the codec's error: decoded and original at the same sampled direction.
  const decodedPath = interp === "nearest" || $("mode").value === "difference"
    ? `/v1/jobs/${j.id}/images?light=${li}&view=${vi}&format=f32`
    : `/v1/jobs/${j.id}/images?theta_l=${state.light.theta}&phi_l=${state.light.phi}&theta_v=${state.view.theta}&phi_v=${state.view.phi}&interp=${interp}&format=f32`;
  const [dec, orig] = await Promise.all([floats(decodedPath), floats(`/v1/uploads/${j.upload_id}/images?light=${li}&view=${vi}&format=f32`)]);
  if (seq !== state.seq) return;  // a newer direction was asked for meanwhile
  state.images = { dec, orig, li, vi, decodedPath };
  paint();
});
function tone(v) {
  const t = $("tone").value;
  v = Math.max(0, v);
  if (t === "srgb") v = v <= 0.0031308 ? 12.92 * v : 1.055 * v ** (1 / 2.4) - 0.055;
  else if (t === "gamma") v = v ** (1 / 2.2);
  return Math.max(0, Math.min(255, Math.round(255 * v)));
}
function toImage(img, fn) {
  const out = new ImageData(img.w, img.h);
  for (let i = 0; i < img.w * img.h; i++) out.data.set([...fn(i), 255], 4 * i);
  return out;
}
function paint() {
  const { dec, orig } = state.images;
  if (!dec) return;
  const gain = 2 ** Number($("exposure").value), mode = $("mode").value, zoom = Number($("zoom").value);
  $("exposure-label").textContent = `${$("exposure").value} EV`;
  const shown = (img) => toImage(img, (i) => [0, 1, 2].map((c) => tone(gain * img.data[3 * i + c])));
  let peak = 0;
  for (const v of orig.data) peak = Math.max(peak, v);
  const full = 0.1 * peak || 1;  // the difference's full scale: 10 % of the original's peak
  const diff = toImage(dec, (i) => colormap(Math.hypot(...[0, 1, 2].map((c) => dec.data[3 * i + c] - orig.data[3 * i + c])) / full));
  let a, b = null, ca = "decoded", cb = "original";
  if (mode === "side") { a = shown(dec); b = shown(orig); }
  else if (mode === "decoded") a = shown(dec);
  else if (mode === "original") { a = shown(orig); ca = "original"; }
  else if (mode === "difference") { a = diff; ca = `|decoded - original|, full scale ${full.toPrecision(3)}`; }
  else {  // wipe: decoded left of the line, original right
    const sa = shown(dec), sb = shown(orig), cut = Math.round(Number($("wipe").value) * dec.w);
    for (let y = 0; y < dec.h; y++) for (let x = cut; x < dec.w; x++) { const k = 4 * (y * dec.w + x); sa.data.set(sb.data.subarray(k, k + 4), k); }
    a = sa; ca = "decoded | original";
  }
  putImage($("view-a"), a, zoom);
  const at = state.images.decodedPath.includes("theta_l") ? `interpolated (${$("interp").value})` : "sampled";
  $("caption-a").textContent = `${ca}, ${at}`;
  $("view-info").textContent = `original: the nearest sample, light ${state.images.li}, view ${state.images.vi}`;
  $("view-b").parentElement.hidden = !b;
  if (b) { putImage($("view-b"), b, zoom); $("caption-b").textContent = cb; }
  $("scale-fig").hidden = mode !== "difference";
  if (mode === "difference") drawScale(full);
}
function putImage(cv, img, zoom) {
  cv.width = img.width; cv.height = img.height;
  cv.getContext("2d").putImageData(img, 0, 0);
  cv.style.width = `${img.width * zoom}px`; cv.style.height = `${img.height * zoom}px`;
}
function drawScale(full) {
  const cv = $("scale"), g = cv.getContext("2d");
  for (let y = 0; y < cv.height; y++) { const c = colormap(1 - y / (cv.height - 1)); g.fillStyle = `rgb(${c.join(",")})`; g.fillRect(0, y, cv.width, 1); }
  $("scale-label").textContent = `0 .. ${full.toPrecision(3)}`;
}
function loupe(ev) {
  const cv = ev.target, lp = $("loupe"), rect = cv.getBoundingClientRect();
  const x = Math.floor(((ev.clientX - rect.left) * cv.width) / rect.width), y = Math.floor(((ev.clientY - rect.top) * cv.height) / rect.height);
  const g = lp.getContext("2d");
  g.imageSmoothingEnabled = false;
  g.clearRect(0, 0, lp.width, lp.height);
  g.drawImage(cv, x - 7, y - 7, 15, 15, 0, 0, lp.width, lp.height);
  lp.hidden = false;
  lp.style.left = `${ev.pageX + 16}px`; lp.style.top = `${ev.pageY + 16}px`;
}
const texel = guard(async (ev) => {
  const cv = ev.target, rect = cv.getBoundingClientRect();
  const x = Math.floor(((ev.clientX - rect.left) * cv.width) / rect.width), y = Math.floor(((ev.clientY - rect.top) * cv.height) / rect.height);
  const t = await floats(`/v1/jobs/${state.job.id}/texel?x=${x}&y=${y}&format=f32`);
  const L = t.h, V = t.w, lum = new Float32Array(L * V);
  let hi = 0;
  for (let i = 0; i < L * V; i++) { lum[i] = 0.2126 * t.data[3 * i] + 0.7152 * t.data[3 * i + 1] + 0.0722 * t.data[3 * i + 2]; hi = Math.max(hi, lum[i]); }
  const out = $("texel-table");
  out.width = V; out.height = L;
  const img = new ImageData(V, L);
  for (let i = 0; i < L * V; i++) img.data.set([...colormap(hi ? lum[i] / hi : 0), 255], 4 * i);
  out.getContext("2d").putImageData(img, 0, 0);
  $("texel").hidden = false;
  $("texel-label").textContent = `(${x}, ${y}), peak ${hi.toPrecision(3)}`;
});
const download = guard(async (what) => {
  const j = state.job;
  const path = what === "archive" ? `/v1/jobs/${j.id}/archive` : what === "report" ? `/v1/jobs/${j.id}/report`
    : state.images.decodedPath.replace("format=f32", "format=exr");
  const blob = await (await api(path)).blob();
  const a = Object.assign(document.createElement("a"), { href: URL.createObjectURL(blob),
    download: what === "archive" ? `${j.id}.sbtf` : what === "report" ? `${j.id}-report.json` : `${j.id}-l${state.images.li}-v${state.images.vi}.exr` });
  document.body.append(a); a.click(); a.remove();
});

// -- wiring ----------------------------------------------------------------------------------
async function health() {
  try {
    const h = await (await fetch("/healthz")).json();
    state.needsToken = h.token_required;
    $("health").textContent = `${h.status}, ${h.workers_alive} worker(s), ${h.executor}` +
      (h.token_required && !$("token").value.trim() ? "; enter the token" : "");
  } catch (e) { $("health").textContent = "service unreachable"; }
}
const ready = () => !state.needsToken || $("token").value.trim() !== "";  // no request bound to be refused
async function start() {
  $("token").value = sessionStorage.getItem("sbtf-token") || "";
  $("token").addEventListener("change", () => {
    sessionStorage.setItem("sbtf-token", $("token").value);
    health(); refreshUploads(); refreshJobs(); loadEnsembles();
  });
  $("file").addEventListener("change", (ev) => ev.target.files[0] && upload(ev.target.files[0]));
  const drop = $("drop");
  drop.addEventListener("dragover", (ev) => { ev.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (ev) => { ev.preventDefault(); drop.classList.remove("over"); if (ev.dataTransfer.files[0]) upload(ev.dataTransfer.files[0]); });
  $("job-form").addEventListener("submit", submit);
  pick($("pick-light"), "light");
  pick($("pick-view"), "view");
  for (const id of ["interp", "mode"]) $(id).addEventListener("change", render);
  for (const id of ["tone", "zoom"]) $(id).addEventListener("change", paint);
  for (const id of ["exposure", "wipe"]) $(id).addEventListener("input", paint);
  for (const id of ["view-a", "view-b"]) { $(id).addEventListener("mousemove", loupe); $(id).addEventListener("mouseleave", () => { $("loupe").hidden = true; }); $(id).addEventListener("click", texel); }
  $("heatmap").addEventListener("click", (ev) => {
    const cv = ev.target, rect = cv.getBoundingClientRect(), d = state.report.directions;
    const vi = Math.floor(((ev.clientX - rect.left) * cv.width) / rect.width), li = Math.floor(((ev.clientY - rect.top) * cv.height) / rect.height);
    state.light = { theta: d.light.theta_deg[li], phi: d.light.phi_deg[li] };
    state.view = { theta: d.view.theta_deg[vi], phi: d.view.phi_deg[vi] };
    drawPickers(); render();
  });
  document.querySelectorAll("[data-download]").forEach((b) => b.addEventListener("click", () => download(b.dataset.download)));
  await health();
  refreshUploads(); refreshJobs(); loadEnsembles();
  setInterval(refreshJobs, 5000);
  setInterval(health, 10000);
}
async function loadEnsembles() {
  if (!ready()) return;
  try {
    const sel = document.querySelector("#job-form [name=ensemble]"), first = sel.options[0];
    sel.replaceChildren(first, ...(await json("/v1/ensembles")).map((e) => new Option(e.name, e.name)));
  } catch (e) { /* no token yet */ }
}
window.sbtf = { state, render, paint, openJob };
document.addEventListener("DOMContentLoaded", start);
