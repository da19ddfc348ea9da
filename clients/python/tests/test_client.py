"""The client against a real `heatcorr serve`: the binary named by HEATCORR_BIN, a temporary data
directory, a free loopback port and the repository's shipped models (HEATCORR_MODELS_DIR, else
`models/` of the repository this file is in)."""

import json
import math
import os
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from heatcorr import Client, HeatcorrError

REPO = Path(__file__).resolve().parents[3]
# a correspondence of more vertices (source + target) than this becomes a job (202, polled)
SYNC_BUDGET = 2000


def icosphere(levels):
    """Vertices and triangles of an icosphere (12, 42, 162, 642, 2562 vertices for levels 0-4)."""
    t = (1.0 + 5 ** 0.5) / 2.0
    verts = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
             (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    verts = [tuple(c / math.sqrt(sum(x * x for x in v)) for c in v) for v in verts]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
             (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
             (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    for _ in range(levels):
        mid = {}

        def midpoint(a, b):
            key = (min(a, b), max(a, b))
            if key not in mid:
                p = [(x + y) / 2 for x, y in zip(verts[a], verts[b])]
                n = math.sqrt(sum(x * x for x in p))
                verts.append(tuple(x / n for x in p))
                mid[key] = len(verts) - 1
            return mid[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return verts, faces


def lumpy_off(levels, bend=0.0):
    """An OFF file of a lumpy ellipsoid without mirror symmetries (smooth spheres give features of
    too low rank, symmetric shapes maps with a side swapped), optionally
    bent about the z axis (a near-isometric pose change: the same vertex order)."""
    verts, faces = icosphere(levels)
    out = []
    for x, y, z in verts:
        r = 1.0 + 0.15 * math.sin(4 * x + 1) * math.cos(3 * y + 0.5) + 0.1 * math.sin(5 * z + 0.3 * y)
        x, y, z = x * r * 1.3, y * r, z * r * 0.8
        if bend:
            a = bend * x
            x, y = math.sin(a) / bend if abs(a) > 1e-12 else x, y + (1 - math.cos(a)) / bend
        out.append((x, y, z))
    lines = ["OFF", f"{len(out)} {len(faces)} 0"]
    lines += [f"{x:.7f} {y:.7f} {z:.7f}" for x, y, z in out]
    lines += [f"3 {a} {b} {c}" for a, b, c in faces]
    return ("\n".join(lines) + "\n").encode("ascii")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server():
    binary = os.environ.get("HEATCORR_BIN")
    if not binary:
        pytest.skip("HEATCORR_BIN is not set (the path of a built heatcorr binary)")
    models = os.environ.get("HEATCORR_MODELS_DIR") or str(REPO / "models")
    data = tempfile.mkdtemp(prefix="heatcorr-pyclient-")
    port = free_port()
    log = open(os.path.join(data, "server.log"), "wb")
    env = dict(os.environ, HEATCORR_MODELS_DIR=models)
    proc = subprocess.Popen(
        [binary, "serve", "--addr", f"127.0.0.1:{port}", "--data-dir", os.path.join(data, "d"),
         "--sync-budget-vertices", str(SYNC_BUDGET), "--job-workers", "1"],
        stdout=log, stderr=subprocess.STDOUT, env=env)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                with urllib.request.urlopen(base + "/healthz", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                log.flush()
                raise RuntimeError("heatcorr serve did not start:\n"
                                   + open(os.path.join(data, "server.log")).read())
            time.sleep(0.1)
        yield base, Path(data)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
        shutil.rmtree(data, ignore_errors=True)


@pytest.fixture(scope="module")
def client(server):
    return Client(server[0])


@pytest.fixture(scope="module")
def pair(client, server):
    """Two uploaded meshes of 642 vertices (a lumpy shape and its bent pose), one from a file."""
    path = server[1] / "a.off"
    path.write_bytes(lumpy_off(3))
    a = client.upload(str(path))
    b = client.upload(lumpy_off(3, bend=0.5), format="off")
    return a, b


def test_upload_waits_for_preprocessing_and_is_content_addressed(client, pair, server):
    a, b = pair
    assert a["status"] == "ready" and b["status"] == "ready"
    assert a["vertices"] == 642 and a["faces"] == 1280
    assert a["format"] == "off"
    assert a["id"] != b["id"]
    # the same bytes again: the same mesh
    again = client.upload((server[1] / "a.off").read_bytes(), wait=False)
    assert again["id"] == a["id"]
    assert {m["id"] for m in client.meshes()} >= {a["id"], b["id"]}


def test_correspond_returns_the_map_as_numpy(client, pair, server):
    a, b = pair
    m = client.correspond(a["id"], b["id"], refine="none")
    assert isinstance(m, np.ndarray)
    assert m.dtype == np.uint32 and m.shape == (642,)
    assert int(m.max()) < b["vertices"]
    # the same request as JSON gives the same map: the .npy was decoded right
    req = urllib.request.Request(
        server[0] + "/v1/correspondences",
        data=json.dumps({"source": a["id"], "target": b["id"], "refine": "none"}).encode(),
        headers={"Content-Type": "application/json", "Accept": "application/json"})
    with urllib.request.urlopen(req, timeout=120) as r:
        record = json.loads(r.read())
    assert record["map"] == m.tolist()
    # the bent pose keeps the vertex order: vertices map onto or next to themselves (on the unit
    # sphere the shapes come from, an edge is about 0.1 long; a random map is about 1.3 off)
    sphere = np.asarray(icosphere(3)[0])
    off = np.linalg.norm(sphere[m.astype(np.int64)] - sphere, axis=1)
    assert float(np.mean(m == np.arange(642))) > 0.25
    assert float(np.median(off)) < 0.12, np.median(off)
    assert float(np.mean(off)) < 0.4, np.mean(off)
    # the stored result, as .npy by id, and as JSON
    assert client.correspondence_map(record["id"]).tolist() == record["map"]
    assert client.correspondence(record["id"])["map"] == record["map"]
    # files are uploaded first (content-addressed: the same mesh)
    m2 = client.correspond(str(server[1] / "a.off"), b, refine="none")
    assert m2.tolist() == m.tolist()


def test_a_correspondence_over_the_budget_is_polled_as_a_job(client, pair):
    a, _ = pair
    big = client.upload(lumpy_off(4, bend=0.3))
    assert big["vertices"] + a["vertices"] > SYNC_BUDGET
    m = client.correspond(a["id"], big["id"], refine="none")
    assert m.dtype == np.uint32 and m.shape == (642,)
    assert int(m.max()) < big["vertices"]


def test_errors_raise_with_the_problem_document(client, pair):
    a, _ = pair
    with pytest.raises(HeatcorrError) as e:
        client.correspond(a["id"], "0123456789abcdef0123456789abcdef", refine="none")
    assert e.value.status == 422
    assert e.value.problem["type"] == "urn:heatcorr:problem:validation"
    assert e.value.problem["status"] == 422
    assert "unknown mesh" in e.value.detail
    with pytest.raises(HeatcorrError) as e:
        client.job("no-such-job")
    assert e.value.status == 404 and e.value.type == "urn:heatcorr:problem:not-found"
    with pytest.raises(HeatcorrError) as e:
        client.correspond(a["id"], a["id"], refine="sideways")
    assert e.value.status == 422 and "refine" in e.value.detail
    with pytest.raises(HeatcorrError) as e:
        client.upload(b"not a mesh at all")
    assert e.value.status == 422, e.value
    with pytest.raises(FileNotFoundError):
        client.correspond("missing/a.off", a["id"])


def test_models_train_and_follow_the_events(client, pair):
    a, b = pair
    reg = client.models()
    assert reg["default"] == "default"
    assert "default" in {m["id"] for m in reg["models"]}
    job = client.train([a, b], 3, vertices_per_step=400, seed=1,
                       schedule=[{"from_iteration": 0, "t": 0.1}], name="pyclient")
    assert job["status"] in ("queued", "running")
    events = list(client.events(job["id"]))
    assert events, "no events"
    assert events[-1]["event"] == "end"
    end = events[-1]["data"]
    assert end["status"] == "succeeded", end
    assert end["iteration"] == 3
    assert all(e["event"] == "progress" for e in events[:-1])
    assert client.job(job["id"])["status"] == "succeeded"
    assert end["model"] in {m["id"] for m in client.models()["models"]}
