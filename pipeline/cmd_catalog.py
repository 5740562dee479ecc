"""``handpipe catalog`` (the stage/table declaration) and ``handpipe report card`` (what a dataset holds)."""
from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.text import Text

from . import catalog, io, runner, ui
from .errors import HandpipeError


def catalog_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print the declaration as JSON (for scripts and the Makefile)."),
) -> None:
    """List every stage with the tables it reads and writes (paths relative to a dataset)."""
    from rich.table import Table

    if as_json:
        ui.out.print_json(json.dumps({
            "stages": {n: {"command": s.command, "description": s.description,
                           "inputs": {k: v.path for k, v in s.inputs.items()},
                           "outputs": {k: v.path for k, v in s.outputs.items()}} for n, s in catalog.STAGES.items()},
            "tables": {n: {"path": t.path, "schema": t.schema, "description": t.description} for n, t in catalog.TABLES.items()},
        }))
        return
    t = Table(title="handpipe stages")
    for c in ("stage", "command", "reads", "writes"):
        t.add_column(c)
    for n, s in catalog.STAGES.items():
        t.add_row(n, s.command, "\n".join(v.path for v in s.inputs.values()) or "(files)",
                  "\n".join(v.path for v in s.outputs.values()))
    ui.out.print(t)


def dataset_summary(dataset: Path) -> dict:
    """Tables present/missing (with row counts) and the stage runs of the manifest."""
    if not dataset.is_dir():
        raise HandpipeError(f"{dataset}: expected a handpipe dataset directory, found nothing there")
    manifest = runner.load_manifest(dataset)
    present, missing = {}, []
    for ref in catalog.TABLES.values():
        if "{" in ref.path:
            head = ref.path.split("{")[0]
            base = dataset / head
            matches = sorted(p for p in base.glob("*") if not p.name.startswith(".")) if base.is_dir() else []
            tail = ref.path.split("}")[-1]
            found = [p for p in (m for m in matches) if io.table_exists(Path(str(p) + tail) if tail.startswith("/") else p)]
            if found:
                for p in found:
                    tp = Path(str(p) + tail) if tail.startswith("/") else p
                    present[str(tp.relative_to(dataset))] = _rows(tp, dataset)
            else:
                missing.append(ref.path)
        else:
            p = dataset / ref.path
            if io.table_exists(p):
                present[ref.path] = _rows(p, dataset)
            else:
                missing.append(ref.path)
    return {"dataset": str(dataset), "tables": present, "missing": missing, "runs": manifest["runs"]}


def _rows(path: Path, dataset: Path) -> int | str:
    """Row count from the Parquet footers, or 'unreadable: …' for a damaged table."""
    files = [path] if path.is_file() else sorted(path.rglob("*.parquet"))
    try:
        return sum(io.parquet_file(f).metadata.num_rows for f in files)
    except Exception as e:  # a damaged file must not hide the rest of the dataset
        return f"unreadable: {unreadable_reason(path, e, dataset)}"


def unreadable_reason(table: Path, e: BaseException, dataset: Path) -> str:
    """Why a table of a dataset cannot be read, in words (a damaged Parquet file: which, and what to run)."""
    bad = getattr(e, "path", None)
    if bad is not None and not isinstance(e.__cause__ or e.__context__, (PermissionError, FileNotFoundError)) \
            and "truncated or corrupt" in str(e):
        where = f" ({Path(bad).relative_to(table)})" if Path(bad).is_relative_to(table) and Path(bad) != table else ""
        return f"truncated or corrupt Parquet file{where}; run handpipe dataset check {dataset}"
    return f"{type(e).__name__}: {' '.join(str(e).split())[:120]}"


def card_cmd(
    dataset: Path = typer.Option(..., "--in", help="Dataset directory."),
    as_json: bool = typer.Option(False, "--json", help="Print as JSON."),
) -> None:
    """Dataset card: which tables exist (rows), which are missing, and the stage runs recorded in manifest.json."""
    from rich.table import Table

    s = dataset_summary(dataset)
    if as_json:
        ui.out.print_json(json.dumps(s, default=str))
        return
    t = Table(title=f"dataset {dataset}")
    t.add_column("table")
    t.add_column("rows", justify="right")
    for k, v in s["tables"].items():
        t.add_row(k, str(v))
    for k in s["missing"]:
        t.add_row(Text(k, style="dim"), Text("missing", style="dim"))
    ui.out.print(t)
    for r in s["runs"]:
        ui.out.print(f"{r['finished']}  {r['stage']:<14} {r.get('key') or '':<10} {r['timings_s']['total']:8.2f} s  "
                     + ", ".join(f"{n}={o['rows']}" for n, o in r["outputs"].items()))
