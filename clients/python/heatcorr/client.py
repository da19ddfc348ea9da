"""The HTTP client: one class, `Client`, over the standard library's urllib."""

from __future__ import annotations

import io
import json
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from typing import Any, Dict, Iterator, Optional, Union

import numpy as np

NPY = "application/x-npy"
JSON = "application/json"
# a map as .npy where the server has one; a job's JSON status while it has none
_MAP_ACCEPT = f"{NPY}, {JSON};q=0.5"

# the content type the server reads each format's upload by (`format_hint` in src/service/engine.rs)
_CONTENT_TYPES = {
    "obj": "model/obj",
    "ply": "model/ply",
    "off": "model/off",
    "glb": "model/gltf-binary",
    "gltf": "model/gltf+json",
}

PathOrBytes = Union[str, "os.PathLike[str]", bytes, bytearray, memoryview]


class HeatcorrError(Exception):
    """An error answer of the service, or a job that ended without a result.

    `status` is the HTTP status (None for a job that failed after it was accepted), `problem` the RFC
    9457 problem document (`type`, `title`, `status`, `detail`, ...) or, for a failed job, the job's
    record.
    """

    def __init__(self, message: str, status: Optional[int] = None, problem: Optional[dict] = None):
        super().__init__(message)
        self.status = status
        self.problem = problem or {}

    @property
    def type(self) -> Optional[str]:
        return self.problem.get("type")

    @property
    def detail(self) -> Optional[str]:
        return self.problem.get("detail")


def _format_of(path: Optional[str], explicit: Optional[str]) -> Optional[str]:
    if explicit is not None:
        f = explicit.lower().lstrip(".")
        if f not in _CONTENT_TYPES:
            raise ValueError(f"format must be one of {sorted(_CONTENT_TYPES)} (got {explicit!r})")
        return f
    if path is not None:
        ext = os.path.splitext(path)[1].lower().lstrip(".")
        if ext in _CONTENT_TYPES:
            return ext
    return None


def _is_mesh_id(value: Any) -> bool:
    """A string that names no existing file is taken as a mesh id, unless it looks like a path (a
    directory separator or a mesh file's extension): then the file is missing."""
    if not isinstance(value, str) or os.path.exists(value):
        return False
    if os.sep in value or "/" in value or _format_of(value, None) is not None:
        raise FileNotFoundError(value)
    return True


class _Response:
    def __init__(self, status: int, headers, body: bytes):
        self.status = status
        self.headers = headers
        self.body = body

    @property
    def content_type(self) -> str:
        return (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()

    def json(self) -> Any:
        return json.loads(self.body.decode("utf-8"))


class Client:
    """A client of one heatcorr service.

    `base_url` is the service's root (`http://127.0.0.1:8080`); `token` a bearer token, sent with
    every request when the service is configured with API tokens; `timeout` the seconds one HTTP
    request may take.
    """

    def __init__(self, base_url: str, token: Optional[str] = None, timeout: float = 120.0):
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.timeout = timeout

    # ---- plumbing ----

    def _url(self, path: str) -> str:
        if path.startswith("http://") or path.startswith("https://"):
            return path
        return self.base_url + path

    def _open(self, method: str, path: str, body: Optional[bytes] = None,
              headers: Optional[Dict[str, str]] = None, timeout: Optional[float] = None):
        h = {"Accept": JSON}
        if self.token:
            h["Authorization"] = f"Bearer {self.token}"
        h.update(headers or {})
        req = urllib.request.Request(self._url(path), data=body, headers=h, method=method)
        try:
            return urllib.request.urlopen(req, timeout=timeout or self.timeout)
        except urllib.error.HTTPError as e:
            raise self._error(e.code, e.headers, e.read(), method, path) from None
        except urllib.error.URLError as e:
            raise HeatcorrError(f"{method} {path}: {e.reason}") from None

    def _request(self, method: str, path: str, body: Optional[bytes] = None,
                 headers: Optional[Dict[str, str]] = None) -> _Response:
        with self._open(method, path, body, headers) as r:
            return _Response(r.status, r.headers, r.read())

    def _json(self, method: str, path: str, payload: Any = None) -> Any:
        body = None if payload is None else json.dumps(payload).encode("utf-8")
        headers = {"Content-Type": JSON} if body is not None else {}
        r = self._request(method, path, body, headers)
        return r.json() if r.body else None

    @staticmethod
    def _error(status: int, headers, body: bytes, method: str, path: str) -> HeatcorrError:
        problem: dict = {}
        try:
            doc = json.loads(body.decode("utf-8"))
            if isinstance(doc, dict):
                problem = doc
        except (ValueError, UnicodeDecodeError):
            pass
        detail = problem.get("detail") or body[:200].decode("utf-8", "replace") or "no detail"
        return HeatcorrError(f"{method} {path}: {status} {detail}", status=status, problem=problem)

    # ---- meshes ----

    def upload(self, mesh: PathOrBytes, format: Optional[str] = None, wait: bool = True,
               wait_timeout: float = 300.0) -> dict:
        """Upload a mesh (a file path, or the file's bytes): its record (`Mesh` in openapi.yaml).

        `format` (obj, ply, off, glb, gltf) is told to the server as the upload's content type;
        without it a path's extension names it, else the server detects it from the content. With
        `wait` (the default) the call returns once preprocessing has ended, and raises
        `HeatcorrError` if it failed.
        """
        path = None
        if isinstance(mesh, (bytes, bytearray, memoryview)):
            data = bytes(mesh)
        else:
            path = os.fspath(mesh)
            with open(path, "rb") as f:
                data = f.read()
        fmt = _format_of(path, format)
        ctype = _CONTENT_TYPES[fmt] if fmt else "application/octet-stream"
        r = self._request("POST", "/v1/meshes", data, {"Content-Type": ctype})
        record = r.json()
        if wait:
            record = self.wait_mesh(record["id"], timeout=wait_timeout)
        return record

    def mesh(self, mesh_id: str) -> dict:
        return self._json("GET", f"/v1/meshes/{urllib.parse.quote(mesh_id)}")

    def meshes(self) -> list:
        return self._json("GET", "/v1/meshes")["meshes"]

    def delete_mesh(self, mesh_id: str) -> None:
        self._request("DELETE", f"/v1/meshes/{urllib.parse.quote(mesh_id)}")

    def wait_mesh(self, mesh_id: str, timeout: float = 300.0, interval: float = 0.1) -> dict:
        """Poll a mesh until its preprocessing has ended: its record; `HeatcorrError` if it failed."""
        deadline = time.monotonic() + timeout
        while True:
            m = self.mesh(mesh_id)
            if m["status"] == "ready":
                return m
            if m["status"] == "failed":
                raise HeatcorrError(f"mesh {mesh_id} failed preprocessing: {m.get('error')}",
                                    problem=m)
            if time.monotonic() > deadline:
                raise HeatcorrError(f"mesh {mesh_id} still {m['status']} after {timeout} s", problem=m)
            time.sleep(interval)

    # ---- correspondences ----

    def _mesh_id(self, mesh: Any) -> str:
        if isinstance(mesh, dict):
            return mesh["id"]
        if _is_mesh_id(mesh):
            return mesh
        return self.upload(mesh)["id"]

    def correspond(self, source: Any, target: Any, model: Optional[str] = None,
                   refine: Optional[str] = None, direction: Optional[str] = None,
                   fmap_orientation: Optional[float] = None, partial_source: Optional[bool] = None,
                   timeout: float = 600.0, interval: float = 0.2) -> np.ndarray:
        """The dense map from `source` to `target` as a 1-D uint32 array: `map[i]` is the target vertex
        matched to source vertex i (in the vertex order of the files as uploaded).

        `source` and `target` are mesh ids, mesh records (dicts from `upload`), file paths or bytes
        (uploaded first, waiting for their preprocessing). The other arguments are those of
        `POST /v1/correspondences` (None: the server's default). A request over the server's
        synchronous budget becomes a job (202), polled here until it ends, for at most `timeout` s.
        """
        payload: Dict[str, Any] = {"source": self._mesh_id(source), "target": self._mesh_id(target)}
        for key, value in (("model", model), ("refine", refine), ("direction", direction),
                           ("fmap_orientation", fmap_orientation),
                           ("partial_source", partial_source)):
            if value is not None:
                payload[key] = value
        r = self._request("POST", "/v1/correspondences", json.dumps(payload).encode("utf-8"),
                          {"Content-Type": JSON, "Accept": _MAP_ACCEPT})
        if r.status == 202:
            location = r.headers.get("Location") or f"/v1/correspondences/{r.json()['id']}"
            return self._poll_map(location, timeout, interval)
        return self._map_of(r, "/v1/correspondences")

    def correspondence(self, correspondence_id: str) -> dict:
        """The stored result (`Correspondence`: map, confidence, timings...) or a job's status."""
        return self._json("GET", f"/v1/correspondences/{urllib.parse.quote(correspondence_id)}")

    def correspondence_map(self, correspondence_id: str) -> np.ndarray:
        """A stored result's map, fetched as .npy."""
        path = f"/v1/correspondences/{urllib.parse.quote(correspondence_id)}"
        return self._map_of(self._request("GET", path, headers={"Accept": NPY}), path)

    def _poll_map(self, location: str, timeout: float, interval: float) -> np.ndarray:
        deadline = time.monotonic() + timeout
        while True:
            r = self._request("GET", location, headers={"Accept": _MAP_ACCEPT})
            if r.content_type == NPY:
                return _load_npy(r.body)
            job = r.json()
            status = job.get("status")
            if status in ("failed", "cancelled"):
                raise HeatcorrError(f"correspondence {job.get('id')} {status}: {job.get('error')}",
                                    problem=job)
            if time.monotonic() > deadline:
                raise HeatcorrError(f"correspondence {job.get('id')} still {status} after {timeout} s",
                                    problem=job)
            time.sleep(interval)

    @staticmethod
    def _map_of(r: _Response, path: str) -> np.ndarray:
        if r.content_type == NPY:
            return _load_npy(r.body)
        if r.content_type == JSON:
            return np.asarray(r.json()["map"], dtype=np.uint32)
        raise HeatcorrError(f"{path}: unexpected content type {r.content_type!r}", status=r.status)

    # ---- training ----

    def train(self, meshes: list, iterations: int, **options: Any) -> dict:
        """Queue a training job (`TrainingRequest`: loss, schedule, vertices_per_step,
        learning_rate, seed, base_model, name, ...): the job's record. `meshes` are mesh ids, records
        or files (uploaded first)."""
        payload = {"meshes": [self._mesh_id(m) for m in meshes], "iterations": iterations}
        payload.update({k: v for k, v in options.items() if v is not None})
        return self._json("POST", "/v1/training-jobs", payload)

    def job(self, job_id: str) -> dict:
        """A training job's record (`TrainingJob`)."""
        return self._json("GET", f"/v1/training-jobs/{urllib.parse.quote(job_id)}")

    def jobs(self) -> list:
        return self._json("GET", "/v1/training-jobs")["jobs"]

    def cancel(self, job_id: str) -> dict:
        return self._json("POST", f"/v1/training-jobs/{urllib.parse.quote(job_id)}/cancel")

    def events(self, job_id: str, last_event_id: Optional[str] = None,
               reconnect: int = 3) -> Iterator[dict]:
        """The job's server-sent events, each as `{"event", "id", "data"}` (`data` the `TrainingJob`
        record): its current state, then each change, ending after the `end` event. A stream that
        breaks off before its end is reopened with Last-Event-ID (at most `reconnect` times in a
        row), so no state is repeated."""
        path = f"/v1/training-jobs/{urllib.parse.quote(job_id)}/events"
        last = last_event_id
        tries = 0
        retry_s = 1.0
        while True:
            headers = {"Accept": "text/event-stream"}
            if last is not None:
                headers["Last-Event-ID"] = last
            # the server sends a keep-alive comment every 10 s: a read waits longer than that
            with self._open("GET", path, headers=headers, timeout=max(self.timeout, 30.0)) as r:
                if r.status == 204:
                    return
                for ev in _sse(r):
                    if "retry" in ev:
                        retry_s = ev["retry"] / 1000.0
                    if ev.get("data") is None:
                        continue
                    tries = 0
                    if ev.get("id") is not None:
                        last = ev["id"]
                    yield {"event": ev.get("event", "message"), "id": ev.get("id"),
                           "data": json.loads(ev["data"])}
                    if ev.get("event") == "end":
                        return
            tries += 1
            if tries > reconnect:
                raise HeatcorrError(f"the event stream of job {job_id} ended before its end event")
            time.sleep(retry_s)

    # ---- models ----

    def models(self) -> dict:
        """The registry: `{"models": [...], "default": id}`."""
        return self._json("GET", "/v1/models")

    def model(self, model_id: str) -> dict:
        return self._json("GET", f"/v1/models/{urllib.parse.quote(model_id)}")

    def set_default_model(self, model_id: str) -> dict:
        return self._json("POST", f"/v1/models/{urllib.parse.quote(model_id)}/default")

    def health(self) -> dict:
        return self._json("GET", "/healthz")


def _load_npy(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def _sse(stream) -> Iterator[dict]:
    """Parse a text/event-stream (the WHATWG HTML standard's rules, enough for this server): one dict
    per dispatched event with `event`, `id`, `data` (the data lines joined by newlines) and `retry`
    (ms) where given; comment lines are skipped."""
    ev: Dict[str, Any] = {}
    data = []
    for raw in stream:
        line = raw.decode("utf-8").rstrip("\r\n")
        if line == "":
            if data or ev:
                if data:
                    ev["data"] = "\n".join(data)
                yield ev
            ev, data = {}, []
            continue
        if line.startswith(":"):
            continue
        field, _, value = line.partition(":")
        if value.startswith(" "):
            value = value[1:]
        if field == "data":
            data.append(value)
        elif field in ("event", "id"):
            ev[field] = value
        elif field == "retry" and value.isdigit():
            ev["retry"] = int(value)
    if data:
        ev["data"] = "\n".join(data)
        yield ev
