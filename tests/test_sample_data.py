"""sample_data/ is exactly what the code generates (the committed files once drifted by 156 files unnoticed)."""
from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.slow  # regenerates the whole sample session: ~30 s of CPU; still runs in CI
def test_sample_data_is_byte_identical_to_a_fresh_run(repo):
    r = subprocess.run([sys.executable, str(repo / "sample_data" / "make_sample_data.py"), "--check"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "identical to a fresh run" in r.stdout
