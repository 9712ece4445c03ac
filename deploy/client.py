"""Client library for the policy server: WebSocket (msgpack) for robot loops, REST (JSON) for anything else.

with PolicyClient("ws://127.0.0.1:8100", token=None) as c:
    print(c.metadata["action_horizon"])
    actions, info = c.act(obs, goal, seed=0)   # obs (h_o, S) or (B, h_o, S)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from deploy.codec import packb, unpackb
from deploy.errors import BadArgument, DeployError


class PolicyServerError(DeployError, RuntimeError):
    """The server refused a request; `field` names what was wrong."""

    def __init__(self, field: str, message: str, status: int | None = None):
        super().__init__(f"{field}: {message}")
        self.field, self.message, self.status = field, message, status


def _headers(token: str | None) -> dict:
    return {"Authorization": f"Bearer {token}"} if token else {}


class PolicyClient:
    """One WebSocket connection; the server's metadata is read on connect."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0):
        from websockets.sync.client import connect

        url = url.rstrip("/")
        url = ("ws" + url[4:] if url.startswith("http") else url) + ("" if url.endswith("/ws") else "/ws")
        # Frames are raw float buffers: compression would only cost time.
        self._ws = connect(
            url, additional_headers=_headers(token), max_size=None, open_timeout=timeout, compression=None
        ).__enter__()  # the connection object; closed in close()
        self._timeout = timeout
        self.metadata = unpackb(self._recv(timeout))["metadata"]

    def _recv(self, timeout: float) -> bytes:
        frame = self._ws.recv(timeout=timeout)
        if not isinstance(frame, bytes):
            raise PolicyServerError("frame", "the server sent a text frame; this client speaks msgpack")
        return frame

    def act(self, obs, goal, seed: int | None = None, init=None, policy: str = "main") -> tuple[np.ndarray, dict]:
        """Action chunk (h_a, A) or (B, h_a, A) and the reply's timing and seed; `policy` "adjust"
        asks a served hybrid pair's adjustment policy. The goal is an absolute object pose."""
        req: dict[str, Any] = {"obs": np.asarray(obs, np.float32), "goal": np.asarray(goal, np.float32)}
        if policy != "main":
            req["policy"] = policy
        if seed is not None:
            req["seed"] = int(seed)
        if init is not None:
            req["init"] = np.asarray(init, np.float32)
        self._ws.send(packb(req))
        reply = unpackb(self._recv(self._timeout))
        if "error" in reply:
            raise PolicyServerError(reply["error"]["field"], reply["error"]["message"])
        return reply.pop("actions"), reply

    def close(self) -> None:
        self._ws.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RestPolicyClient:
    """The same calls over `POST /act` with JSON bodies."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0):
        import httpx

        url = url.rstrip("/")
        self._http = httpx.Client(
            base_url="http" + url[2:] if url.startswith("ws") else url, headers=_headers(token), timeout=timeout
        )
        self.metadata = self._get("/metadata")

    def _get(self, path: str) -> dict:
        r = self._http.get(path)
        if r.status_code != 200:
            raise PolicyServerError("http", f"GET {path}: {r.status_code} {r.text[:200]}", r.status_code)
        return r.json()

    def act(self, obs, goal, seed: int | None = None, init=None, policy: str = "main") -> tuple[np.ndarray, dict]:
        body: dict[str, Any] = {
            "obs": np.asarray(obs, np.float32).tolist(),
            "goal": np.asarray(goal, np.float32).tolist(),
        }
        if policy != "main":
            body["policy"] = policy
        if seed is not None:
            body["seed"] = int(seed)
        if init is not None:
            body["init"] = np.asarray(init, np.float32).tolist()
        r = self._http.post("/act", json=body)
        if r.status_code in (413, 422):  # both name the field: {"detail": [{"loc": [..., field], "msg"}]}
            d = r.json()["detail"][0]
            raise PolicyServerError(str(d["loc"][-1]), d["msg"], r.status_code)
        if r.status_code != 200:
            raise PolicyServerError("http", f"POST /act: {r.status_code} {r.text[:200]}", r.status_code)
        reply = r.json()
        return np.asarray(reply.pop("actions"), np.float32), reply

    def close(self) -> None:
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def connect(url: str, token: str | None = None, transport: str = "ws", timeout: float = 60.0):
    """A WebSocket (`ws`) or REST (`rest`) client for the server at `url`."""
    if transport not in ("ws", "rest"):
        raise BadArgument(f"transport must be ws or rest, got {transport!r}")
    return (PolicyClient if transport == "ws" else RestPolicyClient)(url, token, timeout)
