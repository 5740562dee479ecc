"""Dataset snapshots: a command's tables become visible all at once (one atomic rename) or not at all.

Layout of a dataset ``DS`` (docs/datasets.md)::

    DS/glove            -> .handpipe/current/glove          (stable links, created once per table)
    DS/manifest.json    -> .handpipe/current/manifest.json
    DS/.handpipe/current -> snapshots/00000007              (THE commit point: replaced by one rename)
    DS/.handpipe/snapshots/00000007/manifest.json           (this snapshot's manifest: runs + entries)
    DS/.handpipe/snapshots/00000007/glove -> ../../objects/<oid>/glove
    DS/.handpipe/objects/<oid>/glove/subject=S01/...        (immutable table versions)
    DS/.handpipe/staging/<run id>/                          (a running command's work area)
    DS/.handpipe/lock                                       (the writer lock: flock + holder as JSON)

Readers (``pin``) resolve ``current`` once and hold a shared ``flock`` on that snapshot's manifest, so a
later commit's clean-up keeps what they read.  Every writer holds the dataset lock (``writer_lock``),
first removes the leftovers of killed runs (``recover``), and commits through ``commit``, which passes
numbered commit points (``HANDPIPE_FAULT=kill:N`` / ``oserror:N`` makes tests die or fail there).
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import signal
import sys
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from .errors import HandpipeError
from .io import part_digest_file  # the one file digest (io imports this module only inside functions)

META = ".handpipe"
MANIFEST = "manifest.json"
CURRENT = "current"
LEGACY_TMP = ".handpipe-tmp"
DAMAGED = "damaged"            # .handpipe/damaged/<n>: damaged snapshots a repair set aside (their table versions stay)
FIRST_COMMIT = "first-commit"  # marker: the dataset's first commit is under way (no current link yet is no damage)
FAULT_ENV = "HANDPIPE_FAULT"
# commit points, in order (tests kill at each; docs/datasets.md lists them)
POINTS = {
    1: "outputs written to the staging area",
    2: "staged tables checked and merged (object complete)",
    3: "object moved into .handpipe/objects",
    4: "new snapshot directory written",
    5: "dataset links created",
    6: "current switched to the new snapshot (committed)",
    7: "old snapshots and objects removed",
}


class LockedError(HandpipeError):
    """Another writer holds the dataset lock."""


class DamagedError(HandpipeError):
    """The snapshot structure is damaged (the current link or a manifest lost or corrupt): nothing reads or writes it."""

    store_paths = True   # its message names .handpipe/snapshots/… as they are (errors.cli_message)


# ---------------------------------------------------------------------------------------------- faults
def fault_point(n: int) -> None:
    """Test hook: ``HANDPIPE_FAULT=kill:N`` SIGKILLs this process at commit point N, ``oserror:N`` raises ENOSPC."""
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    kind, _, at = spec.partition(":")
    if at != str(n):
        return
    if kind == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    elif kind == "oserror":
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), f"<fault injected at commit point {n}>")
    elif kind == "sleep":
        time.sleep(float(os.environ.get("HANDPIPE_FAULT_SLEEP", "5")))


# ---------------------------------------------------------------------------------------------- paths
def meta_dir(dataset: Path) -> Path:
    return Path(dataset) / META


def is_snapshot_dataset(dataset: Path) -> bool:
    return os.path.islink(meta_dir(dataset) / CURRENT)


def current_id(dataset: Path) -> int | None:
    try:
        target = os.readlink(meta_dir(dataset) / CURRENT)
    except OSError:
        return None
    name = Path(target).name
    return int(name) if name.isdigit() else None


def snapshot_dir(dataset: Path, n: int) -> Path:
    return meta_dir(dataset) / "snapshots" / f"{n:08d}"


def find_dataset(path: Path) -> tuple[Path, str] | None:
    """(dataset root, path relative to it) when ``path`` lies in a snapshot dataset, else None."""
    path = Path(os.path.abspath(path))
    for root in path.parents:
        if os.path.islink(root / META / CURRENT) or (os.path.isdir(root / META) and damage(root) is not None):
            rel = path.relative_to(root).as_posix()
            if rel.split("/")[0] == META:
                return None
            return root, rel
    return None


def _rel_link(link: Path, target: Path) -> str:
    return os.path.relpath(target, link.parent)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _rm(p: Path) -> None:
    if os.path.islink(p) or p.is_file():
        p.unlink(missing_ok=True)
    elif p.is_dir():
        shutil.rmtree(p, ignore_errors=True)


# ---------------------------------------------------------------------------------------------- manifest
def read_manifest(dataset: Path, n: int | None = None) -> dict[str, Any]:
    dataset = Path(dataset)
    if n is None:
        n = current_id(dataset)
    p = snapshot_dir(dataset, n) / MANIFEST if n is not None else dataset / MANIFEST
    if not p.exists():
        if n is not None:
            # a snapshot without its manifest is a damaged snapshot, not an empty one
            raise DamagedError(_damage_line(dataset, n, manifest_problem(dataset, n) or f"{p}: expected a manifest"))
        return {"handpipe_manifest": 1, "runs": [], "entries": {}}
    try:
        m = json.loads(p.read_text())
        if not isinstance(m, dict):
            raise json.JSONDecodeError("not a JSON object", "", 0)
    except json.JSONDecodeError as e:
        what = f"{p}:{e.lineno}: expected a JSON manifest, found invalid JSON ({e.msg})"
        raise DamagedError(_damage_line(dataset, n, what) if n is not None else
                           f"{what}; restore it from a copy of the dataset") from e
    m.setdefault("runs", [])
    m.setdefault("entries", {})
    return m


# ---------------------------------------------------------------------------------------------- damage
def snapshot_numbers(dataset: Path) -> list[int]:
    d = meta_dir(dataset) / "snapshots"
    return sorted(int(x.name) for x in d.iterdir() if x.name.isdigit()) if d.is_dir() else []


def manifest_problem(dataset: Path, n: int) -> str | None:
    """Why snapshot ``n``'s manifest cannot be read (one 'expected …, found …' phrase), or None."""
    d = snapshot_dir(dataset, n)
    p = d / MANIFEST
    if not d.is_dir():
        return f"{d}: expected snapshot {n}, found nothing there"
    if not p.is_file():
        return f"{p}: expected the manifest of snapshot {n}, found nothing there"
    try:
        m = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        return f"{p}:{e.lineno}: expected a JSON manifest, found invalid JSON ({e.msg}; truncated?)"
    except (OSError, UnicodeDecodeError) as e:
        return f"{p}: expected a readable manifest, found {getattr(e, 'strerror', None) or type(e).__name__}"
    if not isinstance(m, dict) or not isinstance(m.get("entries", {}), dict):
        return f"{p}: expected a JSON object with 'entries', found a {type(m).__name__}"
    return None


def _intact(dataset: Path, n: int) -> bool:
    """Snapshot ``n``'s manifest reads and every table version it names exists."""
    if manifest_problem(dataset, n) is not None:
        return False
    m = json.loads((snapshot_dir(dataset, n) / MANIFEST).read_text())
    objects = meta_dir(dataset) / "objects"
    return all(isinstance(r, dict) and os.path.lexists(objects / str(r.get("object")) / rel)
               for rel, r in m.get("entries", {}).items())


def _linked_objects(d: Path, objects: Path) -> dict[str, str]:
    """Links under ``d`` that point into ``objects``: {path relative to d: object id}."""
    out = {}
    if not d.is_dir():
        return out
    for dirpath, dirnames, filenames in os.walk(d):
        for name in dirnames + filenames:
            link = Path(dirpath) / name
            if os.path.islink(link):
                target = Path(os.path.normpath(link.parent / os.readlink(link)))
                if target.is_relative_to(objects) and target != objects:
                    out[link.relative_to(d).as_posix()] = target.relative_to(objects).parts[0]
    return out


@dataclass
class Damage:
    """The current snapshot cannot be read: ``problem`` says why; the repair makes ``target`` current and sets
    the damaged snapshot ``damaged`` aside (kept, with every table version it links)."""
    problem: str
    damaged: int | None
    target: int | None
    plan: str

    def line(self, dataset: Path) -> str:
        if self.target is None:
            return (f"{self.problem}; cannot be repaired automatically: no intact snapshot to go back to "
                    f"(restore {meta_dir(dataset)} from a copy of the dataset, or re-run the commands into a new dataset)")
        return f"{self.problem}; run 'handpipe dataset check {dataset} --repair' to {self.plan}"


def _short(rels: list[str], k: int = 4) -> str:
    return ", ".join(rels[:k]) + (f" and {len(rels) - k} more" if len(rels) > k else "")


def _rollback_plan(dataset: Path, n: int, t: int, done: bool = False) -> str:
    md = meta_dir(dataset)
    exists = os.path.isdir(snapshot_dir(dataset, n))
    old = _linked_objects(snapshot_dir(dataset, n), md / "objects")
    new = {rel: r["object"] for rel, r in read_manifest(dataset, t).get("entries", {}).items()}
    back = sorted(r for r in old if r in new and new[r] != old[r])
    gone = sorted(r for r in old if r not in new)
    runs = f"the run(s) of snapshot {n}" if n == t + 1 else f"the runs of snapshots {t + 1}-{n}"
    text = (f"{'made' if done else 'make'} snapshot {t} current (the newest intact one): {runs} "
            f"{'left' if done else 'leave'} the history")
    if back:
        text += f", {len(back)} table(s) {'rolled' if done else 'roll'} back to their version in snapshot {t} ({_short(back)})"
    if gone:
        text += f", {len(gone)} table(s) snapshot {t} does not have {'disappeared' if done else 'disappear'} ({_short(gone)})"
    if not exists:
        text += f" (which tables change is unknown: snapshot {n}'s directory is gone)"
    elif not back and not gone:
        text += ", every table keeps its version"
    if exists:
        text += (f"; snapshot {n} {'was' if done else 'is'} kept aside in {md / DAMAGED} with the table versions it links "
                 f"(re-run the commands of the lost runs, then remove it)")
    return text


def damage(dataset: Path) -> Damage | None:
    """What makes the current snapshot unreadable (its link or manifest lost or corrupt), or None."""
    dataset = Path(dataset)
    md = meta_dir(dataset)
    cur = md / CURRENT
    nums = snapshot_numbers(dataset)
    n = current_id(dataset)
    if n is None:
        if not os.path.lexists(cur):
            if not nums or os.path.lexists(md / FIRST_COMMIT):
                return None   # a new dataset, or its first commit interrupted before the switch (a leftover)
            problem = (f"{cur}: expected the link to the current snapshot, found nothing "
                       f"(snapshot(s) {_short([str(x) for x in nums])} exist)")
        else:
            found = f"a link to {os.readlink(cur)}" if os.path.islink(cur) else "no link"
            problem = f"{cur}: expected a link to snapshots/<number>, found {found}"
        t = next((x for x in reversed(nums) if _intact(dataset, x)), None)
        return Damage(problem, None, t, f"point it at snapshot {t}, the newest intact one" if t else "")
    problem = manifest_problem(dataset, n)
    if problem is None:
        return None
    t = next((x for x in reversed(nums) if x < n and _intact(dataset, x)), None)
    return Damage(problem, n, t, _rollback_plan(dataset, n, t) if t is not None else "")


def _damage_line(dataset: Path, n: int, what: str) -> str:
    d = damage(dataset) if n == current_id(dataset) else None
    return d.line(dataset) if d is not None else f"{what}; restore it from a copy of the dataset"


def repair_damage(dataset: Path) -> list[tuple[Path, str]]:
    """Holding the writer lock: make the newest intact snapshot current when the current one is damaged (its
    link or manifest lost or corrupt).  The damaged snapshot is set aside in ``.handpipe/damaged/`` (its table
    versions stay).  Raises DamagedError when there is no intact snapshot to go back to."""
    dataset = Path(dataset)
    d = damage(dataset)
    if d is None:
        return []
    if d.target is None:
        raise DamagedError(d.line(dataset))
    md = meta_dir(dataset)
    done = []
    what = _rollback_plan(dataset, d.damaged, d.target, done=True) if d.damaged is not None else \
        f"pointed it at snapshot {d.target}, the newest intact one"
    if d.damaged is not None and os.path.isdir(snapshot_dir(dataset, d.damaged)):
        aside = md / DAMAGED / f"{d.damaged:08d}"
        if os.path.lexists(aside):
            aside = aside.with_name(f"{aside.name}-{uuid.uuid4().hex[:6]}")
        aside.parent.mkdir(parents=True, exist_ok=True)
        os.replace(snapshot_dir(dataset, d.damaged), aside)   # same depth: its relative links still resolve
        _fsync_dir(aside.parent)
    cur_tmp = md / f".current.tmp-{uuid.uuid4().hex[:6]}"
    os.symlink(os.path.join("snapshots", f"{d.target:08d}"), cur_tmp)
    os.replace(cur_tmp, md / CURRENT)
    _fsync_dir(md)
    done.append((md / CURRENT, f"{d.problem}: {what}"))
    return done


# ---------------------------------------------------------------------------------------------- pins
@dataclass
class Pin:
    dataset: Path
    snapshot: int
    fd: int
    _entries: dict[str, Any] | None = None

    @property
    def dir(self) -> Path:
        return snapshot_dir(self.dataset, self.snapshot)

    def entries(self) -> dict[str, Any]:
        if self._entries is None:
            self._entries = read_manifest(self.dataset, self.snapshot).get("entries", {})
        return self._entries

    def check_link(self, shown: Path, rel: str) -> None:
        """The snapshot link of entry ``rel`` points at the table version its manifest names (else DamagedError)."""
        rec = self.entries().get(rel)
        if rec is None:
            return
        link = self.dir / rel
        found = os.readlink(link) if os.path.islink(link) else None
        want = _rel_link(link, meta_dir(self.dataset) / "objects" / rec["object"] / rel)
        if found != want:
            raise DamagedError(f"{shown}: expected snapshot {self.snapshot}'s link to point at table version {rec['object']} "
                               f"(as its manifest says), found {('a link to ' + found) if found else 'no link'}; "
                               f"run 'handpipe dataset check {_shown_root(shown, rel)} --repair' (re-points it)")


_PINS: dict[str, Pin] = {}
_SESSION = [0]   # depth of reading sessions (a CLI command, a stage run): pins live as long as the outermost one


@contextmanager
def session() -> Iterator[None]:
    """Within a session every read of a dataset comes from the snapshot pinned at its first read; at the end
    of the outermost session the pins are released (library use outside a session reads ``current``)."""
    _SESSION[0] += 1
    try:
        yield
    finally:
        _SESSION[0] -= 1
        if _SESSION[0] == 0:
            release_all_pins()


def _key(dataset: Path) -> str:
    return os.path.realpath(dataset)


def pin(dataset: Path) -> Pin | None:
    """The snapshot this process reads ``dataset`` at (chosen at the first read, kept until released)."""
    dataset = Path(dataset)
    k = _key(dataset)
    if k in _PINS:
        return _PINS[k]
    for _ in range(100):
        n = current_id(dataset)
        if n is None:
            d = damage(dataset)
            if d is not None:
                raise DamagedError(d.line(dataset))
            return None
        m = snapshot_dir(dataset, n) / MANIFEST
        try:
            fd = os.open(m, os.O_RDONLY | os.O_CLOEXEC)
        except FileNotFoundError:
            if current_id(dataset) == n:   # current did not move: its manifest is missing, not cleaned away
                d = damage(dataset)
                if d is not None:
                    raise DamagedError(d.line(dataset)) from None
            continue  # switched and cleaned between readlink and open: read the new current
        fcntl.flock(fd, fcntl.LOCK_SH)
        if os.path.exists(m):
            _PINS[k] = Pin(Path(k), n, fd)
            return _PINS[k]
        os.close(fd)
    raise HandpipeError(f"{dataset}: could not pin a snapshot (the dataset changed 100 times while opening it)")


def reading_pin(dataset: Path) -> Pin | None:
    """The pin reads go through: the one held, or (inside a session) a new one; None outside a session."""
    return _PINS.get(_key(dataset)) or (pin(dataset) if _SESSION[0] else None)


def held_pin(dataset: Path) -> Pin | None:
    """The pin this process holds on ``dataset`` (None: it has not read it yet)."""
    return _PINS.get(_key(dataset))


def release_pin(dataset: Path) -> None:
    p = _PINS.pop(_key(dataset), None)
    if p is not None:
        os.close(p.fd)


def release_all_pins() -> None:
    for k in list(_PINS):
        os.close(_PINS.pop(k).fd)


def pinned_path(path: Path | str) -> Path:
    """``path`` resolved through the snapshot this process reads (an immutable object path), else unchanged."""
    path = Path(path)
    hit = find_dataset(path)
    if hit is None:
        return path
    root, rel = hit
    p = reading_pin(root)
    if p is None:
        return Path(os.path.realpath(path)) if os.path.lexists(path) else path
    target = p.dir / rel
    if not os.path.lexists(target):
        # not an entry itself: maybe inside one (DS/glove/subject=S01) or not in the snapshot at all
        parts = rel.split("/")
        for i in range(len(parts) - 1, 0, -1):
            base = p.dir.joinpath(*parts[:i])
            if os.path.islink(base):
                p.check_link(root / "/".join(parts[:i]), "/".join(parts[:i]))
                return Path(os.path.realpath(base)).joinpath(*parts[i:])
        if rel in p.entries():
            p.check_link(path, rel)   # an entry whose snapshot link is lost
        return path
    p.check_link(path, rel)
    return Path(os.path.realpath(target))


def _shown_root(shown: Path, rel: str) -> Path:
    """The dataset root as the user typed it, from a path under it and its relative part."""
    out = Path(shown)
    for _ in rel.split("/"):
        out = out.parent
    return out


def _is_pinned_elsewhere(manifest: Path) -> bool:
    try:
        fd = os.open(manifest, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return True
    os.close(fd)
    return False


# ---------------------------------------------------------------------------------------------- lock
_LOCKS: dict[str, list] = {}   # realpath -> [fd, depth]


def _holder_text(lock: Path) -> str:
    try:
        h = json.loads(lock.read_text() or "{}")
    except (OSError, ValueError):
        h = {}
    if not h:
        return "another process"
    return f"pid {h.get('pid')} on {h.get('host')} ({h.get('command')}, since {h.get('since')})"


@contextmanager
def writer_lock(dataset: Path, wait: float = 10.0, log: Callable[[str], None] = lambda s: None) -> Iterator[None]:
    """The dataset's one-writer lock (``flock``: a dead holder's lock is released by the kernel)."""
    dataset = Path(dataset)
    k = _key(dataset) if dataset.exists() else os.path.abspath(dataset)
    if k in _LOCKS:   # re-entrant within one process
        _LOCKS[k][1] += 1
        try:
            yield
        finally:
            _LOCKS[k][1] -= 1
        return
    md = meta_dir(dataset)
    md.mkdir(parents=True, exist_ok=True)
    lock = md / "lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    deadline = time.monotonic() + max(0.0, wait)
    said = False
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() >= deadline:
                os.close(fd)
                raise LockedError(f"{dataset}: expected no other writer, found the dataset locked by {_holder_text(lock)}; "
                                  f"nothing was written (wait for it, or pass --wait SECONDS)") from None
            if not said:
                log(f"{dataset}: waiting up to {wait:g} s for the writer lock held by {_holder_text(lock)}")
                said = True
            time.sleep(0.05)
    info = {"pid": os.getpid(), "host": os.uname().nodename, "command": " ".join(["handpipe", *sys.argv[1:]])[:300],
            "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(info).encode(), 0)
    k = _key(dataset)
    _LOCKS[k] = [fd, 1]
    try:
        yield
    finally:
        _LOCKS.pop(k, None)
        try:
            os.ftruncate(fd, 0)
        except OSError:
            pass
        os.close(fd)


def holds_lock(dataset: Path) -> bool:
    return _key(dataset) in _LOCKS


# ---------------------------------------------------------------------------------------------- hashing


def entry_hash(files: dict[str, str]) -> str:
    """The content hash of a table: sha256 over its files' names and digests (same as ``io.table_fingerprint``)."""
    h = hashlib.sha256()
    for rel in sorted(files):
        h.update(rel.encode())
        h.update(files[rel].encode())
    return h.hexdigest()


def list_files(root: Path) -> list[str]:
    """Data files of an entry (relative posix paths; dot/underscore-prefixed ones are not data)."""
    if root.is_file():
        return [root.name]
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith((".", "_")))
        for f in sorted(filenames):
            if not f.startswith((".", "_")):
                out.append(os.path.relpath(os.path.join(dirpath, f), root).replace(os.sep, "/"))
    return out


# ---------------------------------------------------------------------------------------------- commit
@dataclass
class Entry:
    """One path the commit places: a table (directory or .parquet) or a plain file, already in the staging area."""
    rel: str
    kind: str = "table"        # "table" | "file"
    schema: str | None = None
    rows: int | None = None
    files: dict[str, str] = field(default_factory=dict)   # relative file -> digest (io.part_digest_file)
    sizes: dict[str, int] = field(default_factory=dict)   # relative file -> bytes (the skip check's cheap look)
    hardlinked: list[str] = field(default_factory=list)   # files linked from an older object (hash reused)

    def record(self, oid: str) -> dict[str, Any]:
        return {"object": oid, "kind": self.kind, "schema": self.schema, "rows": self.rows,
                "sha256": entry_hash(self.files), "files": self.files, "sizes": self.sizes}


def new_run_id() -> str:
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + "-" + uuid.uuid4().hex[:8]


def staging_dir(dataset: Path, run_id: str) -> Path:
    return meta_dir(dataset) / "staging" / run_id


def commit(dataset: Path, run_id: str, entries: list[Entry],
           make_manifest: Callable[[dict[str, Any], dict[str, dict[str, Any]]], dict[str, Any]]) -> int:
    """Make the staged ``entries`` (in ``staging_dir(run_id)``) and a new manifest one new snapshot.

    Must be called holding ``writer_lock``.  ``make_manifest(previous manifest, new entry records)``
    returns the new manifest (runs list etc.); ``entries`` are merged over the previous snapshot's.
    Returns the new snapshot number.
    """
    dataset = Path(dataset)
    md = meta_dir(dataset)
    staging = staging_dir(dataset, run_id)
    for e in entries:
        root = staging / e.rel
        todo = [f for f in list_files(root) if f not in e.files]
        for f in todo:
            e.files[f] = part_digest_file(root / f if root.is_dir() else root)
        e.sizes = {f: os.path.getsize(root / f if root.is_dir() else root) for f in e.files}
    fault_point(2)
    obj = md / "objects" / run_id
    obj.parent.mkdir(parents=True, exist_ok=True)
    _fsync_dir(staging)
    os.replace(staging, obj)
    _fsync_dir(obj.parent)
    fault_point(3)

    prev_n = current_id(dataset)
    prev = read_manifest(dataset, prev_n) if prev_n is not None else {"handpipe_manifest": 1, "runs": [], "entries": {}}
    records = {e.rel: e.record(run_id) for e in entries}
    manifest = make_manifest(prev, records)
    all_entries = dict(prev.get("entries", {}))
    all_entries.update(records)
    manifest["entries"] = all_entries
    n = (prev_n or 0) + 1
    manifest["snapshot"] = n
    snap = snapshot_dir(dataset, n)
    tmp = snap.with_name(f".{snap.name}.tmp-{uuid.uuid4().hex[:6]}")
    tmp.mkdir(parents=True)
    first = md / FIRST_COMMIT
    if prev_n is None:   # until `current` exists, a snapshot without it is this commit's, not a lost link (damage)
        first.touch()
        _fsync_dir(md)
    for rel, rec in all_entries.items():
        link = tmp / rel
        link.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(_rel_link(snap / rel, md / "objects" / rec["object"] / rel), link)
    mf = tmp / MANIFEST
    with open(mf, "w") as f:
        f.write(json.dumps(manifest, indent=1, default=str) + "\n")
        f.flush()
        os.fsync(f.fileno())
    _fsync_dir(tmp)
    os.replace(tmp, snap)
    fault_point(4)
    ensure_links(dataset, list(all_entries) + [MANIFEST], create_only=True)
    fault_point(5)
    cur_tmp = md / f".current.tmp-{uuid.uuid4().hex[:6]}"
    os.symlink(os.path.join("snapshots", snap.name), cur_tmp)
    os.replace(cur_tmp, md / CURRENT)   # the commit
    _fsync_dir(md)
    fault_point(6)
    first.unlink(missing_ok=True)
    ensure_links(dataset, list(all_entries) + [MANIFEST])
    return n


def ensure_links(dataset: Path, rels: list[str], create_only: bool = False) -> list[str]:
    """Stable links ``DS/<rel> -> .handpipe/current/<rel>``; returns what it changed."""
    dataset = Path(dataset)
    changed = []
    for rel in rels:
        link = dataset / rel
        want = _rel_link(link, meta_dir(dataset) / CURRENT / rel)
        if os.path.islink(link):
            if os.readlink(link) == want:
                continue
            if create_only and META not in Path(os.readlink(link)).parts:
                continue   # somebody else's link: replaced only after the commit
        elif os.path.lexists(link):
            if create_only:
                continue   # a real file/directory (legacy table): replaced only after the commit, so it is never missing

            # a real file/directory in its place (a legacy table or one written outside handpipe): move it aside
            trash = meta_dir(dataset) / "trash" / uuid.uuid4().hex[:8]
            trash.parent.mkdir(parents=True, exist_ok=True)
            os.replace(link, trash)
        link.parent.mkdir(parents=True, exist_ok=True)
        tmp = link.with_name(f".{link.name}.link-{uuid.uuid4().hex[:6]}")
        os.symlink(want, tmp)
        os.replace(tmp, link)
        changed.append(rel)
    return changed


# ---------------------------------------------------------------------------------------------- recovery
def _dataset_links(dataset: Path) -> list[Path]:
    """Symlinks in the dataset tree (outside .handpipe) that point into .handpipe/current."""
    out = []
    for dirpath, dirnames, filenames in os.walk(dataset):
        d = Path(dirpath)
        if d == Path(dataset):
            dirnames[:] = [x for x in dirnames if x != META]
        for name in list(dirnames) + filenames:
            p = d / name
            if os.path.islink(p):
                if "current" in Path(os.readlink(p)).parts and META in Path(os.readlink(p)).parts:
                    out.append(p)
        dirnames[:] = [x for x in dirnames if not os.path.islink(d / x)]
    return out


def leftovers(dataset: Path) -> list[tuple[Path, str]]:
    """What ``recover`` would remove or fix: (path, why)."""
    dataset = Path(dataset)
    md = meta_dir(dataset)
    out: list[tuple[Path, str]] = []
    for p in sorted((md / "staging").glob("*")) if (md / "staging").is_dir() else []:
        out.append((p, "staging area of an interrupted run"))
    for p in sorted(md.glob(".current.tmp-*")):
        out.append((p, "temporary link of an interrupted commit"))
    if damage(dataset) is not None:
        return out   # which tables and links are in use is unknown: nothing more is a leftover (repair_damage first)
    if os.path.lexists(md / FIRST_COMMIT):
        out.append((md / FIRST_COMMIT, "marker of an interrupted first commit"))
    if (md / "trash").exists():
        out.append((md / "trash", "replaced files"))
    cur = current_id(dataset)
    keep: set[int] = set()
    snaps = sorted((md / "snapshots").iterdir()) if (md / "snapshots").is_dir() else []
    older = []
    for s in snaps:
        if s.name.startswith(".") or not s.name.isdigit():
            out.append((s, "unfinished snapshot of an interrupted run"))
        elif cur is None or int(s.name) > cur:
            out.append((s, "snapshot never committed (interrupted run)"))
        elif int(s.name) == cur:
            keep.add(cur)
        else:
            older.append(s)
    # the snapshot just before current stays for readers that opened it a moment ago; pinned ones stay too
    for s in older:
        if int(s.name) == max(int(x.name) for x in older) or _is_pinned_elsewhere(s / MANIFEST):
            keep.add(int(s.name))
        else:
            out.append((s, "old snapshot no reader uses"))
    used = set(_linked_objects(md / DAMAGED, md / "objects").values())   # snapshots a repair set aside
    for n in keep:
        used |= set(_linked_objects(snapshot_dir(dataset, n), md / "objects").values())
        try:
            used |= {r["object"] for r in read_manifest(dataset, n).get("entries", {}).values()}
        except HandpipeError:
            pass   # its links (above) say what it uses
    for o in sorted((md / "objects").iterdir()) if (md / "objects").is_dir() else []:
        if o.name not in used:
            out.append((o, "table version no snapshot uses"))
    if cur is not None:
        entries = set(read_manifest(dataset, cur).get("entries", {})) | {MANIFEST}
        for link in _dataset_links(dataset):
            rel = link.relative_to(dataset).as_posix()
            if rel not in entries:
                out.append((link, "link to a table the current snapshot does not have"))
        for rel in sorted(entries):
            p = dataset / rel
            if not os.path.islink(p) or os.readlink(p) != _rel_link(p, md / CURRENT / rel):
                out.append((p, "missing dataset link (created again)"))
    # leftovers of the earlier (non-snapshot) writer
    if (dataset / LEGACY_TMP).exists():
        out.append((dataset / LEGACY_TMP, "temporary directory of an older handpipe"))
    # only names handpipe's writers use (a report writing its own .report_html.tmp-* meanwhile is not touched)
    names = _table_names()
    for p in dataset.rglob(".*") if dataset.is_dir() else []:
        if META in p.relative_to(dataset).parts:
            continue
        kind = p.name[1:].split(".")[-1].split("-")[0]
        stem = p.name[1:].rsplit(f".{kind}-", 1)[0] if f".{kind}-" in p.name else None
        if stem is not None and ((kind in ("old", "link")) or (kind == "tmp" and stem in names)):
            out.append((p, "temporary file of an interrupted write"))
    return out


def link_problems(dataset: Path) -> list[tuple[Path, str, str]]:
    """Snapshot links (of current and the older snapshots kept) that do not point at the table version their
    manifest names: (link, 'expected …, found …', the right target).  ``recover`` re-points them."""
    dataset = Path(dataset)
    md = meta_dir(dataset)
    cur = current_id(dataset)
    out = []
    for n in snapshot_numbers(dataset):
        if cur is None or n > cur or manifest_problem(dataset, n) is not None:
            continue
        for rel, rec in sorted(read_manifest(dataset, n).get("entries", {}).items()):
            link = snapshot_dir(dataset, n) / rel
            obj = md / "objects" / rec["object"] / rel
            if not os.path.lexists(obj):
                continue   # a missing table version: check_dataset reports it (no link can fix that)
            want = _rel_link(link, obj)
            found = os.readlink(link) if os.path.islink(link) else None
            if found != want:
                out.append((link, f"expected a link to table version {rec['object']} (as snapshot {n}'s manifest says), "
                                  f"found {('a link to ' + found) if found else 'no link'}", want))
    return out


def _table_names() -> set[str]:
    from . import catalog

    return {Path(ref.path).name for ref in catalog.TABLES.values() if "{" not in Path(ref.path).name} | {MANIFEST}


def recover(dataset: Path) -> list[tuple[Path, str]]:
    """Remove the leftovers of interrupted runs and restore missing links (holding the writer lock)."""
    dataset = Path(dataset)
    d = damage(dataset)
    if d is not None:
        raise DamagedError(f"{d.line(dataset)}; nothing was written")
    repointed = []
    for link, why, want in link_problems(dataset):
        tmp = link.with_name(f".{link.name}.link-{uuid.uuid4().hex[:6]}")
        link.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(want, tmp)
        os.replace(tmp, link)
        repointed.append((link, f"snapshot link re-pointed: {why}"))
    done = leftovers(dataset)
    cur = current_id(dataset)
    relink = []
    for p, why in done:
        if why.startswith("missing dataset link"):
            relink.append(p.relative_to(dataset).as_posix())
        elif why == "old snapshot no reader uses":
            # take the snapshot's pin exclusively while deleting it, so no reader can open it half-deleted
            try:
                fd = os.open(p / MANIFEST, os.O_RDONLY | os.O_CLOEXEC)
            except FileNotFoundError:
                _rm(p)
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                _rm(p)
            except BlockingIOError:
                pass
            finally:
                os.close(fd)
        else:
            _rm(p)
    if cur is not None and relink:
        ensure_links(dataset, relink)
        _rm(meta_dir(dataset) / "trash")   # what the links replaced (a legacy table already in the snapshot)
    return repointed + done


# ---------------------------------------------------------------------------------------------- legacy
def migrate_legacy(dataset: Path, table_rels: list[str]) -> int | None:
    """Turn a dataset written by an older handpipe (real directories + manifest.json) into snapshot 1."""
    dataset = Path(dataset)
    if is_snapshot_dataset(dataset) or not (dataset / MANIFEST).is_file() or os.path.islink(dataset / MANIFEST):
        return None
    old = json.loads((dataset / MANIFEST).read_text() or "{}")
    rels = set()
    for run in old.get("runs", []):
        for o in run.get("outputs", {}).values():
            rels.add(o["path"])
        rels.update(run.get("extra_files", []))
    rels |= {r for r in table_rels if os.path.lexists(dataset / r)}
    rels = sorted(r for r in rels if os.path.exists(dataset / r) and not os.path.islink(dataset / r))
    run_id = "import-" + new_run_id()
    staging = staging_dir(dataset, run_id)
    entries = []
    for rel in rels:
        src, dst = dataset / rel, staging / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst, copy_function=_link_or_copy,
                            ignore=lambda d, names: [n for n in names if n.startswith(".")])
        else:
            _link_or_copy(src, dst)
        entries.append(Entry(rel, "table" if rel.endswith(".parquet") or src.is_dir() else "file"))
    return commit(dataset, run_id, entries, lambda prev, recs: {**old, "entries": {}})


def _link_or_copy(src: str | Path, dst: str | Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)
