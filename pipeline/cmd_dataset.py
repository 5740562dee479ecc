"""``handpipe dataset check DS [--repair]``: is the dataset one whole snapshot, and what did interrupted runs leave?"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from . import io, options, runner, snapshot, ui
from .errors import HandpipeError

dataset_app = typer.Typer(rich_markup_mode=None, help="Inspect and repair datasets: snapshots, leftovers of interrupted runs, the writer lock.",
                          no_args_is_help=True)


def check_dataset(ds: Path) -> list[str]:
    """Problems of the current snapshot that no repair can fix (missing or damaged table versions)."""
    problems = []
    n = snapshot.current_id(ds)
    if n is None:
        return problems
    m = snapshot.read_manifest(ds, n)
    for rel, rec in sorted(m.get("entries", {}).items()):
        obj = snapshot.meta_dir(ds) / "objects" / rec["object"] / rel
        if not os.path.exists(obj):
            problems.append(f"{ds / rel}: expected table version {rec['object']}, found nothing there")
            continue
        have = snapshot.list_files(obj)
        want = sorted(rec.get("files", {}))
        if want and have != want:
            problems.append(f"{ds / rel}: expected {len(want)} file(s) as committed, found {len(have)}")
            continue
        if rec.get("kind") == "table" and rec.get("rows") is not None:
            try:
                rows = io.count_rows(obj)
            except Exception as e:  # noqa: BLE001 — a damaged footer: reported, not raised
                bad = getattr(e, "path", None)
                where = f" in {bad.relative_to(obj)}" if bad is not None and bad.is_relative_to(obj) else ""
                problems.append(f"{ds / rel}: expected readable Parquet footers, found a truncated or corrupt file{where}"
                                if bad is not None else f"{ds / rel}: expected readable Parquet footers, found {type(e).__name__}")
                continue
            if rows != rec["rows"]:
                problems.append(f"{ds / rel}: expected {rec['rows']} rows as committed, found {rows}")
    return problems


@dataset_app.command("check")
def check_cmd(
    dataset: Path = typer.Argument(..., help="Dataset directory."),
    repair: bool = typer.Option(False, "--repair", help="Remove the leftovers of interrupted runs and restore missing links "
                                "(takes the writer lock)."),
    deep: bool = typer.Option(False, "--deep", help="Also re-hash every file of the current snapshot against the manifest."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Check that DATASET reads as one whole snapshot; list (or with --repair remove) what interrupted runs left."""
    if not dataset.is_dir():
        raise HandpipeError(f"{dataset}: expected a dataset directory, found nothing there")
    if not snapshot.is_snapshot_dataset(dataset):
        if (dataset / snapshot.MANIFEST).is_file():
            ui.out.print(f"{dataset}: written by an older handpipe (no snapshots yet); the next writing command imports it")
        else:
            raise HandpipeError(f"{dataset}: expected a handpipe dataset (.handpipe/current or manifest.json), found neither")
    if repair:
        with snapshot.writer_lock(dataset, runner.LOCK_WAIT, log=ui.info):
            fixed = runner.prepare_dataset(dataset, ui.info)
        for p, why in fixed:
            ui.info(f"repaired {p}: {why}")
    left = snapshot.leftovers(dataset)
    problems = check_dataset(dataset)
    if deep and snapshot.is_snapshot_dataset(dataset):
        m = snapshot.read_manifest(dataset)
        for rel, rec in sorted(m.get("entries", {}).items()):
            obj = snapshot.meta_dir(dataset) / "objects" / rec["object"] / rel
            if os.path.exists(obj):
                known = rec.get("files", {})
                files = {f: io.digest_like(obj / f if obj.is_dir() else obj, known.get(f)) for f in snapshot.list_files(obj)}
                if snapshot.entry_hash(files) != rec["sha256"]:
                    bad = sorted(f for f in files if files[f] != known.get(f))
                    what = f" ({len(bad)} file(s) differ, first {bad[0]})" if bad else ""
                    problems.append(f"{dataset / rel}: expected content hash {rec['sha256'][:12]}…, found "
                                    f"{snapshot.entry_hash(files)[:12]}…{what}")
    n = snapshot.current_id(dataset)
    if n is not None:
        m = snapshot.read_manifest(dataset, n)
        ui.out.print(f"{dataset}: snapshot {n}, {len(m.get('entries', {}))} table(s)/file(s), {len(m.get('runs', []))} run(s)")
    for p, why in left:
        ui.out.print(f"leftover: {p} ({why})")
    for msg in problems:
        ui.out.print(f"damaged: {msg}")
    if problems:
        raise HandpipeError(f"{dataset}: {len(problems)} committed table(s) damaged (first: {problems[0]})")
    if left:
        raise HandpipeError(f"{dataset}: {len(left)} leftover(s) of interrupted runs; run 'handpipe dataset check {dataset} --repair'")
    ui.out.print(f"{dataset}: ok")
