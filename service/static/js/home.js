// The home view: choose or drop a BAL file, set options, submit (POST /v1/jobs multipart);
// the recent jobs (GET /v1/jobs), refreshed while the view is shown.

import { apiJson, ApiError } from "./api.js";
import { buildOptionsForm } from "./options-form.js";
import { formatDuration, formatNumber, formatTime } from "./format.js";
import { JOB_COLUMNS } from "./wire.js";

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

// The list's columns are the wire contract's, then the time of submission.
const CELLS = {
  id: (job) => job.id.slice(0, 12), name: (job) => job.name || "", status: statusText,
  problem: (job) => problemText(job.problem), final_cost: (job) => formatNumber(job.final_cost),
  iterations: (job) => job.iterations ?? "", duration_s: (job) => formatDuration(job.duration_s),
  created_at: (job) => formatTime(job.created_at),
};
const COLUMNS = [...JOB_COLUMNS, { key: "created_at", heading: "created" }];
const NUMERIC = new Set(["final_cost", "iterations", "duration_s"]);

function cellText(job, key) {
  return key in CELLS ? CELLS[key](job) : String(job[key] ?? "");
}

async function refreshJobs() {
  try {
    const listing = await apiJson("/v1/jobs?limit=20");
    $("jobs-error").hidden = true;
    $("jobs-total").textContent = `(${listing.total})`;
    $("jobs-body").replaceChildren(...listing.jobs.map((job) => {
      const row = document.createElement("tr");
      row.dataset.id = job.id;
      for (const { key } of COLUMNS) {
        const text = cellText(job, key);
        const cell = row.insertCell();
        if (NUMERIC.has(key)) cell.className = "num";
        if (key === "name") cell.title = job.name || "";
        if (key === "status") {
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
  $("jobs-head").replaceChildren(...COLUMNS.map((c) => Object.assign(
    document.createElement("th"), { textContent: c.heading })));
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
