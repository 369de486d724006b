"""The shared helpers: chunked batching and atomic writes."""

import numpy as np
import pytest

from effgrot_jax.batching import map_in_chunks
from effgrot_jax.files import remove_stale_temporaries, write_atomic, write_text_atomic


def test_map_in_chunks_matches_one_call_and_sees_one_shape():
    x = np.arange(23 * 2, dtype=np.float32).reshape(23, 2)
    shapes = []

    def fn(chunk):
        shapes.append(chunk.shape)
        return chunk * 2.0, chunk.sum(axis=1)

    doubled, sums = map_in_chunks(fn, x, chunk_size=10)
    np.testing.assert_array_equal(doubled, x * 2.0)
    np.testing.assert_array_equal(sums, x.sum(axis=1))
    assert shapes == [(10, 2)] * 3  # the last chunk (3 rows) padded to 10
    shapes.clear()
    np.testing.assert_array_equal(map_in_chunks(lambda c: fn(c)[0], x, chunk_size=10, pad=False), x * 2.0)
    assert shapes == [(10, 2), (10, 2), (3, 2)]
    shapes.clear()
    map_in_chunks(fn, x[:4], chunk_size=10)
    assert shapes == [(4, 2)]  # never padded beyond the input
    with pytest.raises(ValueError, match="chunk_size"):
        map_in_chunks(fn, x, chunk_size=0)
    with pytest.raises(ValueError, match="empty"):
        map_in_chunks(fn, x[:0], chunk_size=4)


def test_write_atomic_replaces_whole_files_and_cleans_up_on_failure(tmp_path):
    path = tmp_path / "out.json"
    write_text_atomic(path, "first")
    write_text_atomic(path, "second")
    assert path.read_text() == "second"

    def fails(tmp):
        tmp.write_text("partial")
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError, match="killed"):
        write_atomic(path, fails)
    assert path.read_text() == "second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_write_atomic_gives_the_permissions_of_a_plain_write(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    atomic = write_text_atomic(tmp_path / "atomic.txt", "x")
    assert atomic.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777


def test_remove_stale_temporaries_removes_only_the_files_own_leftovers(tmp_path):
    path = write_text_atomic(tmp_path / "manifest.json", "{}")
    names = []

    def interrupted(tmp):
        names.append(tmp.name)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_atomic(path, interrupted)
    (tmp_path / names[0]).write_text("partial")  # what SIGKILL leaves: no cleanup ran
    others = [".manifest.json.notes", names[0].replace("manifest", "other")]  # not this file's temporaries
    for name in others:
        (tmp_path / name).write_text("kept")
    remove_stale_temporaries(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*others, "manifest.json"])
