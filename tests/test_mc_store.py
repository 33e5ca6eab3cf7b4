"""Chunk store: atomic chunks, resume coverage, identical reads whatever the chunk size."""
import numpy as np
import pytest

from qftjax.errors import QFTInputError
from sims.montecarlo.executors import run_tasks
from sims.montecarlo.store import ChunkStore


def _fn(a, b):
    i = np.arange(a, b)
    return {"idx": i, "x": np.sin(i * 0.1), "v": np.stack([i, 2 * i], -1).astype(float)}


@pytest.mark.parametrize("chunk", [1, 7, 64])
def test_read_is_independent_of_chunk_size(tmp_path, chunk):
    st = ChunkStore(tmp_path / "s", "h")
    for a, b, cols in run_tasks(_fn, st.missing(50, chunk)):
        st.write(a, b, cols)
    out = st.read(50)
    ref = _fn(0, 50)
    for k in ref:
        np.testing.assert_array_equal(out[k], ref[k])


def test_resume_fills_only_gaps(tmp_path):
    st = ChunkStore(tmp_path / "s", "h")
    st.write(0, 10, _fn(0, 10))
    st.write(20, 25, _fn(20, 25))
    assert st.missing(30, 8) == [(10, 18), (18, 20), (25, 30)]
    (tmp_path / "s" / "chunk_000000030_000000040.parquet.tmp").write_text("partial")  # a killed write
    assert ChunkStore(tmp_path / "s", "h").chunks() == [(0, 10), (20, 25)]


def test_other_run_refused(tmp_path):
    ChunkStore(tmp_path / "s", "h1")
    with pytest.raises(QFTInputError, match="same run"):
        ChunkStore(tmp_path / "s", "h2")


def test_unknown_executor():
    with pytest.raises(QFTInputError, match="executor"):
        run_tasks(_fn, [(0, 1)], "dask")


def test_ray_executor_matches_local(tmp_path):
    pytest.importorskip("ray")
    import sys

    import ray
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers can't import tests/
    try:
        got = {a: cols for a, b, cols in run_tasks(_fn, [(0, 5), (5, 9), (9, 12)], "ray", num_cpus=2)}
    finally:
        ray.shutdown()
    for a, b in [(0, 5), (5, 9), (9, 12)]:
        for k, v in _fn(a, b).items():
            np.testing.assert_array_equal(got[a][k], v)
