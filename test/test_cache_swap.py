"""The window cache swap is crash-safe at every step: a real SIGKILL after each file-system operation.

A forked child process builds a cache over an existing one (``--overwrite``) -- or a first one -- with
:data:`biview_touch_ros.data.cache_swap.FS`'s hook killing it (SIGKILL, no handler runs) after its
k-th operation, for every k. After each kill one complete cache must survive, be found by
:class:`WindowCache` and be put back at ``out`` by the next ``build_cache``, with nothing left beside it.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest
from test_bagio import make_session, session_json, write_session_bag

from biview_touch_ros.data.cache_format import WindowsError, cache_problem
from biview_touch_ros.data.cache_reader import WindowCache
from biview_touch_ros.data.cache_swap import FS
from biview_touch_ros.data.cache_writer import NpyStreamWriter, build_cache
from biview_touch_ros.data.windows_config import load_windows_config

N = 90
OLD_STRIDE, NEW_STRIDE = 10, 5
T = 60
OLD_WINDOWS, NEW_WINDOWS = 1 + (N - T) // OLD_STRIDE, 1 + (N - T) // NEW_STRIDE

def _killed_build(bag: Path, out: Path, kill_at: int, overwrite: bool) -> int:
    """Build ``out`` (stride NEW_STRIDE) in a forked child SIGKILLed after file-system operation ``kill_at``
    (0: after the first block of ``left.npy`` is written); returns the child's pid once it is dead."""
    pid = os.fork()
    if pid == 0:  # the child: never returns to pytest
        try:
            ops: list[str] = []

            def hook(op: str, path: Path) -> None:
                ops.append(op)
                if len(ops) == kill_at:
                    os.kill(os.getpid(), signal.SIGKILL)

            FS.hook = hook
            if kill_at == 0:
                append = NpyStreamWriter.append

                def killing_append(self: NpyStreamWriter, block: np.ndarray) -> None:
                    append(self, block)
                    if self.path.name == "left.npy":
                        os.kill(os.getpid(), signal.SIGKILL)

                NpyStreamWriter.append = killing_append  # type: ignore[method-assign]
            build_cache([bag], out, load_windows_config(stride=NEW_STRIDE), overwrite=overwrite)
        finally:
            os._exit(3)  # not killed: the test sees exit code 3
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, f"child exit status {status}"
    return pid


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_session_bag(tmp_path_factory.mktemp("swapbag") / "bag", make_session(N, seed=5), force=False,
                             pose=False, custom=session_json("swap"))


def _swap_ops(bag: Path, root: Path, overwrite: bool) -> list[str]:
    """The file-system operations of one build (in-process, nothing killed)."""
    out = root / "dry" / "cache"
    out.parent.mkdir()
    if overwrite:
        build_cache([bag], out, load_windows_config(stride=OLD_STRIDE))
    ops: list[str] = []
    FS.hook = lambda op, path: ops.append(f"{op} {path.name}")
    try:
        build_cache([bag], out, load_windows_config(stride=NEW_STRIDE), overwrite=overwrite)
    finally:
        FS.hook = None
    assert len(WindowCache(out)) == NEW_WINDOWS
    return ops


def _leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


@pytest.mark.parametrize("overwrite", [True, False], ids=["overwrite", "first_build"])
def test_a_kill_after_any_swap_operation_keeps_one_complete_cache(bag: Path, tmp_path: Path, overwrite: bool) -> None:
    ops = _swap_ops(bag, tmp_path, overwrite)
    # start, unlink OWNER, write + rename meta.json; [rename out aside]; rename staging; [rmtree meta, rmtree]
    assert len(ops) == (8 if overwrite else 5), ops
    for k in range(len(ops) + 1):  # k = 0: killed while the arrays are written
        out = tmp_path / f"k{k}" / "cache"
        out.parent.mkdir()
        if overwrite:
            build_cache([bag], out, load_windows_config(stride=OLD_STRIDE))
        _killed_build(bag, out, k, overwrite)
        state = f"killed after op {k} ({ops[k - 1] if k else 'writing arrays'}): {_leftovers(out)}"
        # the new cache counts once the old one is moved aside (overwrite), or once it is whole (a first build)
        new_from = ops.index("rename cache") if overwrite else ops.index("rename meta.json.tmp")
        expect = NEW_WINDOWS if k > new_from else (OLD_WINDOWS if overwrite else None)
        if expect is None:  # a first build killed before it finished: no cache, and none is pretended
            with pytest.raises(WindowsError, match="not a window cache"):
                WindowCache(out)
        else:
            c = WindowCache(out)
            assert len(c) == expect and cache_problem(c.found_at) is None, state
            assert (c.found_at == out) == (c.found_note is None), state
            assert np.asarray(c.left).shape == (expect, T, 290)
        # the next run puts the cache back at out (or builds one) and leaves nothing beside it
        stand_in = not out.exists() and expect is not None  # out missing: a complete sibling stands in for it
        logs: list[str] = []
        if expect is None:
            build_cache([bag], out, load_windows_config(stride=OLD_STRIDE), log=logs.append)
            expect = OLD_WINDOWS
        else:
            with pytest.raises(WindowsError, match="exists"):
                build_cache([bag], out, load_windows_config(stride=OLD_STRIDE), log=logs.append)
        assert cache_problem(out) is None, state
        c = WindowCache(out)
        assert len(c) == expect and c.found_at == out and c.found_note is None, state
        assert _leftovers(out) == [], state
        assert any(f"recovered the window cache {out}" in ln for ln in logs) == stand_in, (state, logs)


def test_reader_reads_the_finished_cache_while_out_is_missing(bag: Path, tmp_path: Path) -> None:
    """Between the two renames (out moved aside, the new one not yet in place) both readers and the next run agree."""
    out = tmp_path / "cache"
    build_cache([bag], out, load_windows_config(stride=OLD_STRIDE))
    pid = _killed_build(bag, out, 5, True)
    assert not out.exists() and len(_leftovers(out)) == 2  # the old cache moved aside, the new one staged
    c = WindowCache(out)
    assert len(c) == NEW_WINDOWS and c.found_at.name.startswith(".cache.partial-")
    assert "is missing" in c.found_note and "the next `biview-touch windows" in c.found_note
    meta = build_cache([bag], tmp_path / "other", load_windows_config(stride=OLD_STRIDE))  # another out: untouched
    assert meta["swap_recovered"] == [] and not out.exists()
    logs: list[str] = []
    meta = build_cache([bag], out, load_windows_config(stride=OLD_STRIDE), overwrite=True, log=logs.append)
    (rec,) = meta["swap_recovered"]
    assert rec["cache"] == "new" and rec["pid"] == pid and rec["restored_to"] == str(out)
    assert len(WindowCache(out)) == OLD_WINDOWS and _leftovers(out) == []
