"""Command line: ``slbench run SUITE.toml --out results.json [--cache DIR] [--report report.md]``,
``slbench compare results.json baseline.json [--tolerance metric=value ...]``,
``slbench ablate ABLATION.toml --out ablation.json [--cache DIR] [--report report.md]`` and
``slbench report results.json --out report.md``.

``compare`` prints what changed and exits 1 when a score dropped beyond its tolerance, 0 otherwise
(results of another suite, image size, cameras or decoders than the baseline's: an error, status 2).
Bad input prints one line ``slbench: error: ...`` and exits with status 2. ``--out`` and ``--report``
are checked before any work: new, or with ``--force`` a results file (report) slbench wrote, in a
writable directory.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from slio.atomic import check_output, write_file_atomic
from slio.errors import run_command
from slio.validate import ConfigError
from slrecon.memory import retain_freed_memory

DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "slbench" / "frames"


def _add_run_outputs(parser: argparse.ArgumentParser, out_help: str) -> None:
    """--out, --cache, --report and --force: what ``run`` and ``ablate`` write and where their frames
    are cached."""
    parser.add_argument("--out", type=Path, required=True, help=out_help)
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE,
                        help=f"frame cache directory (default {DEFAULT_CACHE})")
    parser.add_argument("--report", type=Path, default=None,
                        help="also write a Markdown report (and its PNGs beside it)")
    _add_force(parser)


def _add_force(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--force", action="store_true",
                        help="replace --out (and --report) if it exists: only an slbench results file or report")


def _is_results_file(path: Path) -> bool:
    """Whether ``path`` is a results file slbench wrote (run's or ablate's format): what --force replaces."""
    from slbench.ablate import ABLATION_FORMAT
    from slbench.run import RESULTS_FORMAT

    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(data, dict) and data.get("format") in (RESULTS_FORMAT, ABLATION_FORMAT)


def _is_report_file(path: Path) -> bool:
    """Whether ``path`` is a report slbench wrote (its first line: "# slbench report" or "# slbench ablation")."""
    try:
        with path.open() as f:
            first = f.readline()
    except (OSError, UnicodeDecodeError):
        return False
    return first.startswith(("# slbench report", "# slbench ablation"))


def _check_outputs(args) -> None:
    """Before any work: --out (and --report) new, or with --force an slbench results file (report), and writable."""
    if args.command != "report":
        check_output(args.out, force=args.force, owned=_is_results_file, what="results file")
    report = args.out if args.command == "report" else args.report
    if report is not None:
        check_output(report, force=args.force, owned=_is_report_file, what="report")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="slbench", description="Benchmark suites of slsim frames: render (cached), "
                                     "decode, reconstruct and score them; compare with a baseline; ablation sweeps.")
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="render (or reuse), decode, reconstruct and score a suite")
    r.add_argument("suite", type=Path, help="suite TOML file (see benchmarks/suites/)")
    _add_run_outputs(r, "results JSON to write")
    c = sub.add_parser("compare", help="compare results with a baseline; exit 1 on a regression")
    c.add_argument("results", type=Path)
    c.add_argument("baseline", type=Path)
    c.add_argument("--tolerance", action="append", default=[], metavar="METRIC=VALUE",
                   help="per-metric tolerance, absolute (sen_i=0.02) or relative (surface_mean_mm=10%%)")
    c.add_argument("--all", action="store_true", help="print every compared value, not only the changes")
    a = sub.add_parser("ablate", help="sweep a base suite's fields one at a time and plot the scores (slbench.ablate)")
    a.add_argument("ablation", type=Path, help="ablation TOML file (see benchmarks/ablations/)")
    _add_run_outputs(a, "ablation results JSON to write")
    rp = sub.add_parser("report", help="write the Markdown report of a results JSON (slbench run or ablate)")
    rp.add_argument("results", type=Path)
    rp.add_argument("--out", type=Path, required=True, help="report.md (its PNG is written beside it)")
    _add_force(rp)
    return parser


def _write_json(path: Path, results: dict) -> None:
    """Write atomically: a run stopped half-way leaves no half-written results."""
    write_file_atomic(path, json.dumps(results, indent=1) + "\n")


def _run(args) -> int:
    from slbench.report import write_report
    from slbench.run import run_suite
    from slbench.suite import load_suite

    suite = load_suite(args.suite)
    results = run_suite(suite, args.cache)
    _write_json(args.out, results)
    print(f"wrote {args.out}: {len(results['frames'])} frames in {results['timings_s']['total']:.1f} s")
    if args.report is not None:
        print(f"wrote {write_report(results, args.report)}")
    return 0


def _compare(args) -> int:
    from slbench.compare import compare_results, format_table, load_results, regressed

    overrides = {}
    for item in args.tolerance:
        name, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--tolerance: expected METRIC=VALUE, got {item!r}")
        overrides[name.strip()] = value.strip()
    changes = compare_results(load_results(args.results), load_results(args.baseline), overrides,
                              names=(str(args.results), str(args.baseline)))
    bad = regressed(changes)
    shown = [c for c in changes if c.status not in ("ok", "info")]
    if args.all or shown:
        print(format_table(changes, all_rows=args.all))
    gated = sum(c.status != "info" for c in changes)
    print(f"{args.results} vs {args.baseline}: {gated} gated values, {len(bad)} regressed, "
          f"{sum(c.status == 'better' for c in changes)} improved: {'FAILED' if bad else 'OK'}")
    return 1 if bad else 0


def _ablate(args) -> int:
    from slbench.ablate import load_ablation, run_ablation, write_ablation_report

    ablation = load_ablation(args.ablation)
    results = run_ablation(ablation, args.cache)
    _write_json(args.out, results)
    print(f"wrote {args.out}: {sum(len(a['points']) for a in results['axes'])} points, {ablation.n_frames} frames "
          f"in {results['timings_s']['total']:.1f} s")
    if args.report is not None:
        print(f"wrote {write_ablation_report(results, args.report)}")
    return 0


def _report(args) -> int:
    from slbench.ablate import ABLATION_FORMAT, write_ablation_report
    from slbench.compare import load_results
    from slbench.report import write_report
    from slio.validate import read_json

    data = read_json(args.results, not_found="results file not found")
    if isinstance(data, dict) and data.get("format") == ABLATION_FORMAT:
        print(f"wrote {write_ablation_report(data, args.out)}")
    else:
        print(f"wrote {write_report(load_results(args.results), args.out)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    if args.command in ("run", "ablate"):
        retain_freed_memory()  # many frames decoded in one process (slrecon.memory)
    command = {"run": _run, "compare": _compare, "ablate": _ablate, "report": _report}[args.command]

    def checked() -> int:
        if args.command != "compare":
            _check_outputs(args)
        return command(args)

    return run_command("slbench", checked)


if __name__ == "__main__":
    sys.exit(main())
