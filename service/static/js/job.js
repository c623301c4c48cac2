// The job view: status (polled), the live iteration table and convergence plot and the 3D
// view's live points (websocket /v1/jobs/{id}/stream, resumed with ?after= on a drop),
// cancel (POST .../cancel), delete (DELETE), downloads of each result format (a cancelled
// solve's partial result included), the error of a failed job.

import { apiFetch, apiJson, askForKey, streamUrl } from "./api.js";
import { formatNumber } from "./format.js";
import { ConvergencePlot } from "./plot.js";
import { renderReport } from "./report.js";
import { PointView } from "./viewer.js";
import { CANCELLING, ITERATION_COLUMNS, TERMINAL_STATUSES } from "./wire.js";

const TERMINAL = new Set(TERMINAL_STATUSES);
const POLL_MS = 1500;
const MAX_POINTS = 200000;
const AUTH_CLOSE_CODES = new Set([1008, 4401, 4403]);
// The iteration table's columns are the wire contract's; numbers unless named here.
const FORMATS = {
  iteration: (v) => String(v), step_accepted: (v) => (v ? "✓" : "✗"),
  linear_solver_iterations: (v) => String(v ?? ""),
};
const COLUMNS = ITERATION_COLUMNS.map((c) => [c.key, FORMATS[c.key] || formatNumber]);

const $ = (id) => document.getElementById(id);
let plot = null;
let viewer = null;
let page = null;

function setStatus(status) {
  const badge = $("job-status");
  badge.textContent = status;
  badge.className = `status ${status}`;
}

function showError(message) {
  $("job-error").textContent = message || "";
  $("job-error").hidden = !message;
}

function partialText(job) {
  if (job.result_kind !== "partial") return "";
  return " The result is the last accepted iterate of the stopped solve.";
}

function summaryText(s) {
  if (!s || s.final_cost === undefined) return "";
  const rms = s.rms_reprojection_error_px !== undefined ? `, RMS reprojection error ${formatNumber(s.rms_reprojection_error_px)} px` : "";
  return `${s.status}: ${s.message || ""} — cost ${formatNumber(s.initial_cost)} → ${formatNumber(s.final_cost)} in ${s.iterations} iterations, ${formatNumber(s.wall_time_s)} s${rms}.`;
}

class JobPage {
  constructor(id) {
    this.id = id;
    this.last = -1;
    this.stride = null;
    this.status = null;
    this.resultKind = null;
    this.ended = false;
    this.stopped = false;
    this.socket = null;
    this.options = null;
    this.reportKey = null;
  }

  async start() {
    $("job-id").textContent = this.id;
    $("iterations-body").replaceChildren();
    $("job-summary").textContent = "";
    this.showReport(null);
    $("job-progress").textContent = "";
    $("job-problem").textContent = "";
    showError("");
    setStatus("loading");
    this.enableActions();
    plot.reset();
    this.poll();
    this.timer = setInterval(() => this.poll(), POLL_MS);
    this.loadBefore();
    this.connect();
  }

  stop() {
    this.stopped = true;
    clearInterval(this.timer);
    if (this.socket) this.socket.close();
  }

  async poll() {
    try {
      const job = await apiJson(`/v1/jobs/${this.id}`);
      if (this.stopped) return;
      this.applyJob(job);
    } catch (error) {
      if (!this.stopped) showError(error.message);
      clearInterval(this.timer);
    }
  }

  applyJob(job) {
    const p = job.problem;
    if (p) $("job-problem").textContent = `${p.num_cameras} cameras · ${p.num_points} points · ${p.num_observations} observations`;
    if (this.status !== CANCELLING || TERMINAL.has(job.status)) this.status = job.status;
    setStatus(this.status);
    if (job.status === "queued" && job.queue_position !== null) {
      $("job-progress").textContent = `position ${job.queue_position} in the queue`;
    }
    this.resultKind = job.result_kind || null;
    if (job.summary) $("job-summary").textContent = summaryText(job.summary) + partialText(job);
    this.options = job.options || this.options;
    if (job.summary) this.showReport(job.summary);
    if (job.status === "failed") showError(job.error || "The job failed.");
    if (TERMINAL.has(job.status)) clearInterval(this.timer);
    this.enableActions();
  }

  /** Render the Full report block; a poll that brings the same summary leaves it as is. */
  showReport(summary) {
    const key = JSON.stringify([summary, this.options]);
    if (key === this.reportKey) return;
    this.reportKey = key;
    $("job-report-card").hidden = !renderReport($("job-report"), summary, this.options);
  }

  enableActions() {
    const done = TERMINAL.has(this.status);
    $("cancel-button").disabled = done || this.status === CANCELLING || !this.status || this.status === "loading";
    $("delete-button").disabled = !this.status || this.status === "loading" || this.status === "deleted";
    for (const button of document.querySelectorAll("button.download")) {
      button.disabled = !this.resultKind;
    }
  }

  async loadBefore() {
    try {
      const scene = await apiJson(`/v1/jobs/${this.id}/scene?source=initial&max_points=${MAX_POINTS}`);
      if (this.stopped) return;
      this.stride = scene.stride;
      viewer.setBefore(scene);
      this.caption(scene);
    } catch (error) {
      if (!this.stopped) $("view-caption").textContent = `(no initial points: ${error.message})`;
    }
  }

  caption(scene) {
    const shown = scene.points.length;
    const decimated = scene.stride > 1 ? `every ${scene.stride}th of ${scene.num_points}` : `all ${scene.num_points}`;
    $("view-caption").textContent = `(${shown} drawn: ${decimated}; ${scene.cameras.length} cameras in red)`;
    $("view-legend").textContent = viewer.legend();
  }

  async loadAfter() {
    try {
      const scene = await apiJson(`/v1/jobs/${this.id}/scene?source=result&max_points=${MAX_POINTS}`);
      if (this.stopped) return;
      viewer.setAfter(scene.points, scene.errors_px, scene.cameras);
      this.caption(scene);
    } catch (error) {
      if (!this.stopped) $("view-caption").textContent = `(no solution points: ${error.message})`;
    }
  }

  connect() {
    if (this.stopped || this.ended) return;
    const every = Math.max(1, Number($("view-every").value) || 5);
    const socket = new WebSocket(streamUrl(this.id, { after: this.last, points_every: every }));
    this.socket = socket;
    socket.onmessage = (event) => this.handle(JSON.parse(event.data));
    socket.onclose = async (event) => {
      if (this.socket !== socket || this.stopped || this.ended) return;
      if (AUTH_CLOSE_CODES.has(event.code)) await askForKey(event.reason || "The stream needs an API key.");
      if (event.code === 4404) return;
      setTimeout(() => this.connect(), 1000);
    };
  }

  /** Reconnect with a new `points_every`, resuming after the last iteration received. */
  reconnect() {
    if (this.ended) return;
    const old = this.socket;
    this.socket = null;
    if (old) old.close();
    this.connect();
  }

  handle(message) {
    switch (message.type) {
      case "iteration":
        if (message.iteration <= this.last) return;
        this.last = message.iteration;
        this.addRow(message);
        plot.add(message);
        if (!TERMINAL.has(this.status) && this.status !== CANCELLING) setStatus(this.status = "running");
        $("job-progress").textContent = `iteration ${message.iteration}, cost ${formatNumber(message.cost)}`;
        this.enableActions();
        break;
      case "points": {
        const stride = this.stride || Math.max(1, Math.ceil(message.points.length / MAX_POINTS));
        viewer.setAfter(stride > 1 ? message.points.filter((_, i) => i % stride === 0) : message.points);
        $("view-legend").textContent = `${viewer.legend()} · live: iteration ${message.iteration}`;
        break;
      }
      case "restart":
        this.last = -1;
        $("iterations-body").replaceChildren();
        plot.reset();
        $("job-progress").textContent = `restarted (attempt ${message.attempt}): ${message.reason || ""}`;
        break;
      case "summary":
        $("job-summary").textContent = summaryText(message);
        this.showReport(message);
        break;
      case "end":
        this.ended = true;
        this.status = message.status;
        setStatus(message.status);
        if (message.status === "failed") showError(message.error || "The job failed.");
        if (message.status === "succeeded") this.resultKind = this.resultKind || "final";
        if (message.status === "succeeded" || message.status === "cancelled") this.loadAfter();
        this.enableActions();
        this.poll();
        break;
      case "error":
        if (message.status === 401) break;  // the close (4401) that follows asks for a key
        this.ended = true;
        showError(message.detail);
        break;
      default:
        break;
    }
  }

  addRow(report) {
    const row = document.createElement("tr");
    for (const [key, format] of COLUMNS) {
      const cell = row.insertCell();
      cell.textContent = format(report[key]);
      if (key !== "step_accepted") cell.className = "num";
    }
    $("iterations-body").prepend(row);
  }

  async cancel() {
    $("cancel-button").disabled = true;
    try {
      const body = await apiJson(`/v1/jobs/${this.id}/cancel`, { method: "POST" });
      if (body && body.status) {
        this.status = body.status;
        setStatus(body.status);
      }
    } catch (error) {
      showError(`Cancel failed: ${error.message}`);
    }
    this.enableActions();
    this.poll();
  }

  async remove() {
    if (!window.confirm(`Delete job ${this.id} and its result?`)) return;
    $("delete-button").disabled = true;
    try {
      await apiFetch(`/v1/jobs/${this.id}`, { method: "DELETE" });
      this.stop();
      location.hash = "#/";
    } catch (error) {
      showError(`Delete failed: ${error.message}`);
      this.enableActions();
    }
  }

  async download(format) {
    try {
      const response = await apiFetch(`/v1/jobs/${this.id}/result?format=${format}`);
      const blob = await response.blob();
      const ext = format === "bal" ? "bal.txt" : format.startsWith("colmap-") ? "zip" : format;
      const link = document.createElement("a");
      link.href = URL.createObjectURL(blob);
      link.download = format.startsWith("colmap-") ? `${this.id}-${format}.${ext}` : `${this.id}.${ext}`;
      document.body.append(link);
      link.click();
      link.remove();
      setTimeout(() => URL.revokeObjectURL(link.href), 10000);
    } catch (error) {
      showError(`Download failed: ${error.message}`);
    }
  }
}

let wired = false;

function wire() {
  $("iterations-head").replaceChildren(...ITERATION_COLUMNS.map((c) => Object.assign(
    document.createElement("th"), { textContent: c.heading, title: c.key })));
  plot = new ConvergencePlot($("plot"));
  viewer = new PointView($("viewer"));
  $("cancel-button").addEventListener("click", () => page && page.cancel());
  $("delete-button").addEventListener("click", () => page && page.remove());
  for (const button of document.querySelectorAll("button.download")) {
    button.addEventListener("click", () => page && page.download(button.dataset.format));
  }
  const mode = () => {
    viewer.setMode($("view-show").value, $("view-colour").value);
    $("view-legend").textContent = viewer.legend();
  };
  $("view-show").addEventListener("change", mode);
  $("view-colour").addEventListener("change", mode);
  $("view-every").addEventListener("change", () => page && page.reconnect());
}

/** Show job `id`: a fresh plot, table and 3D view for it. */
export function enterJob(id) {
  if (!wired) {
    wired = true;
    wire();
  }
  if (page) page.stop();
  viewer.reset();
  page = new JobPage(id);
  page.start();
}

export function leaveJob() {
  if (page) page.stop();
  page = null;
}
