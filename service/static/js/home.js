// The home view: choose or drop a BAL file, set options, submit (POST /v1/jobs multipart);
// the recent jobs (GET /v1/jobs), refreshed while the view is shown.

import { apiJson, ApiError } from "./api.js";
import { buildOptionsForm } from "./options-form.js";
import { formatDuration, formatNumber, formatTime } from "./format.js";

const REFRESH_MS = 2000;
let chosenFile = null;
let form = null;
let timer = null;

const $ = (id) => document.getElementById(id);

function choose(file) {
  chosenFile = file || null;
  $("file-name").textContent = file ? `${file.name} (${file.size < 10240 ? `${file.size} bytes` : `${(file.size / 1024).toFixed(0)} KiB`})` : "No file chosen.";
  $("submit-button").disabled = !file;
}

function showError(message) {
  const box = $("submit-error");
  box.textContent = message;
  box.hidden = !message;
}

async function submit(event) {
  event.preventDefault();
  if (!chosenFile || !form) return;
  showError("");
  const body = new FormData();
  body.append("file", chosenFile, chosenFile.name);
  body.append("options", JSON.stringify(form.values()));
  $("submit-button").disabled = true;
  $("submit-status").textContent = "uploading…";
  try {
    const job = await apiJson("/v1/jobs", { method: "POST", body });
    location.hash = `#/jobs/${job.id}`;
  } catch (error) {
    showError(error instanceof ApiError ? `${error.status}: ${error.message}` : String(error));
  } finally {
    $("submit-status").textContent = "";
    $("submit-button").disabled = !chosenFile;
  }
}

function problemText(problem) {
  if (!problem) return "";
  return `${problem.num_cameras} / ${problem.num_points} / ${problem.num_observations}`;
}

function statusText(job) {
  return job.partial ? `${job.status} (partial)` : job.status;
}

async function refreshJobs() {
  try {
    const listing = await apiJson("/v1/jobs?limit=20");
    $("jobs-error").hidden = true;
    $("jobs-total").textContent = `(${listing.total})`;
    $("jobs-body").replaceChildren(...listing.jobs.map((job) => {
      const row = document.createElement("tr");
      row.dataset.id = job.id;
      const cells = [job.id.slice(0, 12), job.name || "", statusText(job),
        problemText(job.problem), formatNumber(job.final_cost), job.iterations ?? "",
        formatDuration(job.duration_s), formatTime(job.created_at)];
      for (const [i, text] of cells.entries()) {
        const cell = row.insertCell();
        if (i >= 4 && i <= 6) cell.className = "num";
        if (i === 1) cell.title = job.name || "";
        if (i === 2) {
          const badge = document.createElement("span");
          badge.className = `status ${job.status}`;
          badge.textContent = text;
          cell.append(badge);
        } else {
          cell.textContent = text;
        }
      }
      row.addEventListener("click", () => { location.hash = `#/jobs/${job.id}`; });
      return row;
    }));
  } catch (error) {
    $("jobs-error").textContent = `Could not list jobs: ${error.message}`;
    $("jobs-error").hidden = false;
  }
}

function wireUpload() {
  const zone = $("drop-zone");
  $("file-input").addEventListener("change", (e) => choose(e.target.files[0]));
  zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    zone.classList.remove("over");
    if (e.dataTransfer.files.length) choose(e.dataTransfer.files[0]);
  });
  $("submit-form").addEventListener("submit", submit);
}

let wired = false;

/** Show the home view (build the form once), and refresh the job list until `leave()`. */
export async function enterHome() {
  if (!wired) {
    wired = true;
    wireUpload();
    try {
      form = await buildOptionsForm($("options-fields"));
    } catch (error) {
      showError(`Could not load the solver options: ${error.message}`);
    }
  }
  await refreshJobs();
  timer = setInterval(refreshJobs, REFRESH_MS);
}

export function leaveHome() {
  clearInterval(timer);
  timer = null;
}
