// The job page's "Full report" block: the items of Ceres' Solver::Summary::FullReport
// (problem sizes, the solver given and used, cost and iterations, the time breakdown) from
// the job's summary, and the options the job ran with. Each row carries its summary field
// (or option) name in data-item (data-option), so that scripts and tests can read it.

import { formatNumber } from "./format.js";

const text = (value) => (value === null || value === undefined ? "–" : String(value));
const seconds = (value) => (typeof value === "number" ? formatNumber(value) : text(value));
const counted = (time, count) => `${seconds(time)} (${text(count)})`;

/** [title, header or null, rows]; a row is [field, label, ...cells(summary)]. */
const GROUPS = [
  ["Problem", null, [
    ["num_parameter_blocks", "Parameter blocks", (s) => s.num_parameter_blocks],
    ["num_parameters", "Parameters", (s) => s.num_parameters],
    ["num_effective_parameters", "Effective parameters", (s) => s.num_effective_parameters],
    ["num_residual_blocks", "Residual blocks", (s) => s.num_residual_blocks],
    ["num_residuals", "Residuals", (s) => s.num_residuals],
  ]],
  ["Solver", ["given", "used"], [
    ["minimizer_type", "Minimizer", (s) => s.minimizer_type, (s) => s.minimizer_type],
    ["trust_region_strategy", "Trust region strategy", (s) => s.trust_region_strategy,
      (s) => s.trust_region_strategy],
    ["dense_linear_algebra_library", "Dense linear algebra library", () => null,
      (s) => s.dense_linear_algebra_library],
    ["sparse_linear_algebra_library", "Sparse linear algebra library", () => null,
      (s) => (s.ordering ? `${s.sparse_linear_algebra_library} + ${s.ordering}` : s.sparse_linear_algebra_library)],
    ["linear_solver", "Linear solver", (s) => s.linear_solver_requested, (s) => s.linear_solver],
    ["num_threads", "Threads", (s) => s.num_threads_requested, (s) => s.num_threads],
    ["elimination_groups", "Linear solver ordering", (s) => (s.elimination_groups ? "automatic" : null),
      (s) => (s.elimination_groups ? s.elimination_groups.join(",") : null)],
    ["schur_structure", "Schur structure", (s) => s.schur_structure, (s) => s.schur_structure],
    ["device", "Device", (s) => s.device, (s) => s.device],
    ["cpu_kernels", "CPU kernels", (s) => s.cpu_kernels_requested, (s) => s.cpu_kernels],
    ["precision", "Precision", (s) => s.precision, (s) => s.precision],
  ]],
  ["Cost and iterations", null, [
    ["initial_cost", "Initial cost", (s) => formatNumber(s.initial_cost)],
    ["final_cost", "Final cost", (s) => formatNumber(s.final_cost)],
    ["cost_change", "Change", (s) => formatNumber(s.initial_cost - s.final_cost)],
    ["iterations", "Minimizer iterations", (s) => s.iterations],
    ["successful_iterations", "Successful steps", (s) => s.successful_iterations],
    ["unsuccessful_iterations", "Unsuccessful steps", (s) => s.unsuccessful_iterations],
    ["status", "Termination", (s) => `${s.status} (${s.message || ""})`],
  ]],
  ["Time (s)", null, [
    ["preprocessing_time_s", "Preprocessor", (s) => seconds(s.preprocessing_time_s)],
    ["residual_time_s", "Residual only evaluation (count)",
      (s) => counted(s.residual_time_s, s.num_residual_evaluations)],
    ["jacobian_time_s", "Jacobian & residual evaluation (count)",
      (s) => counted(s.jacobian_time_s, s.num_jacobian_evaluations)],
    ["linear_solver_time_s", "Linear solver (count)",
      (s) => counted(s.linear_solver_time_s, s.num_linear_solves)],
    ["minimizer_time_s", "Minimizer", (s) => seconds(s.minimizer_time_s)],
    ["postprocessor_time_s", "Postprocessor", (s) => seconds(s.postprocessor_time_s)],
    ["wall_time_s", "Total", (s) => seconds(s.wall_time_s)],
  ]],
];

function table(title, header, rows) {
  const box = document.createElement("div");
  const heading = document.createElement("h4");
  heading.textContent = title;
  const element = document.createElement("table");
  element.className = "report";
  if (header) {
    const head = element.createTHead().insertRow();
    for (const name of ["", ...header]) {
      const cell = document.createElement("th");
      cell.textContent = name;
      head.append(cell);
    }
  }
  const body = element.createTBody();
  for (const [attribute, key, label, cells] of rows) {
    const row = body.insertRow();
    row.dataset[attribute] = key;
    const name = document.createElement("th");
    name.textContent = label;
    row.append(name);
    for (const value of cells) row.insertCell().textContent = text(value);
  }
  box.append(heading, element);
  return box;
}

/** Fill `container` with the report of `summary` (a job's summary record) and `options`
 * (the options it ran with); empty it when there is no summary yet. */
export function renderReport(container, summary, options) {
  container.replaceChildren();
  if (!summary || summary.final_cost === undefined) return false;
  for (const [title, header, rows] of GROUPS) {
    container.append(table(title, header, rows.map(([key, label, ...cells]) =>
      ["item", key, label, cells.map((cell) => cell(summary))])));
  }
  const entries = Object.entries(options || {}).sort(([a], [b]) => a.localeCompare(b));
  container.append(table("Options used", null, entries.map(([key, value]) =>
    ["option", key, key, [Array.isArray(value) ? (value.length ? value.join(",") : null) : value]])));
  return true;
}
