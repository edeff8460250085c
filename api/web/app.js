// The page: submit a panorama (boxes drawn here, or masks) or a prompt, follow the job's
// events, show its stages, objects, warnings, previews and the scene in 3D. A job has
// its own address, /jobs/<id> (or /?job=<id>), so a finished scene can be reopened.
import { BoxEditor } from "/static/app/boxes.js";

const $ = (id) => document.getElementById(id);
const log = (line) => { $("log").textContent += line + "\n"; $("log").scrollTop = 1e9; };
const KEY_STORE = "pano3d-api-key";
const auth = () => { const k = $("key").value.trim(); return k ? { Authorization: `Bearer ${k}` } : {}; };
const api = (url, init = {}) => fetch(url, { ...init, headers: { ...(init.headers || {}), ...auth() } });

$("key").value = localStorage.getItem(KEY_STORE) || "";
$("key").addEventListener("change", () => { localStorage.setItem(KEY_STORE, $("key").value.trim()); loadLabels(); });

const editor = new BoxEditor({ editor: $("editor"), img: $("pano-img"), list: $("box-list"), labelInput: $("new-label") });
$("panorama").addEventListener("change", async () => {
  const file = $("panorama").files[0];
  $("editor").hidden = $("boxes-help").hidden = !file;
  if (!file) return;
  try { await editor.load(file); } catch (e) { log(String(e.message)); $("editor").hidden = true; }
});

async function loadLabels() {
  const r = await api("/v1/labels");
  if (!r.ok) return;  // no key yet: the list fills in once there is one
  const { labels } = await r.json();
  $("labels").replaceChildren(...labels.map((l) => Object.assign(document.createElement("option"), { value: l })));
}
loadLabels();

async function errorText(r) {
  try { const b = await r.json(); return `${r.status} ${b.code}: ${b.message}`; } catch { return `${r.status}`; }
}

async function submit(url, init) {
  const r = await api(url, { method: "POST", ...init });
  if (!r.ok) { log(`error ${await errorText(r)}`); return; }
  const job = await r.json();
  history.pushState({}, "", `/jobs/${job.id}`);
  openJob(job);
  $("job").scrollIntoView();
}

$("upload").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const form = new FormData();
  for (const input of ev.target.querySelectorAll("input[type=file]"))
    for (const file of input.files) form.append(input.name, file);
  if (editor.boxes.length) form.append("boxes", JSON.stringify(editor.toJSON()));
  const options = $("options").value.trim();
  if (options) form.append("options", options);
  submit("/v1/jobs", { body: form });
});
$("text").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const f = ev.target.elements;
  submit("/v1/jobs/text", { headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ prompt: f.prompt.value, seed: Number(f.seed.value) }) });
});

// ---- one job -------------------------------------------------------------------------

let current = null;  // {job, stages: Map, objects: Map, stage}

function openJob(job) {
  current = { job, stages: new Map(job.stages.map((s) => [s.name, { ...s }])), objects: new Map(), stage: job.stage };
  $("job").hidden = false;
  $("job-link").href = `/jobs/${job.id}`;
  for (const id of ["files", "previews", "warnings"]) $(id).replaceChildren();
  $("viewer-box").hidden = true;
  render();
  if (job.status === "succeeded" || job.status === "failed" || job.status === "canceled") finished(job);
  else follow(job);
}

function render() {
  const { job, stages, stage } = current;
  const running = job.status === "running";
  const n = stages.size;
  $("title").textContent = `Job ${job.id}: ${job.status}` +
    (running && stage ? ` \u2014 ${stage} (stage ${n})` : "");
  $("title").dataset.status = job.status;
  $("bar").value = job.progress;
  $("stages").tBodies[0].replaceChildren(...[...stages.values()].map((s) =>
    row([s.name, s.status, s.seconds ?? "", s.message], s.status)));
  const objects = job.objects.length
    ? job.objects.map((o) => row([o.name, o.label, o.status, o.source ?? "", o.error ?? ""], o.status))
    : [...current.objects.entries()].map(([name, where]) => row([name, "", where, "", ""], "running"));
  $("objects").tBodies[0].replaceChildren(...objects);
  $("warnings").replaceChildren(...job.warnings.map((w) => Object.assign(document.createElement("li"), { textContent: w })));
}

function row(cells, cls) {
  const tr = document.createElement("tr");
  tr.className = cls;
  for (const c of cells) tr.append(Object.assign(document.createElement("td"), { textContent: String(c) }));
  return tr;
}

// The event stream is read with fetch, not EventSource, because EventSource cannot send
// the Authorization header; Last-Event-ID resumes it after a dropped connection.
async function follow(job) {
  let last = null;
  for (let attempt = 0; attempt < 20; attempt++) {
    try {
      const r = await api(job.urls.events, { headers: last ? { "Last-Event-ID": last } : {} });
      if (!r.ok) { log(`events: error ${await errorText(r)}`); return; }
      const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
      let buf = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buf += value;
        let cut;
        while ((cut = buf.indexOf("\n\n")) >= 0) {
          const ev = parse(buf.slice(0, cut));
          buf = buf.slice(cut + 2);
          if (ev.id) last = ev.id;
          if (ev.data.length && handle(job.id, ev.event, JSON.parse(ev.data.join("\n")))) return;
        }
      }
    } catch (e) { log(`event stream interrupted (${e}); reconnecting`); }
    await new Promise((ok) => setTimeout(ok, 1000));
  }
}

function parse(block) {
  const ev = { id: null, event: "message", data: [] };
  for (const line of block.split("\n")) {
    if (line.startsWith(":")) continue;  // the `: keep-alive` comment
    const i = line.indexOf(":");
    const name = line.slice(0, i), value = line.slice(i + 1).replace(/^ /, "");
    if (name === "id") ev.id = value; else if (name === "event") ev.event = value; else if (name === "data") ev.data.push(value);
  }
  return ev;
}

const STAGE_STATUS = { started: "running", progress: "running", finished: "finished", failed: "failed", skipped: "skipped" };

/** One event; true when the stream is over. */
function handle(jobId, event, data) {
  if (!current || current.job.id !== jobId) return true;  // another job was opened meanwhile
  const job = current.job;
  if (event === "status") {
    job.status = data.status;
    if (data.message) log(`status ${data.status}: ${data.message}`);
  } else if (event === "progress") {
    job.status = "running";
    job.progress = Math.max(job.progress, data.fraction);
    current.stage = data.stage;
    const s = current.stages.get(data.stage) || { name: data.stage, seconds: null, message: "" };
    s.status = STAGE_STATUS[data.status];
    if (data.status !== "progress") s.message = data.message;
    if (data.status === "finished" && s.started !== undefined) s.seconds = Math.round((data.elapsed - s.started) * 100) / 100;
    if (data.status === "started") s.started = data.elapsed;
    current.stages.set(data.stage, s);
    if (data.index !== null && data.index !== undefined && data.message) current.objects.set(data.message, `in ${data.stage}`);
  } else if (event === "done") {
    current.job = data;
    current.stages = new Map(data.stages.map((s) => [s.name, s]));
    render();
    finished(data);
    return true;
  }
  render();
  return false;
}

function finished(job) {
  if (job.error) log(`${job.error.code}: ${job.error.message}`);
  for (const f of job.outputs) {
    const li = document.createElement("li");
    li.innerHTML = '<a href="#"></a> <span></span>';
    li.firstChild.textContent = f.name;
    li.lastChild.textContent = `(${(f.size / 1e6).toFixed(2)} MB)`;
    li.firstChild.addEventListener("click", (ev) => { ev.preventDefault(); download(f.url, f.name); });
    $("files").append(li);
  }
  if (job.status === "succeeded") {
    const li = document.createElement("li");
    li.innerHTML = '<a href="#">scene.zip</a> (every file above, zipped when asked for)';
    li.firstChild.addEventListener("click", (ev) => { ev.preventDefault(); download(`${job.urls.files}scene.zip`, "scene.zip"); });
    $("files").append(li);
  }
  showPreviews(job);
  if (job.status === "succeeded") show3d(job);
}

async function fetchBytes(url) {
  const r = await api(url);
  if (!r.ok) throw new Error(`${url}: ${await errorText(r)}`);
  return r.arrayBuffer();
}

/** Bytes first..last (inclusive) of a file: a Range request (a server that sends the whole file is cut here). */
async function fetchRange(url, first, last) {
  const r = await api(url, { headers: { Range: `bytes=${first}-${last}` } });
  if (!r.ok) throw new Error(`${url}: ${await errorText(r)}`);
  const bytes = await r.arrayBuffer();
  return r.status === 206 ? bytes : bytes.slice(first, last + 1);
}

/** The background Gaussians as a PLY of their own: the first rows of scene.ply
 *  (transforms.json's scene_ply.background), fetched as one byte range after its header,
 *  which gets their count. Null without background Gaussians. */
async function backgroundPly(job) {
  const ply = job.outputs.find((o) => o.name === "scene.ply");
  const doc = job.outputs.find((o) => o.name === "transforms.json");
  if (!ply || !doc) return null;
  const rows = JSON.parse(new TextDecoder().decode(await fetchBytes(doc.url))).scene_ply?.background;
  if (!rows || rows[1] === 0) return null;
  const head = new TextDecoder("latin1").decode(await fetchRange(ply.url, 0, 16383));
  const end = head.indexOf("end_header\n") + "end_header\n".length;
  const header = head.slice(0, end);
  const rowBytes = 4 * (header.match(/^property float /gm) || []).length;
  const body = await fetchRange(ply.url, end, end + rows[1] * rowBytes - 1);
  const own = new TextEncoder().encode(header.replace(/^element vertex \d+$/m, `element vertex ${rows[1]}`));
  const out = new Uint8Array(own.length + body.byteLength);
  out.set(own);
  out.set(new Uint8Array(body), own.length);
  return out.buffer;
}

async function showPreviews(job) {
  for (const f of job.outputs.filter((o) => o.name.startsWith("preview/") && o.name.endsWith(".png"))) {
    const fig = document.createElement("figure");
    const img = document.createElement("img");
    img.alt = f.name;
    img.src = URL.createObjectURL(new Blob([await fetchBytes(f.url)], { type: "image/png" }));
    fig.append(img, Object.assign(document.createElement("figcaption"), { textContent: f.name }));
    $("previews").append(fig);
  }
}

async function show3d(job) {
  const status = (text) => { $("viewer-status").textContent = text; };
  $("viewer-box").hidden = false;
  let SceneViewer;
  try {
    ({ SceneViewer } = await import("/static/app/viewer.js"));
  } catch (e) {
    status("The 3D viewer is not installed on this server (its JavaScript comes from npm with `make install`); " +
           "download scene.glb and scene.ply below instead.");
    $("viewer-box").dataset.state = "missing";
    return;
  }
  $("viewer").replaceChildren();
  const viewer = new SceneViewer($("viewer"), (picked) => showPicked(job, picked));
  window.pano3dViewer = viewer;  // for the browser tests and the curious
  for (const part of ["room", "objects", "splats"]) {
    const box = $(`show-${part}`);
    box.onchange = () => viewer.show(part, box.checked);
    viewer.show(part, box.checked);
  }
  const glb = job.outputs.find((o) => o.name === "scene.glb");
  try {
    status("loading scene.glb ...");
    if (glb) await viewer.loadGlb(await fetchBytes(glb.url));
    status("loading the Gaussian background ...");
    const ply = await backgroundPly(job);
    if (ply) await viewer.loadSplats(ply);
    status(ply ? "" : "(this job has no background Gaussians)");
    $("viewer-box").dataset.state = "ready";
  } catch (e) {
    status(`the scene could not be shown: ${e.message}`);
    $("viewer-box").dataset.state = "failed";
  }
}

function showPicked(job, picked) {
  const box = $("picked");
  if (!picked) { box.textContent = "Nothing there (click an object)."; return; }
  const state = job.objects.find((o) => o.name === (picked.instance || picked.name));
  const lines = [["name", picked.instance || picked.name], ["label", picked.label], ["asset", picked.asset ?? "none"],
                 ["status", state?.status ?? ""], ["warnings", state?.error ?? "none"]];
  box.replaceChildren(...lines.map(([k, v]) => {
    const p = document.createElement("div");
    p.dataset.field = k;
    p.innerHTML = "<b></b> <span></span>";
    p.firstChild.textContent = k;
    p.lastChild.textContent = v;
    return p;
  }));
}

// Links cannot carry the key either: fetch the file, then save it.
async function download(url, name) {
  const r = await api(url);
  if (!r.ok) { log(`download ${name}: error ${await errorText(r)}`); return; }
  const a = document.createElement("a");
  a.href = URL.createObjectURL(await r.blob());
  a.download = name.split("/").pop();
  a.click();
  URL.revokeObjectURL(a.href);
}

$("delete").addEventListener("click", async () => {
  const job = current?.job;
  if (!job) return;
  const finishedJob = ["succeeded", "failed", "canceled"].includes(job.status);
  if (!confirm(finishedJob ? `Delete job ${job.id} and its files?` : `Cancel job ${job.id}?`)) return;
  const r = await api(job.urls.self, { method: "DELETE" });
  if (!r.ok) { log(`delete: error ${await errorText(r)}`); return; }
  if (r.status === 204) {
    log(`job ${job.id} and its files are deleted`);
    $("title").textContent = `Job ${job.id}: deleted`;
    $("title").dataset.status = "deleted";
    for (const id of ["files", "previews"]) $(id).replaceChildren();
    $("viewer-box").hidden = true;
  } else log(`job ${job.id}: cancel requested`);
});

async function startFromAddress() {
  const id = location.pathname.match(/^\/jobs\/([^/]+)$/)?.[1] || new URLSearchParams(location.search).get("job");
  if (!id) return;
  const r = await api(`/v1/jobs/${encodeURIComponent(id)}`);
  if (!r.ok) { log(`job ${id}: ${await errorText(r)}${r.status === 401 ? " (enter the API key, then reload)" : ""}`); return; }
  openJob(await r.json());
}
window.addEventListener("popstate", () => location.reload());
startFromAddress();
