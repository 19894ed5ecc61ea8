"""register_batch's ``seconds`` is the registration's wall time, not the Dask shutdown's."""
import time

import pytest

import sitelens.register.batch as batch

pytest.importorskip("dask.distributed")


class _Future:
    def __init__(self, value):
        self._value = value

    def result(self):
        return self._value


class _SlowToClose:
    """A stand-in for a Dask client (and cluster) whose shutdown takes a while."""

    def scheduler_info(self):
        return {"workers": {"w0": {}}}

    def run(self, *a, **k):
        return {}

    def wait_for_workers(self, n, timeout=None):
        return None

    def submit(self, fn, site_dir, method, camera, jobs, stamp=(), pure=False):
        return _Future([(j.index, {"frame": j.path, "ok": True}, None) for j in jobs])

    def close(self):
        time.sleep(0.6)


def test_seconds_excludes_client_and_cluster_shutdown(tmp_path, monkeypatch):
    frames = []
    for i in range(3):
        f = tmp_path / f"f{i}.jpg"
        f.write_bytes(b"")
        frames.append(str(f))
    monkeypatch.setattr(batch, "_client", lambda scheduler, workers: (_SlowToClose(), _SlowToClose()))
    monkeypatch.setattr("dask.distributed.as_completed", lambda futures: iter(futures))
    t0 = time.perf_counter()
    res = batch.register_batch(tmp_path, frames, scheduler="local", chunk=2, progress=False)
    assert time.perf_counter() - t0 >= 1.2            # both shutdowns ran
    assert res.seconds < 0.5                          # and are not in the registration's time
    assert [d["frame"] for d in res.results] == frames and res.workers == 1
