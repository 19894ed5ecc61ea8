"""Batch registration in process and on a local Dask cluster: the same results, in input order."""
import json

import numpy as np
import pytest

from sitelens.cli import main
from sitelens.errors import InputError
from sitelens.io.telemetry import read_telemetry
from sitelens.register.batch import register_batch
from sitelens.register.scene import scene_site


@pytest.fixture(scope="module")
def flight(small_scene):
    scene_site(small_scene)
    sc = json.loads((small_scene / "scene.json").read_text())
    frames = [str(small_scene / f) for f in sc["frames"][:8]]
    tel = read_telemetry(small_scene / "flight.srt")
    return small_scene / "site", frames, [tel.for_frame(i, sc["fps"]) for i in range(len(frames))]


def test_dask_gives_the_in_process_results_in_input_order(flight, tmp_path):
    site, frames, recs = flight
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"\xff\xd8 not a jpeg")
    frames = frames[:3] + [str(bad)] + frames[3:]
    recs = recs[:3] + [None] + recs[3:]
    a = register_batch(site, frames, method="auto", telemetry=recs, progress=False)
    b = register_batch(site, frames, method="auto", telemetry=recs, scheduler="local", workers=2, chunk=2,
                       progress=False)
    assert b.workers == 2 and a.workers == 1
    assert [d["frame"] for d in a.results] == frames == [d["frame"] for d in b.results]
    assert len(a.unreadable) == len(b.unreadable) == 1 and "broken.jpg" in b.unreadable[0]
    assert not a.results[3]["ok"] and a.results[3]["status"] == "unreadable"
    assert sum(d["ok"] for d in b.results) >= 6
    for x, y in zip(a.results, b.results):
        assert x["ok"] == y["ok"] and x["method"] == y["method"]
        if x["ok"]:   # the same frame gives the same homography on any worker
            Hx, Hy = np.array(x["H_drawing_from_frame"]), np.array(y["H_drawing_from_frame"])
            assert np.allclose(Hx / Hx[2, 2], Hy / Hy[2, 2], atol=1e-6)


def test_bad_arguments(flight):
    site, frames, recs = flight
    with pytest.raises(InputError, match="does not exist"):
        register_batch(site, frames + ["/nonexistent/frame.jpg"], progress=False)
    with pytest.raises(InputError, match="records for"):
        register_batch(site, frames, telemetry=recs[:2], progress=False)
    with pytest.raises(InputError, match="no Dask scheduler"):
        register_batch(site, frames[:1], scheduler="tcp://127.0.0.1:9", progress=False)


def test_cli_scheduler_local(flight, tmp_path, capsys):
    site, frames, _ = flight
    out = tmp_path / "res.jsonl"
    assert main(["register", str(site), *frames[:4], "--method", "fiducial", "--scheduler", "local",
                 "--workers", "2", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "2 workers" in err and "frames registered" in err
    assert [json.loads(line)["frame"] for line in out.read_text().splitlines()] == frames[:4]
    capsys.readouterr()
    assert main(["register", str(site), frames[0], "--scheduler", "local", "--workers", "0"]) == 2
    assert "--workers: must be at least 1, got 0" in capsys.readouterr().err
    # without --scheduler local, --workers had no effect and was passed over, unsaid
    assert main(["register", str(site), frames[0], "--workers", "2"]) == 2
    assert "--workers: only with --scheduler local" in capsys.readouterr().err


def test_relative_frame_paths_are_read_from_any_working_folder(flight, tmp_path, monkeypatch):
    """A worker started elsewhere (a remote Dask worker) has another working folder: frames given
    relative to the client's were not found there. Their names in the results stay as given."""
    import os

    from sitelens.register import batch

    site, frames, recs = flight
    root = os.path.dirname(frames[0])
    monkeypatch.chdir(root)
    rel = [os.path.basename(f) for f in frames[:2]]
    elsewhere = tmp_path / "worker-cwd"
    elsewhere.mkdir()
    real = batch.register_chunk

    def on_a_worker_elsewhere(*a, **k):
        os.chdir(elsewhere)
        try:
            return real(*a, **k)
        finally:
            os.chdir(root)

    monkeypatch.setattr(batch, "register_chunk", on_a_worker_elsewhere)
    r = register_batch(site, rel, method="fiducial", progress=False)
    assert not r.unreadable and [d["frame"] for d in r.results] == rel


@pytest.mark.parametrize("address", ["bogus://x", "Local", "http://127.0.0.1:8786"])
def test_a_scheduler_that_is_no_address_is_one_line(flight, address, capsys):
    """distributed raises ValueError for these ("unknown address scheme", "missing port
    number"): it escaped as a traceback with exit 1."""
    site, frames, _ = flight
    assert main(["register", str(site), frames[0], "--method", "fiducial", "--scheduler", address]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"sitelens: error: --scheduler: \"local\" or a Dask scheduler address"), err
    assert repr(address) in err[0]


def test_cli_draws_the_footprints_on_the_drawing(flight, tmp_path, capsys):
    """--footprints: the drawing with each registered frame's footprint, coloured by method (the
    picture was only made by the demo); a bad name is refused before any work."""
    import cv2

    from sitelens.register.footprints import METHOD_COLOURS
    from sitelens.site import Site

    site, frames, _ = flight
    pic = tmp_path / "fp.png"
    assert main(["register", str(site), *frames[:3], "--method", "fiducial", "--footprints", str(pic)]) == 0
    drawing = Site.open(site).drawing()
    img = cv2.imread(str(pic))
    assert img is not None and img.shape[:2] == drawing.shape[:2]
    green = np.all(np.abs(img.astype(int) - METHOD_COLOURS["fiducial"]) < 40, axis=2).sum()
    assert green > 200, green                     # the fiducial footprints' outlines
    assert not list(tmp_path.glob("*.tmp*"))
    for bad, says in ((tmp_path / "fp.gif", "give a file name ending .png"), (tmp_path, "a folder"),
                      (tmp_path / "no" / "fp.png", "does not exist"), (site / "drawing.png", "lies in the site folder")):
        capsys.readouterr()
        assert main(["register", str(site), frames[0], "--footprints", str(bad)]) == 2
        assert says in capsys.readouterr().err


def test_a_worker_loads_the_site_again_once_it_has_changed(flight, tmp_path):
    """A long-running `dask worker` kept the site of its first task: references added since were
    never used (9/16 frames registered, 8 m off, where the site as it is gave 16/16)."""
    import shutil

    from sitelens.register import batch

    site = tmp_path / "site"
    shutil.copytree(flight[0], site)
    s1 = batch.site_stamp(str(site), None)
    r1 = batch._registrar(str(site), "fiducial", None, s1)
    assert batch._registrar(str(site), "fiducial", None, s1) is r1         # the same site: kept
    (site / "references" / "ref_new.jpg").write_bytes(b"x")      # `reference add`: a new entry, a new store
    s2 = batch.site_stamp(str(site), None)
    assert s2 != s1
    (site / "references" / "ref_new.jpg").unlink()
    assert batch._registrar(str(site), "fiducial", None, batch.site_stamp(str(site), None)) is not r1


@pytest.mark.parametrize("reply", [b"HTTP/1.1 400 Bad Request\r\n\r\n", None])
def test_a_port_where_no_dask_scheduler_listens_is_one_line(flight, reply, monkeypatch):
    """The dashboard's port, or a silent service: a traceback ("Unable to allocate 3.01 EiB")
    or no end at all; now one line within the deadline."""
    import socket
    import threading
    import time

    from sitelens.register import batch

    monkeypatch.setattr(batch, "CONNECT_S", 1.0)
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    held = []

    def serve():
        while True:
            try:
                c, _ = srv.accept()
            except OSError:
                return
            held.append(c)
            if reply:
                c.sendall(reply)
                c.close()

    threading.Thread(target=serve, daemon=True).start()
    site, frames, _ = flight
    t0 = time.perf_counter()
    try:
        with pytest.raises(InputError, match=r"--scheduler: tcp://127.0.0.1:\d+ (does not answer as a Dask scheduler|"
                                             r"accepts a connection but does not answer)|no Dask scheduler answers"):
            register_batch(site, frames[:1], scheduler=f"tcp://127.0.0.1:{srv.getsockname()[1]}", progress=False)
    finally:
        srv.close()
        for c in held:
            c.close()
    assert time.perf_counter() - t0 < 25


def test_a_scheduler_without_workers_is_one_line(flight, monkeypatch):
    """Tasks given to a scheduler without workers were waited on for ever, without a word."""
    from dask.distributed import LocalCluster

    from sitelens.register import batch

    monkeypatch.setattr(batch, "WORKERS_S", 1.0)
    site, frames, _ = flight
    with LocalCluster(n_workers=0, processes=False, protocol="tcp", host="127.0.0.1", dashboard_address=None) as cluster:
        with pytest.raises(InputError, match=r"has no workers \(none joined within 1 s"):
            register_batch(site, frames[:1], scheduler=cluster.scheduler_address, progress=False)
