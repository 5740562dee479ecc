"""`make test-latest` / `make test-lowest`: the suite against the newest (or oldest) releases the ranges allow.

Run by the interpreter of the throw-away venv that `make test-latest` builds. Prints the packages whose
installed version differs from uv.lock, then runs pytest and lists the tests that fail, so a break in a
new release (the way rerun-sdk 0.46 broke the blueprint) is seen before a user's fresh install meets it.
Exit code: pytest's.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import tomllib
import xml.etree.ElementTree as ET
from importlib import metadata
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def locked_versions() -> dict[str, set[str]]:
    lock = tomllib.loads((REPO / "uv.lock").read_text())
    out: dict[str, set[str]] = {}
    for pkg in lock.get("package", []):
        if "version" in pkg:
            out.setdefault(_norm(pkg["name"]), set()).add(pkg["version"])
    return out


def drift() -> list[tuple[str, str, str]]:
    """(package, locked, installed) for every installed distribution not at its locked version."""
    locked = locked_versions()
    rows = []
    for dist in metadata.distributions():
        name = _norm(dist.metadata["Name"])
        if name == "handpipe":
            continue
        pins = locked.get(name)
        if pins is None:
            rows.append((name, "(not locked)", dist.version))
        elif dist.version not in pins:
            rows.append((name, "/".join(sorted(pins)), dist.version))
    return sorted(rows)


def main() -> int:
    rows = drift()
    print(f"packages not at their uv.lock version ({len(rows)}):")
    for name, old, new in rows:
        print(f"  {name:32s} {old:>16s} -> {new}")
    with tempfile.TemporaryDirectory() as tmp:
        junit = Path(tmp) / "junit.xml"
        env = {**os.environ, "HANDPIPE_TEST_LATEST": "1"}  # skips the test that the versions are the locked ones
        rc = subprocess.call([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={junit}"], cwd=REPO, env=env)
        failed = []
        if junit.exists():
            for case in ET.parse(junit).iter("testcase"):
                if case.find("failure") is not None or case.find("error") is not None:
                    failed.append(f"{case.get('classname')}::{case.get('name')}")
    if failed:
        print(f"\n{len(failed)} test(s) fail with the versions above:")
        for f in failed:
            print(f"  {f}")
    else:
        print("\nthe suite passes with the newest allowed versions" if rc == 0 else f"\npytest exited {rc}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
