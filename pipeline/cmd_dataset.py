"""``handpipe dataset check DS [--repair]``: is the dataset one whole snapshot, and what did interrupted runs leave?"""
from __future__ import annotations

import os
import shlex
from pathlib import Path
from typing import Any, Optional

import typer

from . import io, options, runner, snapshot, ui
from .errors import HandpipeError

dataset_app = typer.Typer(rich_markup_mode=None, help="Inspect and repair datasets: snapshots, leftovers of interrupted runs, the writer lock.",
                          no_args_is_help=True)


def writer_command(m: dict[str, Any], rel: str, dataset: Path) -> str | None:
    """The command (as it was run, on ``dataset``, plus --force) of the run that wrote entry ``rel`` of manifest ``m``."""
    rec = m.get("entries", {}).get(rel, {})
    for run in reversed(m.get("runs", [])):
        outs = [o for o in run.get("outputs", {}).values() if o.get("path") == rel]
        if outs and all(o.get("sha256") in (None, rec.get("sha256")) for o in outs) or rel in run.get("extra_files", []):
            argv = list(run.get("argv") or [])
            for i, a in enumerate(argv[:-1]):
                if a in ("--out", "--in"):
                    argv[i + 1] = str(dataset)   # the dataset as it is named now (it may have been copied)
            cmd = shlex.join(["handpipe", *argv]) if argv else run.get("command") or f"the stage {run.get('stage')}"
            return cmd if argv and "--force" in argv else f"{cmd} --force"
    return None


def check_dataset(ds: Path) -> dict[str, list[str]]:
    """Problems of the current snapshot that no repair can fix (missing or damaged table versions), per entry."""
    problems: dict[str, list[str]] = {}
    n = snapshot.current_id(ds)
    if n is None:
        return problems
    m = snapshot.read_manifest(ds, n)
    for rel, rec in sorted(m.get("entries", {}).items()):
        obj = snapshot.meta_dir(ds) / "objects" / rec["object"] / rel
        say = problems.setdefault(rel, []).append
        if not os.path.exists(obj):
            say(f"{ds / rel}: expected table version {rec['object']}, found nothing there")
            continue
        have = snapshot.list_files(obj)
        want = sorted(rec.get("files", {}))
        if want and have != want:
            lost, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
            what = "; ".join(x for x in (f"missing {snapshot._short(lost, 3)}" if lost else "",
                                         f"not committed {snapshot._short(extra, 3)}" if extra else "") if x)
            say(f"{ds / rel}: expected {len(want)} file(s) as committed, found {len(have)} ({what})")
            continue
        if rec.get("kind") == "table" and rec.get("rows") is not None:
            try:
                rows = io.count_rows(obj)
            except Exception as e:  # noqa: BLE001 — a damaged footer: reported, not raised
                bad = getattr(e, "path", None)
                where = f" in {bad.relative_to(obj)}" if bad is not None and bad.is_relative_to(obj) else ""
                say(f"{ds / rel}: expected readable Parquet footers, found a truncated or corrupt file{where}"
                    if bad is not None else f"{ds / rel}: expected readable Parquet footers, found {type(e).__name__}")
                continue
            if rows != rec["rows"]:
                say(f"{ds / rel}: expected {rec['rows']} rows as committed, found {rows}")
    return {rel: msgs for rel, msgs in problems.items() if msgs}


def deep_check(ds: Path, problems: dict[str, list[str]]) -> None:
    """Re-hash every file of the current snapshot (by the algorithm its digest names); adds to ``problems``."""
    m = snapshot.read_manifest(ds)
    for rel, rec in sorted(m.get("entries", {}).items()):
        obj = snapshot.meta_dir(ds) / "objects" / rec["object"] / rel
        if os.path.exists(obj):
            known = rec.get("files", {})
            files = {f: io.digest_like(obj / f if obj.is_dir() else obj, known.get(f)) for f in snapshot.list_files(obj)}
            if snapshot.entry_hash(files) != rec["sha256"]:
                bad = sorted(f for f in files if files[f] != known.get(f))
                what = f" ({len(bad)} file(s) differ, first {bad[0]})" if bad else ""
                problems.setdefault(rel, []).append(f"{ds / rel}: expected content hash {rec['sha256'][:12]}…, found "
                                                    f"{snapshot.entry_hash(files)[:12]}…{what}")


@dataset_app.command("check")
def check_cmd(
    dataset: Path = typer.Argument(..., help="Dataset directory."),
    repair: bool = typer.Option(False, "--repair", help="Remove the leftovers of interrupted runs, restore missing links, "
                                "re-point wrong snapshot links; a damaged current snapshot (lost link or manifest): make "
                                "the newest intact snapshot current (takes the writer lock)."),
    deep: bool = typer.Option(False, "--deep", help="Also re-hash every file of the current snapshot against the manifest."),
    wait: Optional[float] = options.wait(),
) -> None:
    """Check that DATASET reads as one whole snapshot; list (or with --repair remove) what interrupted runs left."""
    if not dataset.is_dir():
        raise HandpipeError(f"{dataset}: expected a dataset directory, found nothing there")
    damage = snapshot.damage(dataset)
    if not snapshot.is_snapshot_dataset(dataset) and damage is None:
        if (dataset / snapshot.MANIFEST).is_file():
            ui.out.print(f"{dataset}: written by an older handpipe (no snapshots yet); the next writing command imports it")
        else:
            raise HandpipeError(f"{dataset}: expected a handpipe dataset (.handpipe/current or manifest.json), found neither")
    if repair:
        with snapshot.writer_lock(dataset, runner.LOCK_WAIT, log=ui.info):
            fixed = snapshot.repair_damage(dataset)   # raises when there is no intact snapshot to go back to
            fixed += runner.prepare_dataset(dataset, ui.info)
        for p, why in fixed:
            ui.info(f"repaired {p}: {why}")
        damage = None
    if damage is not None:
        for p, why in snapshot.leftovers(dataset):
            ui.out.print(f"leftover: {p} ({why})")
        ui.out.print(f"damaged: {damage.problem}")
        raise snapshot.DamagedError(damage.line(dataset))
    left = snapshot.leftovers(dataset)
    links = snapshot.link_problems(dataset)
    problems = check_dataset(dataset)
    if deep and snapshot.is_snapshot_dataset(dataset):
        deep_check(dataset, problems)
    n = snapshot.current_id(dataset)
    m = snapshot.read_manifest(dataset, n) if n is not None else {}
    if n is not None:
        ui.out.print(f"{dataset}: snapshot {n}, {len(m.get('entries', {}))} table(s)/file(s), {len(m.get('runs', []))} run(s)")
    aside = snapshot.meta_dir(dataset) / snapshot.DAMAGED
    for p in sorted(aside.iterdir()) if aside.is_dir() else []:
        ui.out.print(f"note: {p}: a damaged snapshot a repair set aside (the table versions it links are kept; "
                     f"remove it when you no longer need them)")
    for p, why in left:
        ui.out.print(f"leftover: {p} ({why})")
    for link, why, _ in links:
        ui.out.print(f"damaged: {link}: {why} (--repair re-points it)")
    for msgs in problems.values():
        for msg in msgs:
            ui.out.print(f"damaged: {msg}")
    if problems:
        rel, msgs = next(iter(problems.items()))
        cmd = writer_command(m, rel, dataset)
        fix = (f"re-run the command that wrote it with --force ({cmd})" if cmd else
               "re-run the command that wrote it with --force")
        raise HandpipeError(f"{dataset}: {len(problems)} committed table(s) damaged (first: {msgs[0]}); --repair cannot "
                            f"restore committed data: {fix}")
    if links:
        raise HandpipeError(f"{dataset}: {len(links)} snapshot link(s) point elsewhere than the manifest says (first: "
                            f"{links[0][0]}); run 'handpipe dataset check {dataset} --repair' (re-points them)")
    if left:
        raise HandpipeError(f"{dataset}: {len(left)} leftover(s) of interrupted runs; run 'handpipe dataset check {dataset} --repair'")
    ui.out.print(f"{dataset}: ok")
