// ursa's dashboard: live job progress over the API's Server-Sent Events, the cancel
// button, and the forms, which write through the JSON API and show its field-named errors
// next to the fields. Plain JavaScript, no library, nothing loaded from elsewhere.
"use strict";

function showError(form, err) {
  const field = (err && err.field) || "";
  const slot = form.querySelector(`[data-error-of="${field}"]`)
    || form.querySelector(`[data-error-of="${field.split(/[.[]/)[0]}"]`)
    || form.querySelector("[data-error-of]");
  if (slot) slot.textContent = (err && err.message) || String(err);
}

function clearErrors(form) {
  form.querySelectorAll("[data-error-of]").forEach((e) => { e.textContent = ""; });
}

// The CSRF token of the session, set beside the session cookie at login (readable by this
// page's script, not by another site's): every write carries it.
function csrfToken() {
  const m = document.cookie.match(/(?:^|;\s*)ursa_csrf=([^;]+)/);
  return m ? decodeURIComponent(m[1]) : "";
}

async function call(method, url, body, headers) {
  const all = Object.assign({}, headers || {});
  if (method !== "GET") all["x-csrf-token"] = csrfToken();
  const res = await fetch(url, { method, body, headers: all, credentials: "same-origin" });
  const text = await res.text();
  let json = null;
  try { json = text ? JSON.parse(text) : null; } catch (_) { json = null; }
  if (!res.ok) {
    throw (json && json.error) || { message: `${res.status} ${res.statusText}` };
  }
  return json;
}

// Live progress: every progress bar of a job that has not ended follows the job's events.
const TERMINAL = ["finished", "failed", "cancelled"];
function follow(jobId) {
  const source = new EventSource(`/v1/jobs/${jobId}/events`);
  const log = document.querySelector(`[data-events-of="${jobId}"]`);
  const onEvent = (msg) => {
    let e;
    try { e = JSON.parse(msg.data); } catch (_) { return; }
    // Other parts of the page (a trajectory's charts) listen here: one stream per job.
    document.dispatchEvent(new CustomEvent("ursa:job-event", { detail: { jobId, event: e } }));
    if (log) {
      const li = document.createElement("li");
      li.textContent = `${e.at.slice(11, 19)} ${e.kind} ${JSON.stringify(e.data)}`;
      log.appendChild(li);
      log.scrollTop = log.scrollHeight;
    }
    if (e.kind === "progress") {
      const pct = Math.round(100 * Math.max(0, Math.min(1, e.data.progress || 0)));
      document.querySelectorAll(`[data-job="${jobId}"]`).forEach((bar) => {
        bar.querySelector("progress").value = pct;
        bar.querySelector(".pct").textContent = `${pct}%`;
      });
      document.querySelectorAll(`[data-message-of="${jobId}"]`).forEach((m) => {
        m.textContent = e.data.message || "";
      });
    }
    if (e.kind === "status") {
      const status = e.data.status;
      document.querySelectorAll(`[data-status-of="${jobId}"]`).forEach((cell) => {
        cell.innerHTML = `<span class="badge ${status}">${status}</span>`;
      });
      if (TERMINAL.includes(status)) {
        source.close();
        // The job's page shows its result and links once it has ended.
        if (log) setTimeout(() => window.location.reload(), 300);
      }
    }
  };
  ["progress", "status", "log", "row", "shutdown"].forEach((k) => source.addEventListener(k, onEvent));
  source.onerror = () => { /* the browser reconnects with Last-Event-ID */ };
}

document.querySelectorAll("[data-job]").forEach((bar) => {
  const id = bar.dataset.job;
  if (!TERMINAL.includes(bar.dataset.status) && !bar.dataset.followed) {
    document.querySelectorAll(`[data-job="${id}"]`).forEach((b) => { b.dataset.followed = "1"; });
    follow(id);
  }
});
// The events of an ended job, once (its stream replays them and ends).
document.querySelectorAll("[data-events-of]").forEach((log) => {
  const bar = document.querySelector(`[data-job="${log.dataset.eventsOf}"]`);
  if (bar && TERMINAL.includes(bar.dataset.status)) follow(log.dataset.eventsOf);
});

document.querySelectorAll("[data-cancel]").forEach((button) => {
  button.addEventListener("click", async () => {
    button.disabled = true;
    const slot = document.querySelector('[data-error-of="cancel"]');
    try {
      const job = await call("POST", `/v1/jobs/${button.dataset.cancel}/cancel`);
      button.textContent = job.status === "cancelled" ? "Cancelled" : "Cancelling…";
    } catch (err) {
      if (slot) slot.textContent = err.message;
      button.disabled = false;
    }
  });
});

// Upload: several files or a folder; labels and object ids from the names when asked.
const upload = document.querySelector("[data-upload]");
if (upload) {
  const files = upload.querySelector("#upload-files");
  upload.querySelector("#upload-folder").addEventListener("change", (e) => {
    files.webkitdirectory = e.target.checked;
  });
  upload.addEventListener("submit", async (e) => {
    e.preventDefault();
    clearErrors(upload);
    const status = upload.querySelector(".status");
    const chosen = Array.from(files.files).filter((f) => /\.(png|jpe?g)$/i.test(f.name));
    if (chosen.length === 0) {
      showError(upload, { field: "image", message: "choose at least one PNG or JPEG picture" });
      return;
    }
    // Each file goes with its path in the chosen folder (CLASS/IJ.jpg); labels and object
    // ids are read from these names by the server, the rule written once in the core.
    const form = new FormData();
    const name = upload.querySelector("#upload-name").value.trim();
    if (name) form.append("name", name);
    if (upload.querySelector("#upload-label").checked) form.append("label_from_dir", "true");
    const prefix = parseInt(upload.querySelector("#upload-object").value, 10);
    if (prefix > 0) form.append("object_from_name", String(prefix));
    chosen.forEach((f) => form.append("image", f, f.webkitRelativePath || f.name));
    const button = upload.querySelector("button");
    button.disabled = true;
    status.textContent = `uploading ${chosen.length} pictures…`;
    try {
      const set = await call("POST", upload.dataset.upload, form);
      window.location.href = `/image-sets/${set.id}`;
    } catch (err) {
      status.textContent = "";
      showError(upload, err);
      button.disabled = false;
    }
  });
}

// Sorting: queued as a job, whose page shows the progress and then links the session.
const sort = document.querySelector("[data-sort]");
if (sort) {
  // The DMVC choices only for the dmvc method (the others refuse them).
  const method = sort.querySelector("#sort-method");
  const deep = sort.querySelector("#sort-deep");
  const showDeep = () => { deep.hidden = method.value !== "dmvc"; };
  method.addEventListener("change", showDeep);
  showDeep();
  sort.addEventListener("submit", async (e) => {
    e.preventDefault();
    clearErrors(sort);
    const bins = Number(sort.querySelector("#sort-bins").value);
    const model = sort.querySelector("#sort-model").value;
    const params = {
      image_set_id: sort.dataset.sort,
      bins,
      method: method.value,
    };
    if (model) params.models = [model];
    if (method.value === "dmvc") {
      params.variant = sort.querySelector("#sort-variant").value;
      if (sort.querySelector("#sort-retrain").checked) params.retrain = true;
    }
    const button = sort.querySelector("button");
    button.disabled = true;
    try {
      const job = await call("POST", "/v1/jobs", JSON.stringify({ kind: "sorting", params }),
        { "content-type": "application/json" });
      window.location.href = `/jobs/${job.id}`;
    } catch (err) {
      const field = (err.field || "").replace(/^params\./, "");
      showError(sort, { field, message: err.message });
      button.disabled = false;
    }
  });
}

// Parts of a page the server redraws while a job runs (a trajectory's charts, a sweep's
// grid): fetched again from their fragment URL, at most once a second, when the job's
// events (which `follow` streams for its progress bar) log something new; the page reloads
// once the job has ended.
document.querySelectorAll("[data-live-of]").forEach((box) => {
  const id = box.dataset.liveOf;
  if (TERMINAL.includes(box.dataset.status)) return;
  let pending = false;
  let ended = false;
  const redraw = async () => {
    if (pending) return;
    pending = true;
    setTimeout(async () => {
      try {
        const res = await fetch(box.dataset.liveUrl, { credentials: "same-origin" });
        if (res.ok) box.innerHTML = await res.text();
      } finally { pending = false; }
      if (ended) setTimeout(() => window.location.reload(), 300);
    }, 1000);
  };
  document.addEventListener("ursa:job-event", ({ detail }) => {
    if (detail.jobId !== id) return;
    if (detail.event.kind === "log") redraw();
    if (detail.event.kind === "status" && TERMINAL.includes(detail.event.data.status)) {
      ended = true;
      redraw();
    }
  });
});
