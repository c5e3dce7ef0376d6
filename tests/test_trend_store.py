"""Trend store: idempotent adds, a writer killed mid-transaction, two writers at once."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from gateway.errors import UsageError
from gateway.trend.store import TrendStore


def recs(n, t0=0.0, value=1.0):
    return [{"t": t0 + i, "kind": "run", "egt_margin_k": value + i} for i in range(n)]


def test_add_is_idempotent_per_source(tmp_path):
    st = TrendStore(tmp_path / "t.sqlite")
    assert st.add("SN1", recs(5), "src-a") == 5
    assert st.add("SN1", recs(5), "src-a") == 0          # the same log again: nothing new
    assert st.add("SN1", recs(3, t0=100.0), "src-b") == 3
    assert st.add("SN2", recs(2), "src-a") == 2          # another unit keeps its own series
    assert len(st.records("SN1")) == 8
    assert [r["t"] for r in st.records("SN1")] == sorted(r["t"] for r in st.records("SN1"))
    assert len(st.records("SN2")) == 2
    assert st.units() == ["SN1", "SN2"]
    assert st.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_bad_unit_and_record(tmp_path):
    st = TrendStore(tmp_path / "t.sqlite")
    with pytest.raises(UsageError):
        st.add("", recs(1), "s")
    with pytest.raises(UsageError):
        st.add("SN 1", recs(1), "s")
    with pytest.raises(UsageError):
        st.add("SN1", [{"kind": "run"}], "s")
    (tmp_path / "junk.sqlite").write_bytes(b"this is not a database" * 100)
    with pytest.raises(UsageError):
        TrendStore(tmp_path / "junk.sqlite")


WRITER = textwrap.dedent("""
    import sys, time
    from gateway.trend.store import TrendStore
    path, unit, prefix, n_batches, batch, slow = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), float(sys.argv[6])
    st = TrendStore(path)
    if slow:
        # one huge transaction, killed in the middle by the test: print when it is under way
        def gen():
            for i in range(batch):
                if i == batch // 2:
                    print("mid", flush=True)
                    time.sleep(slow)
                yield {"t": float(i), "kind": "run", "v": i}
        st.add(unit, gen(), prefix + "-big")
    else:
        for b in range(n_batches):
            st.add(unit, [{"t": float(b * batch + i), "kind": "run", "v": i} for i in range(batch)], f"{prefix}-{b}")
    print("done", flush=True)
""")


def _writer(tmp_path, *args):
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    return subprocess.Popen([sys.executable, str(script), *map(str, args)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": os.getcwd()})


def test_killed_writer_leaves_store_intact(tmp_path):
    path = tmp_path / "t.sqlite"
    st = TrendStore(path)
    assert st.add("SN1", recs(4), "before") == 4
    st.close()
    p = _writer(tmp_path, path, "SN1", "killed", 1, 20000, 30)
    # the generator is consumed inside add(), i.e. inside BEGIN IMMEDIATE ... COMMIT
    assert p.stdout.readline().strip() == "mid"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    st = TrendStore(path)
    assert st.integrity_ok()
    assert len(st.records("SN1")) == 4                       # nothing of the killed transaction
    assert [s for s, _ in st.sources("SN1")] == ["before"]
    assert st.add("SN1", recs(2, t0=50.0), "after") == 2     # and the store takes writes again


def test_two_writers_at_once(tmp_path):
    path = tmp_path / "t.sqlite"
    TrendStore(path).close()
    ps = [_writer(tmp_path, path, "SN1", name, 40, 25, 0) for name in ("a", "b")]
    for p in ps:
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 0 and out.strip() == "done"
    st = TrendStore(path)
    assert st.integrity_ok()
    rows = st.records("SN1")
    assert len(rows) == 2 * 40 * 25
    assert len(st.sources("SN1")) == 80
