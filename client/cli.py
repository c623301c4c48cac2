"""The `python -m client` command line: submit, follow, status, result, cancel, delete,
restart, list.

Exit codes: 0 success; 1 the job failed or was cancelled; 2 bad usage or the server
rejected the request (its problem detail goes to stderr).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any, TextIO

from .client import Client
from .errors import FaisceauError
from .job import Job
from .models import RESULT_FORMATS, format_from_suffix
from .progress import ProgressLine
from .table import iteration_header, iteration_row, job_rows, summary_lines

EXIT_OK, EXIT_JOB_FAILED, EXIT_USAGE = 0, 1, 2

# Common SolverOptions as flags; any other option goes through --option key=value and
# the server validates all of them against SolverOptions.
_OPTION_FLAGS: tuple[tuple[str, type, str], ...] = (
    ("linear_solver", str, "step solver: auto, cholmod, pcg, lsmr, dense_qr"),
    ("ordering", str, "fill-reducing ordering for cholmod"),
    ("precision", str, "float64, float32, mixed or float32-then-float64"),
    ("max_iterations", int, "maximum LM iterations"),
    ("max_wall_time_s", float, "stop after this many seconds of solving"),
    ("function_tolerance", float, "relative cost-change tolerance"),
    ("gradient_tolerance", float, "gradient max-norm tolerance"),
    ("parameter_tolerance", float, "relative step tolerance"),
    ("loss", str, "robust loss, e.g. huber:1 or cauchy:2"),
    ("eta", float, "forcing term of pcg/lsmr"),
)


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="python -m client", description="Submit bundle-adjustment problems to a "
        "Faisceau server and fetch their results.")
    _add_connection_flags(parser, defaults=True)
    common = argparse.ArgumentParser(add_help=False)
    _add_connection_flags(common, defaults=False)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, text: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=text, description=text, parents=[common])

    submit = command("submit", "upload a BAL file and print the job id")
    submit.add_argument("file", help="BAL problem (plain, .bz2 or .gz)")
    submit.add_argument("--follow", action="store_true",
                        help="stream the iterations as a table, then print the summary")
    submit.add_argument("--name", help="label of the job in listings (default: the file name)")
    submit.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help="a live line on stderr while uploading and queued (default: "
                        "when stderr is a terminal)")
    _add_option_flags(submit)

    follow = command("follow", "stream an existing job's iterations")
    follow.add_argument("id")
    follow.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help="a live line on stderr while the job is queued (default: when "
                        "stderr is a terminal)")
    status = command("status", "print a job's record as JSON")
    status.add_argument("id")
    result = command("result", "download a finished job's solution")
    result.add_argument("id")
    result.add_argument("-o", "--output", required=True,
                        help="output file; its suffix picks the format (.ply .bal .npz .json)")
    result.add_argument("--format", choices=RESULT_FORMATS, help="override the suffix")
    cancel = command("cancel", "cancel a queued or running job (a running solve keeps its "
                     "last accepted iterate as a partial result)")
    cancel.add_argument("id")
    delete = command("delete", "delete a job and its data (a running solve is stopped first)")
    delete.add_argument("id")
    restart = command("restart", "run a finished job's input again as a new job; options "
                      "given replace the old job's, the others are kept")
    restart.add_argument("id")
    restart.add_argument("--name", help="label of the new job (default: the old job's)")
    restart.add_argument("--follow", action="store_true",
                         help="stream the iterations as a table, then print the summary")
    _add_option_flags(restart)
    listing = command("list", "list recent jobs, newest first")
    listing.add_argument("--limit", type=int, default=20)
    listing.add_argument("--offset", type=int, default=0)
    listing.add_argument("--json", action="store_true", help="print the raw page as JSON")
    return parser


def _add_option_flags(parser: argparse.ArgumentParser) -> None:
    """--option KEY=VALUE and the common SolverOptions flags."""
    parser.add_argument("--option", "-O", action="append", default=[], metavar="KEY=VALUE",
                        help="any SolverOptions key (repeatable); VALUE is read as JSON "
                        "when it parses, else as a string")
    for name, kind, text in _OPTION_FLAGS:
        parser.add_argument("--" + name.replace("_", "-"), dest=name, type=kind, help=text)


def _add_connection_flags(parser: argparse.ArgumentParser, defaults: bool) -> None:
    """--url/--api-key/--timeout, accepted before or after the subcommand; the copies on
    subcommands default to SUPPRESS so they only override when given."""
    def default(value: Any) -> Any:
        return value if defaults else argparse.SUPPRESS

    parser.add_argument("--url", default=default(None),
                        help="server URL (default $FAISCEAU_URL or http://127.0.0.1:8000)")
    parser.add_argument("--api-key", default=default(None),
                        help="API key (default $FAISCEAU_API_KEY)")
    parser.add_argument("--timeout", type=float, default=default(30.0),
                        help="HTTP timeout in seconds")


def parse_options(args: argparse.Namespace) -> dict[str, Any]:
    """SolverOptions keys from the flags and `--option key=value` pairs."""
    options: dict[str, Any] = {}
    for pair in args.option:
        key, sep, raw = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--option expects KEY=VALUE, got {pair!r}")
        options[key.strip().replace("-", "_")] = _parse_value(raw)
    for name, _, _ in _OPTION_FLAGS:
        value = getattr(args, name)
        if value is not None:
            options[name] = value
    return options


def _parse_value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except ValueError:
        return raw


def follow_job(job: Job, out: TextIO, err: TextIO, line: ProgressLine | None = None) -> int:
    """Print the live iteration table and the summary; exit code from the end status.
    While the job waits, `line` (if any) shows its queue position; the table starts
    with the first iteration."""
    end: dict[str, Any] = {}
    header = False
    for message in job.stream():
        kind = message.get("type")
        if kind == "queued" and line is not None:
            line.update(message)
        if kind == "iteration":
            if not header:
                if line is not None:
                    line.close()
                print(iteration_header(), file=out, flush=True)
                header = True
            print(iteration_row(message), file=out, flush=True)
        elif kind == "summary":
            print("", file=out)
            for text in summary_lines(message):
                print(text, file=out)
        elif kind == "end":
            end = message
    if line is not None:
        line.close()
    status = end.get("status")
    if status == "succeeded":
        return EXIT_OK
    reason = f": {end['error']}" if end.get("error") else ""
    print(f"job {job.id} {status}{reason}", file=err)
    return EXIT_JOB_FAILED


def _show_progress(args: argparse.Namespace, err: TextIO) -> bool:
    """`--progress`/`--no-progress`, else whether stderr is a terminal."""
    if args.progress is not None:
        return bool(args.progress)
    isatty = getattr(err, "isatty", None)
    return bool(isatty and isatty())


def _run(args: argparse.Namespace, client: Client, out: TextIO, err: TextIO) -> int:
    if args.command == "submit":
        line = ProgressLine(None, err) if _show_progress(args, err) else None
        job = client.submit(args.file, name=args.name, **parse_options(args),
                            progress=line.uploading if line is not None else None)
        if line is not None:
            line.job_id = job.id
            line.close()
        print(job.id, file=out, flush=True)
        if not args.follow:
            return EXIT_OK
        return follow_job(job, out, err, ProgressLine(job.id, err) if line else None)
    if args.command == "follow":
        line = ProgressLine(args.id, err) if _show_progress(args, err) else None
        return follow_job(client.job(args.id), out, err, line)
    if args.command == "status":
        print(json.dumps(client.job(args.id).status(), indent=2), file=out)
        return EXIT_OK
    if args.command == "result":
        fmt = args.format or format_from_suffix(args.output)
        path = client.job(args.id).download(args.output, format=fmt)
        print(f"wrote {path} ({fmt})", file=out)
        return EXIT_OK
    if args.command == "cancel":
        record = client.job(args.id).cancel()
        print(f"{record.get('id', args.id)} {record.get('status')}", file=out)
        if record.get("status") == "cancelling":
            print("the solve stops at its next iteration and keeps its last accepted "
                  "iterate as a partial result", file=err)
        return EXIT_OK
    if args.command == "delete":
        record = client.job(args.id).delete()
        print(f"{record['id']} {record['status']}", file=out)
        return EXIT_OK
    if args.command == "restart":
        job = client.job(args.id).restart(name=args.name, **parse_options(args))
        print(job.id, file=out, flush=True)
        print(f"job {args.id} restarted as {job.id}", file=err, flush=True)
        return follow_job(job, out, err) if args.follow else EXIT_OK
    page = client.jobs(limit=args.limit, offset=args.offset)
    if args.json:
        print(json.dumps(page, indent=2), file=out)
    else:
        for line in job_rows(page.get("jobs", [])):
            print(line, file=out)
        print(f"{len(page.get('jobs', []))} of {page.get('total', '?')} jobs", file=out)
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI on `argv` (default `sys.argv[1:]`) and return the exit code."""
    out, err = sys.stdout, sys.stderr
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    try:
        with Client(args.url, api_key=args.api_key, timeout=args.timeout) as client:
            return _run(args, client, out, err)
    except FaisceauError as exc:
        print(f"error: {exc}", file=err)
        return EXIT_USAGE
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=err)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("\ninterrupted; the job keeps running on the server", file=err)
        return 130
