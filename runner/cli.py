"""``nhstab``: query and maintain the results store, and write reports (docs/cli.md, "nhstab":
the subcommands and their exit codes). Each module of :data:`PLUGIN_COMMANDS` (the studies)
adds its subcommand with ``add_parser(subparsers, parents)``, setting ``func(args) -> int`` as
its default. Every error is one line on stderr.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path

from . import DEFAULT_STORE
from .entry import VersionAction, exit_process
from .messages import error_line

__all__ = ["main", "build_parser", "PLUGIN_COMMANDS", "CommandError", "CommandExit"]

PROG = "nhstab"
#: subcommand modules: name -> module that defines ``add_parser(subparsers, parents)``
PLUGIN_COMMANDS = {"reproduce": "runner.studies.reproduce", "tune": "runner.studies.tune",
                   "robustness": "runner.studies.robustness"}
FORMATS = ("table", "csv", "json", "parquet")
#: columns ``runs list`` shows by default (those the store has)
LIST_COLUMNS = ("run_id", "status", "case", "plant", "controller", "fidelity", "ic_mapping",
                "adaptation", "settling_s", "final_norm", "max_abs_theta_deg", "sweep_id",
                "recorded_at")


class CommandError(Exception):
    """Bad input to a subcommand; printed as one line, exit code 2."""


class CommandExit(Exception):
    """A subcommand that has said why it stops (an interrupted study: what is stored); its exit
    code is ``args[0]``."""


def _open_store(root: str):
    from nhstab.store import Store

    from .schema import ConfigError
    from .stores import check_store_root

    try:
        check_store_root(root, "--store")
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    path = Path(root)
    if not (path / "STORE.json").exists():
        raise CommandError(f"--store {root}: no results store there (run nhstab-run first, or "
                           "pass --store DIR)")
    try:
        return Store(path)
    except ValueError as exc:
        raise CommandError(f"--store {root}: {exc}") from None


def _sql(store, sql: str, params=None, **limits):
    """``store.query(sql, params, **limits)``; bad SQL is a :class:`CommandError` (a store
    fault propagates)."""
    from nhstab.store import QueryError

    try:
        return store.query(sql, params, **limits)
    except QueryError as exc:
        raise CommandError(f"query failed: {exc}") from None


_SIZE_UNITS = {"": 1, "b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12,
               "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


def _memory_limit(text: str):
    """``--memory-limit``: bytes from ``25%`` (of the physical memory), ``4GB``, ``512MiB`` or
    ``none`` (DuckDB's own default); :class:`CommandError` naming the option otherwise."""
    from nhstab.store import query

    t = text.strip().lower()
    if t == "none":
        return None
    m = re.fullmatch(r"([0-9]*\.?[0-9]+(?:e[0-9]+)?)\s*(%|[kmgt]i?b|b)?", t)
    value, unit = (float(m.group(1)), m.group(2) or "") if m else (math.nan, "")
    ram = query.physical_memory()
    if not (value > 0 and math.isfinite(value)) or (unit == "%" and (value > 100 or ram is None)):
        raise CommandError(f"--memory-limit {text}: expected a size such as 25%, 4GB or 512MiB "
                           "(or none)")
    return int(ram * value / 100) if unit == "%" else int(value * _SIZE_UNITS[unit])


def _timeout(text: str):
    """``--timeout``: seconds > 0, or ``none``."""
    if text.strip().lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (value > 0 and math.isfinite(value)):
        raise CommandError(f"--timeout {text}: expected a number of seconds > 0 (or none)")
    return value


def _table(df) -> str:
    import pandas as pd

    if df.empty:
        return "(no rows)" if len(df.columns) == 0 else \
            "  ".join(map(str, df.columns)) + "\n(no rows)"
    df = df.copy()
    for c in df.columns:  # missing text is blank; missing numbers stay NaN (and inf is inf)
        if df[c].dtype == object or pd.api.types.is_string_dtype(df[c]):
            df[c] = df[c].astype(object).where(df[c].notna(), "")
    with pd.option_context("display.max_colwidth", 60, "display.width", 10_000,
                           "display.max_columns", None, "display.max_rows", None):
        return df.to_string(index=False)


def _emit(df, fmt: str, out: str | None) -> None:
    """Write a frame in a format: aligned table, CSV (inf -> empty), JSON (inf -> null), or
    Parquet (needs ``-o``)."""
    from nhstab.store import to_csv, to_json

    if fmt == "parquet":
        if not out:
            raise CommandError("--format parquet needs -o FILE")
        df.to_parquet(out, index=False)
    else:
        text = {"table": _table, "csv": to_csv, "json": lambda d: to_json(d, indent=1)}[fmt](df)
        text += "" if text.endswith("\n") else "\n"
        if not out:
            sys.stdout.write(text)
            return
        Path(out).write_text(text)
    print(f"wrote {len(df)} row(s) to {out}")


def cmd_query(args) -> int:
    limits = {"memory_limit": _memory_limit(args.memory_limit), "timeout": _timeout(args.timeout)}
    store = _open_store(args.store)
    _emit(_sql(store, args.sql, **limits), args.format, args.output)
    return 0


def cmd_runs_list(args) -> int:
    store = _open_store(args.store)
    have = set(_sql(store, "SELECT * FROM runs LIMIT 0").columns)
    cols = [c.strip() for c in args.columns.split(",")] if args.columns else [
        c for c in LIST_COLUMNS if c in have]
    unknown = [c for c in cols if c not in have]
    if unknown:
        raise CommandError(f"--columns: no such column(s) {', '.join(unknown)} in runs")
    where = f" WHERE ({args.where})" if args.where else ""
    limit = f" LIMIT {int(args.limit)}" if args.limit and args.limit > 0 else ""
    quoted = ", ".join('"' + c.replace('"', '""') + '"' for c in cols)
    df = _sql(store, f"SELECT {quoted} FROM runs{where} ORDER BY \"sequence\" NULLS FIRST, "
                           f"recorded_at, run_id{limit}")  # the store's order, not a clock
    total = int(_sql(store, f"SELECT count(*) AS n FROM runs{where}")["n"].iloc[0])
    _emit(df, args.format, args.output)
    if args.format == "table" and not args.output and total > len(df):
        print(f"({len(df)} of {total} runs shown; --limit 0 shows all)")
    return 0


def _resolve_id(store, prefix: str) -> str:
    from nhstab.store.segments import check_run_id

    try:
        check_run_id(prefix, "RUN_ID")
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    df = _sql(store, "SELECT run_id FROM runs WHERE starts_with(run_id, ?)", [prefix])
    ids = sorted(set(df["run_id"].astype(str)))
    if not ids:
        raise CommandError(f"RUN_ID {prefix!r}: no stored run has this id (or prefix)")
    if prefix in ids:
        return prefix
    if len(ids) > 1:
        raise CommandError(f"RUN_ID {prefix!r} is ambiguous: {', '.join(ids[:10])}")
    return ids[0]


def cmd_runs_show(args) -> int:
    store = _open_store(args.store)
    rid = _resolve_id(store, args.run_id)
    df = _sql(store, "SELECT * FROM runs WHERE run_id = ?", [rid])
    if args.format != "table":
        _emit(df, args.format, args.output)
        return 0
    from nhstab.store import to_records

    rec = to_records(df)[0]
    config = rec.pop("config", None)
    tb = rec.pop("traceback", None)
    rec = {k: v for k, v in rec.items() if v is not None}  # columns of other laws/plants
    width = max(len(k) for k in rec)
    lines = [f"{k:<{width}}  {v}" for k, v in rec.items()]
    if config:
        try:
            config = json.dumps(json.loads(config), indent=2, sort_keys=True)
        except ValueError:
            pass
        lines += ["", "config (the experiment; its hash is the run id):", config]
    if tb:
        lines += ["", "traceback:", tb.rstrip()]
    print("\n".join(lines))
    return 0


def _ids_phrase(ids) -> str:
    return (f" ({len(ids)} run(s): {', '.join(ids[:5])}{', ...' if len(ids) > 5 else ''})"
            if ids else "")


def cmd_runs_verify(args) -> int:
    store = _open_store(args.store)
    if args.repair:
        summary = store.repair(deep=args.deep)
        for q in summary["quarantined"]:
            print(f"quarantined {q['from']} -> {q['path']}{_ids_phrase(q['run_ids'])}")
        for q in summary["lost"]:
            print(f"lost {q['path']} (gone; the index no longer covers it)"
                  f"{_ids_phrase(q['run_ids'])}")
        for item in summary["left_alone"]:
            print(f"left alone: {item}")
        if summary["runs"]:
            print(f"{len(summary['runs'])} run(s) were in quarantined or lost segments and are "
                  "no longer stored: re-run their sweeps to run them again")
    problems = store.verify(deep=args.deep)
    if problems:
        try:  # the exit code says it even where the reader stops early (`... | head -1`)
            for p in problems:
                print(p)
            print(f"{len(problems)} problem(s) found in {store.root} (`nhstab runs verify "
                  "--repair` moves corrupt segments aside; `nhstab runs gc` removes leftovers "
                  "and stale claims)", flush=True)
        except BrokenPipeError:
            _stdout_closed()
        return 1
    n = int(_sql(store, "SELECT count(*) AS n FROM runs")["n"].iloc[0])
    print(f"store {store.root}: no problem found ({n} runs{', deep check' if args.deep else ''})")
    return 0


def cmd_runs_gc(args) -> int:
    store = _open_store(args.store)
    if args.release_older_than is not None and not args.release_older_than >= 0:
        raise CommandError(f"--release-older-than {args.release_older_than:g}: must be >= 0 "
                           "seconds")
    summary = store.gc(release_host=args.release_host,
                       release_older_than=args.release_older_than)
    left = summary.pop("left_alone", [])
    shown = {k.replace("_", " "): f"{v:.2f}" if isinstance(v, float) else v
             for k, v in summary.items() if not isinstance(v, dict | list)}
    print("gc: " + ", ".join(f"{k} {v}" for k, v in shown.items()))
    for item in left:
        print(f"left alone: {item}")
    return 0


def cmd_compact(args) -> int:
    store = _open_store(args.store)
    info = store.compact()
    if info.get("skipped"):
        print(f"compact: skipped ({info['skipped']})")
    elif info.get("changed"):
        print(f"compact: generation {info.get('generation')}, {info.get('runs')} runs from "
              f"{info.get('segments')} segment(s) in {info.get('seconds', 0):.2f} s")
    else:
        print("compact: already compact")
    return 0


def cmd_report(args) -> int:
    import duckdb

    import reports
    from nhstab.store import QueryError

    store = _open_store(args.store)
    try:
        options = json.loads(args.options) if args.options else None
    except ValueError as exc:
        raise CommandError(f"--options {args.options}: not JSON ({exc})") from None
    if options is not None and not isinstance(options, dict):
        raise CommandError(f"--options {args.options}: must be a JSON object")
    if args.group_by is not None:
        options = {**(options or {}), "group_by": args.group_by}
    command = " ".join([PROG, *sys.argv[1:]])
    try:
        if args.compare:
            if args.sweep or args.run_ids:
                raise CommandError("--compare A B: give the two selections there, not also"
                                   " --sweep or run ids (--where applies to both)")
            known = set(store.sweeps()["sweep_id"].astype(str))
            selections = []
            for sel in args.compare:  # a sweep id, or a condition (and --where) on runs
                where = f"({sel}) AND ({args.where})" if args.where else sel
                ids = (reports.select_runs(store, sweep=sel, where=args.where) if sel in known
                       else reports.select_runs(store, where=where))
                if not ids:
                    raise CommandError(f"--compare {sel}: selects no run (a sweep id or an SQL"
                                       " condition on runs)")
                selections.append((f"sweep {sel}" if sel in known else sel, ids))
            title = args.title or f"{selections[0][0]} against {selections[1][0]}"
            path = reports.build_compare_report(store, selections, title=title,
                                                command=command, out_path=args.output,
                                                options=options)
            n = sum(len(i) for _, i in selections)
        else:
            ids = reports.select_runs(store, sweep=args.sweep, where=args.where,
                                      run_ids=args.run_ids or None)
            if not ids:
                raise CommandError("the selection is empty (check --sweep, --where and the run"
                                   " ids)")
            title = args.title or (f"Sweep {args.sweep}" if args.sweep else f"{len(ids)} runs")
            path = reports.build_report(store, ids, title=title, command=command,
                                        out_path=args.output, sweep_id=args.sweep,
                                        options=options)
            n = len(ids)
    except KeyError as exc:
        raise CommandError(str(exc.args[0]) if exc.args else str(exc)) from None
    except QueryError as exc:  # --where / --compare text the store's read-only gate refused
        raise CommandError(f"query failed: {exc}") from None
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    except duckdb.Error as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CommandError(f"query failed: {first}") from None
    print(f"report: {path} ({n} runs)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--store", default=argparse.SUPPRESS, metavar="DIR",
                        help=f"results store root (default {DEFAULT_STORE})")
    fmt = argparse.ArgumentParser(add_help=False)
    fmt.add_argument("--format", "-f", choices=FORMATS, default="table",
                     help="output format (default: aligned table; json writes inf as null, csv"
                          " as an empty field)")
    fmt.add_argument("-o", "--output", metavar="FILE", help="write to FILE instead of stdout")

    parser = argparse.ArgumentParser(prog=PROG, description="Query and maintain the nhstab "
                                     "results store (docs/cli.md). Runs are made by nhstab-run.")
    parser.add_argument("--store", default=DEFAULT_STORE, metavar="DIR",
                        help=f"results store root (default {DEFAULT_STORE}); also accepted after"
                             " the subcommand")
    parser.add_argument("--version", action=VersionAction)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("query", parents=[common, fmt], help="run SQL (DuckDB) over the views "
                       "runs and trajectories")
    p.add_argument("sql", help='e.g. "SELECT controller, avg(settling_s) FROM runs GROUP BY 1"')
    p.add_argument("--memory-limit", default="25%", metavar="SIZE",
                   help="most memory the query and its result may take: 25%% of the memory "
                        "(default), 4GB, 512MiB, or none")
    p.add_argument("--timeout", default="300", metavar="SECONDS",
                   help="stop the query after this many seconds (default 300; none: no limit)")
    p.set_defaults(func=cmd_query)

    runs = sub.add_parser("runs", help="list, show, verify or clean up stored runs")
    rsub = runs.add_subparsers(dest="runs_command", required=True, metavar="ACTION")
    p = rsub.add_parser("list", parents=[common, fmt], help="one line per run")
    p.add_argument("--where", metavar="SQL", help="condition on runs, e.g. \"status = 'ok'\"")
    p.add_argument("--limit", type=int, default=50, help="rows to show (0 = all; default 50)")
    p.add_argument("--columns", metavar="A,B,...", help="columns to show")
    p.set_defaults(func=cmd_runs_list)
    p = rsub.add_parser("show", parents=[common, fmt], help="every column of one run")
    p.add_argument("run_id", metavar="RUN_ID", help="a run id or a unique prefix")
    p.set_defaults(func=cmd_runs_show)
    p = rsub.add_parser("verify", parents=[common], help="find incomplete or corrupt runs "
                        "(exit 1 if any)")
    p.add_argument("--deep", action="store_true", help="also decode every row group")
    p.add_argument("--repair", action="store_true", help="move corrupt segments (and bad "
                   "compaction files) into quarantine/, say which runs they held, then verify")
    p.set_defaults(func=cmd_runs_verify)
    p = rsub.add_parser("gc", parents=[common], help="remove leftovers of killed writers, stale "
                        "claims and superseded records")
    p.add_argument("--release-host", metavar="HOST",
                   help="also free the claims held under this host name that are not beating "
                        "(a job killed there), those stamped in the future (clock skew) too")
    p.add_argument("--release-older-than", type=float, metavar="SECONDS",
                   help="also free claims whose last heartbeat is older than this")
    p.set_defaults(func=cmd_runs_gc)

    p = sub.add_parser("compact", parents=[common], help="merge run records into one file "
                       "(fast queries; nhstab-run does this after every sweep)")
    p.set_defaults(func=cmd_compact)

    p = sub.add_parser("report", parents=[common], help="self-contained HTML comparison report "
                       "of stored runs", formatter_class=argparse.RawDescriptionHelpFormatter)
    p.format_help = lambda p=p: _report_help(p)  # the epilog imports reports: only for --help
    p.add_argument("run_ids", nargs="*", metavar="RUN_ID", help="runs to include")
    p.add_argument("--sweep", metavar="ID", help="the runs of a sweep (its manifest)")
    p.add_argument("--where", metavar="SQL", help="condition on runs")
    p.add_argument("--title", help="page title")
    p.add_argument("--options", metavar="JSON", help='report options, e.g. \'{"sweep_threshold":'
                   ' 50}\'')
    p.add_argument("--group-by", metavar="KEY,KEY", help="columns a sweep's runs are grouped"
                   " and compared by (default: the keys the selection varies other than ICs"
                   " and seeds; '' for one group)")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"), help="two selections side by"
                   " side, each a sweep id or an SQL condition on runs")
    p.add_argument("-o", "--output", default="report.html", metavar="FILE",
                   help="HTML file to write (default report.html)")
    p.set_defaults(func=cmd_report)

    for name, module in PLUGIN_COMMANDS.items():
        importlib.import_module(module).add_parser(sub, [common])
        assert name in sub.choices, f"{module}.add_parser did not add {name!r}"
    return parser


def _report_help(parser: argparse.ArgumentParser) -> str:
    """``nhstab report --help`` ending with an example, the --options keys, the exit codes."""
    import dataclasses
    import textwrap

    from reports.sweep_report import ReportOptions

    keys = ", ".join(f.name for f in dataclasses.fields(ReportOptions))
    parser.epilog = "\n\n".join([
        f"examples:\n  {PROG} report --sweep ID --group-by controller -o sweep.html\n"
        f"  {PROG} report --compare ID_A ID_B --options '{{\"roa_axes\": [\"ic_x\","
        ' "ic_theta"]}\'',
        textwrap.fill(f"--options keys (a JSON object; docs/reports.md): {keys}", 88),
        textwrap.fill("exit codes: 0 written, 2 bad input (an empty selection, an unknown"
                      " option, key or column), 130 interrupted.", 88)])
    return argparse.ArgumentParser.format_help(parser)


def _stdout_closed() -> None:
    """The reader of stdout went away: what is left goes to /dev/null, so that the exit code is
    the command's, not the interpreter's failure to flush at exit (120)."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


def main(argv: Sequence[str] | None = None) -> None:
    """Console entry point of ``nhstab``."""
    exit_process(run(argv))


def run(argv: Sequence[str] | None = None) -> int:
    """:func:`main` without ``sys.exit``: the exit code."""
    args = build_parser().parse_args(argv)  # None: sys.argv[1:]
    try:
        return int(args.func(args) or 0)
    except CommandError as exc:
        print(error_line(PROG, str(exc)), file=sys.stderr)
        return 2
    except CommandExit as exc:
        return exc.args[0]
    except BrokenPipeError:  # e.g. `nhstab query ... | head`
        _stdout_closed()
        return 0
    except KeyboardInterrupt:  # queries and reports write nothing into the store
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a store file that cannot be read, a store that cannot be written
        from nhstab.store import fault_message

        line = fault_message(exc)
        if line is None:
            raise
        print(error_line(PROG, line), file=sys.stderr)
        return 1
