"""A control channel into a plant running in another process: ground truth and fault injection.

``ammr plant --control 127.0.0.1:0`` serves it; the HIL rig's real-time target with a plant
process (``--hil-plant process``) reads the plant's true state and injects faults through it,
so the suites that need ground truth or faults also run when the bridge and the plant are two
processes on a real bus (vcan0 in the project's kernel).

Protocol: one JSON object per line over TCP on loopback (no authentication: loopback only,
like python-can-remote's server here). Requests::

    {"op": "get", "path": "world.base.x_m"}          -> {"ok": true, "kind": "value", "value": 0.42}
    {"op": "set", "path": "world.slip", "value": [0.08, 0, 0.08, 0]}
    {"op": "setitem", "path": "world.wheels.stuck", "index": 1, "value": true}
    {"op": "inject", "fault": "silence:wheel@3.5+0.6", "shift_s": 0.0}
    {"op": "clock"}                                 -> {"ok": true, "value": [t_s, monotonic_s]}

``get`` answers ``kind`` ``value`` (a JSON scalar), ``list`` (a sequence, as a list) or
``object`` (anything else: the client makes a proxy and asks again for its attributes). Paths
are attribute names from the plant (no names starting with ``_``). Every request runs on the
plant runner's loop thread (:meth:`RealtimeRunner.call`), so it sees a consistent state and
never races the physics. Errors come back as ``{"ok": false, "error": "..."}`` and raise
:class:`~ammr.errors.InputError` on the client.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import socket
import socketserver
import threading
import time
from typing import Any

from ammr.errors import InputError, TransportError

__all__ = ["PlantControlServer", "RemotePlant", "RemoteObject", "RemoteList"]

log = logging.getLogger(__name__)


def _resolve(root: Any, path: str) -> tuple[Any, str]:
    parts = path.split(".") if path else []
    if not parts or any(not p or p.startswith("_") for p in parts):
        raise InputError(f"path {path!r}: attribute names, dot-separated, none starting with '_'", field="path",
                         value=path)
    obj = root
    for p in parts[:-1]:
        obj = getattr(obj, p)
    return obj, parts[-1]


def _encode(value: Any) -> dict[str, Any]:
    if value is None or isinstance(value, (bool, str)):
        return {"kind": "value", "value": value}
    if isinstance(value, int):
        return {"kind": "value", "value": int(value)}
    if isinstance(value, float):
        return {"kind": "value", "value": value}   # Python's json carries NaN and inf both ways
    if hasattr(value, "tolist") and hasattr(value, "shape"):
        value = value.tolist()
        if not isinstance(value, list):
            return {"kind": "value", "value": value}
    if isinstance(value, (list, tuple)) and all(v is None or isinstance(v, (bool, int, float, str, list, tuple))
                                               for v in value):
        return {"kind": "list", "value": [list(v) if isinstance(v, tuple) else v for v in value]}
    if hasattr(value, "item") and callable(value.item):   # a numpy scalar
        try:
            return {"kind": "value", "value": value.item()}
        except Exception:  # noqa: BLE001
            pass
    return {"kind": "object"}


class PlantControlServer:
    """Serves the control channel for ``plant`` on ``runner`` (see the module docstring).

    ``injector``: the :class:`~ammr.plant_models.faults.FaultInjector` attached to the runner
    (faults are added to it on the loop thread). ``host`` must be a loopback address.
    """

    def __init__(self, plant: Any, runner: Any, injector: Any = None, host: str = "127.0.0.1", port: int = 0) -> None:
        from ammr.runtime.canbus import is_loopback_host

        if not is_loopback_host(host):
            raise InputError(f"control host {host!r} is not a loopback address (the channel has no authentication)",
                             field="control", value=host)
        self.plant, self.runner, self.injector = plant, runner, injector
        outer = self

        class Handler(socketserver.StreamRequestHandler):
            def handle(self) -> None:
                for line in self.rfile:
                    if not line.strip():
                        continue
                    try:
                        reply = outer._serve(json.loads(line))
                    except Exception as exc:  # noqa: BLE001 - every error goes back to the client
                        reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
                    self.wfile.write((json.dumps(reply) + "\n").encode())
                    self.wfile.flush()

        family = socket.AF_INET6 if ":" in host else socket.AF_INET

        class Server(socketserver.ThreadingTCPServer):
            daemon_threads = True
            allow_reuse_address = True
            address_family = family

        self._server = Server((host.strip("[]"), port), Handler)
        self.host, self.port = self._server.server_address[:2]
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="ammr-plant-control", daemon=True)
        self._thread.start()

    @property
    def address(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    def _serve(self, req: dict[str, Any]) -> dict[str, Any]:
        op = req.get("op")
        call = self.runner.call
        if op == "clock":
            return {"ok": True, "value": call(lambda: [self.runner.t_s, time.monotonic()])}
        if op == "get":
            def get() -> dict[str, Any]:
                obj, name = _resolve(self.plant, str(req.get("path", "")))
                return _encode(getattr(obj, name))
            return {"ok": True, **call(get)}
        if op == "set":
            def set_() -> None:
                obj, name = _resolve(self.plant, str(req.get("path", "")))
                setattr(obj, name, req.get("value"))
            call(set_)
            return {"ok": True}
        if op == "setitem":
            def setitem() -> None:
                obj, name = _resolve(self.plant, str(req.get("path", "")))
                getattr(obj, name)[int(req["index"])] = req.get("value")
            call(setitem)
            return {"ok": True}
        if op == "inject":
            if self.injector is None:
                raise InputError("this plant was started without fault injection", field="op", value=op)
            from ammr.plant_models.faults import parse_fault

            fault = parse_fault(str(req.get("fault", "")), self.plant.spec)
            shift = float(req.get("shift_s", 0.0))
            if shift and fault.at_s is not None:
                fault = dataclasses.replace(fault, at_s=fault.at_s + shift)
            call(lambda: self.injector.add(fault))
            return {"ok": True, "value": str(fault)}
        raise InputError(f"op {op!r}: get, set, setitem, inject or clock", field="op", value=op)

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(2.0)


class RemotePlant:
    """The client side: ``plant.world.base.x_m`` reads the remote plant's attribute (proxies for
    objects, :class:`RemoteList` for sequences), ``plant.inject(text, shift_s)`` adds a fault."""

    def __init__(self, address: str, timeout_s: float = 5.0) -> None:
        host, _, port = address.rpartition(":")
        self._lock = threading.Lock()
        try:
            self._sock = socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s)
        except (OSError, ValueError) as exc:
            raise TransportError(f"cannot reach the plant's control channel at {address}: {exc}", field="control",
                                 value=address) from exc
        self._file = self._sock.makefile("rwb")

    def request(self, **req: Any) -> Any:
        with self._lock:
            try:
                self._file.write((json.dumps(req) + "\n").encode())
                self._file.flush()
                line = self._file.readline()
            except OSError as exc:
                raise TransportError(f"plant control channel: {exc}", field="control", value=req.get("op")) from exc
        if not line:
            raise TransportError("plant control channel closed", field="control", value=req.get("op"))
        reply = json.loads(line)
        if not reply.get("ok"):
            raise InputError(f"plant control: {reply.get('error')}", field=str(req.get("path") or req.get("op")),
                             value=req.get("value"))
        return reply

    def get(self, path: str) -> Any:
        reply = self.request(op="get", path=path)
        if reply["kind"] == "object":
            return RemoteObject(self, path)
        if reply["kind"] == "list":
            return RemoteList(self, path, reply["value"])
        return reply["value"]

    def clock(self) -> tuple[float, float]:
        """The plant runner's ``t_s`` and ``time.monotonic()`` read at the same moment there."""
        t, mono = self.request(op="clock")["value"]
        return float(t), float(mono)

    def inject(self, fault: str, shift_s: float = 0.0) -> str:
        return self.request(op="inject", fault=fault, shift_s=shift_s)["value"]

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return self.get(name)

    def close(self) -> None:
        try:
            self._file.close()
            self._sock.close()
        except OSError:
            pass


class RemoteObject:
    """An attribute path on the remote plant; attribute reads and writes go over the channel."""

    __slots__ = ("_client", "_path")

    def __init__(self, client: RemotePlant, path: str) -> None:
        object.__setattr__(self, "_client", client)
        object.__setattr__(self, "_path", path)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return self._client.get(f"{self._path}.{name}")

    def __setattr__(self, name: str, value: Any) -> None:
        self._client.request(op="set", path=f"{self._path}.{name}", value=list(value) if isinstance(value, tuple)
                             else value)

    def __repr__(self) -> str:
        return f"RemoteObject({self._path!r})"


class RemoteList(list):
    """A sequence read from the remote plant; item assignment is sent back."""

    def __init__(self, client: RemotePlant, path: str, values: list[Any]) -> None:
        super().__init__(values)
        self._client, self._path = client, path

    def __setitem__(self, index: Any, value: Any) -> None:  # type: ignore[override]
        if not isinstance(index, int):
            raise InputError("remote lists take integer indices", field=self._path, value=index)
        self._client.request(op="setitem", path=self._path, index=index, value=value)
        super().__setitem__(index, value)

