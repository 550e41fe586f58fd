"""Serve a policy over a websocket with openpi's client protocol, and a client for it.

The wire format is openpi's (`openpi_client.msgpack_numpy` / `websocket_client_policy`), so an
openpi client drives an mjxbench policy unchanged:

- on connect the server sends one binary message, the metadata: scene, action space, the
  observation spec (`{key: {"shape": [...], "dtype": "float32"}}`) and the action shape;
- each request is a msgpack map `{key: array}` (one observation, unbatched, with every spec key
  at exactly its shape and dtype; other keys are ignored); the reply is `{"actions": (1, *action_shape), "server_timing":
  {"infer_ms": ...}}`: an action chunk along the leading axis;
- a request that does not fit the spec, or cannot be decoded, gets a text message naming what is
  wrong (openpi's client raises it as an error) and the connection keeps serving;
- `{"__ctrl__": "episode_start"}` starts a new episode on that connection (its policy state is
  reset) and `{"__ctrl__": "episode_end"}` is acknowledged, as openpi's server does.

Arrays travel as `{b"__ndarray__": True, b"data": bytes, b"dtype": "<f4", b"shape": [...]}`,
numpy scalars as `{b"__npgeneric__": True, b"data": value, b"dtype": ...}`.

The policy is an mjxbench `Policy` (init/apply, see mjxbench/policies): its carry, e.g. a chunked
VLA policy's remaining chunk or the expert's phase, is kept per connection and started from the
connection's first observation (and after each episode_start), so one robot client per
connection sees exactly the actions the policy would take in-process. Each chunk holds the one
action the policy takes at that step; replanning stays inside the policy, as in the evaluator.
Request t of an episode (t = 0, 1, ...) is computed with key `fold_in(PRNGKey(seed), t)` and the
carry is initialised with `PRNGKey(seed)`, so a stochastic policy is reproducible too.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Iterator, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import msgpack
import numpy as np

from mjxbench.policies import Policy

logger = logging.getLogger(__name__)

ObsSpec = Mapping[str, Any]  # {key: (shape, dtype)} or an artifact's {key: {"shape": [...], "dtype": str}}
_SAFE_KINDS = "biuf"  # bool, int, uint, float: no object/void/complex payloads from the wire


# -- msgpack + numpy (openpi's wire format) -------------------------------------------------------
def _pack_default(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in _SAFE_KINDS + "US":
        raise ValueError(f"cannot send an array of dtype {obj.dtype}; use a bool, integer, float or string dtype")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if isinstance(obj, jax.Array):
        return _pack_default(np.asarray(obj))
    return obj


def _unpack_hook(obj):
    if b"__ndarray__" in obj or b"__npgeneric__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.hasobject or dtype.kind not in _SAFE_KINDS + "US":
            raise ValueError(f"refusing an array of dtype {dtype} from the wire")
        if b"__npgeneric__" in obj:
            return dtype.type(obj[b"data"])
        return np.ndarray(buffer=obj[b"data"], dtype=dtype, shape=tuple(obj[b"shape"]))
    return obj


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def unpackb(data: bytes):
    return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False)


# -- observation specs ----------------------------------------------------------------------------
class RequestError(ValueError):
    """A request that does not fit the policy's observation spec; the message says how."""


def normalize_spec(spec: ObsSpec) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """{key: (shape tuple, numpy dtype)} of either spec form."""
    out = {}
    for key, entry in spec.items():
        shape, dtype = (entry["shape"], entry["dtype"]) if isinstance(entry, Mapping) else entry
        out[str(key)] = (tuple(int(d) for d in shape), np.dtype(dtype))
    return out


def env_obs_spec(env) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """{key: (shape, dtype)} of one observation of `env` (what a client must send)."""
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    return {k: (tuple(v.shape), np.dtype(v.dtype)) for k, v in obs.items()}


def check_request(request, spec: Mapping[str, tuple[tuple[int, ...], np.dtype]]) -> dict[str, np.ndarray]:
    """The spec's arrays of the request if they fit `spec` exactly; RequestError otherwise.

    Keys beyond the spec are ignored (a client may send its whole observation, or openpi's extras
    such as a prompt); they are named in the error when a spec key is missing, to point at typos.
    """
    if not isinstance(request, Mapping):
        raise RequestError(f"a request must be a map of observation arrays, got {type(request).__name__}")
    missing = sorted(set(spec) - set(request))
    problems = []
    if missing:
        unknown = sorted(str(k) for k in set(request) - set(spec))
        problems.append(f"missing keys {missing}" + (f" (the request has keys {unknown} the policy does not read)"
                                                     if unknown else ""))
    for key in sorted(set(spec) & set(request)):
        shape, dtype = spec[key]
        value = request[key]
        if not isinstance(value, (np.ndarray, np.generic)):
            problems.append(f"{key!r} is a {type(value).__name__}, expected a {dtype} array of shape {shape}")
            continue
        if value.shape != shape or value.dtype != dtype:
            problems.append(f"{key!r} is {value.dtype}{list(value.shape)}, expected {dtype}{list(shape)}")
    if problems:
        expected = ", ".join(f"{k}: {d}{list(s)}" for k, (s, d) in spec.items())
        raise RequestError("observation does not fit the policy's spec: " + "; ".join(problems) +
                           f". Send {{{expected}}} (one unbatched observation).")
    return {key: np.asarray(request[key]) for key in spec}


# -- the server -----------------------------------------------------------------------------------
class PolicyServer:
    """Serves `policy` with `params` to any number of connections, each with its own carry."""

    def __init__(self, policy: Policy, params, obs_spec: ObsSpec, *, metadata: Mapping[str, Any] | None = None,
                 seed: int = 0, host: str = "127.0.0.1", port: int = 8000):
        self.spec = normalize_spec(obs_spec)
        if not self.spec:
            raise ValueError("obs_spec is empty; pass {key: (shape, dtype)} of the policy's observation")
        self.params = params
        self.host, self.port = host, port
        self._key = jax.random.PRNGKey(seed)
        self._init = jax.jit(policy.init)
        self._apply = jax.jit(policy.apply)
        example = {k: jnp.zeros(s, d) for k, (s, d) in self.spec.items()}
        action = jax.eval_shape(lambda o: policy.apply(params, o, policy.init(params, o, self._key), self._key)[0], example)
        self.action_shape, self.action_dtype = tuple(action.shape), np.dtype(action.dtype)
        self.metadata = {
            **dict(metadata or {}),
            "obs_spec": {k: {"shape": list(s), "dtype": d.name} for k, (s, d) in self.spec.items()},
            "action_shape": list(self.action_shape),
            "action_dtype": self.action_dtype.name,
            "action_chunk": 1,
        }

    def infer(self, obs: dict[str, np.ndarray], carry, t: int):
        """-> (actions chunk, new carry); carry None starts an episode at this observation."""
        obs = {k: jnp.asarray(v) for k, v in obs.items()}
        if carry is None:
            carry = self._init(self.params, obs, self._key)
        action, carry = self._apply(self.params, obs, carry, jax.random.fold_in(self._key, t))
        return np.asarray(jax.device_get(action))[None], carry

    async def _handler(self, websocket) -> None:
        import websockets

        await websocket.send(packb(self.metadata))
        carry, t = None, 0
        while True:
            try:
                message = await websocket.recv()
            except websockets.ConnectionClosed:
                return
            start = time.monotonic()
            try:
                if isinstance(message, str):
                    raise RequestError("send observations as binary msgpack messages, not text")
                try:
                    request = unpackb(message)
                except Exception as e:  # msgpack raises several types for garbage
                    raise RequestError(f"undecodable request ({type(e).__name__}: {e})") from e
                if isinstance(request, Mapping) and "__ctrl__" in request:
                    ctrl = request["__ctrl__"]
                    if ctrl == "episode_start":
                        carry, t = None, 0
                    await websocket.send(packb({"__ack__": ctrl if ctrl in ("episode_start", "episode_end") else "ignored"}))
                    continue
                obs = check_request(request, self.spec)
                actions, carry = await asyncio.to_thread(self.infer, obs, carry, t)
                t += 1
                reply = {"actions": actions, "server_timing": {"infer_ms": 1000 * (time.monotonic() - start)}}
            except RequestError as e:
                logger.info("refused a request from %s: %s", websocket.remote_address, e)
                await websocket.send(f"bad request: {e}")
                continue
            except websockets.ConnectionClosed:
                return
            await websocket.send(packb(reply))

    async def serve(self, stop: asyncio.Event | None = None, ready=None) -> None:
        """Serve until `stop` is set (forever without one); `ready(port)` once listening."""
        import websockets.asyncio.server as ws_server

        async with ws_server.serve(self._handler, self.host, self.port, compression=None, max_size=None) as server:
            port = server.sockets[0].getsockname()[1]
            logger.info("serving on ws://%s:%d", self.host, port)
            if ready is not None:
                ready(port)
            await (stop.wait() if stop is not None else server.serve_forever())

    def serve_forever(self) -> None:
        asyncio.run(self.serve())

    @contextlib.contextmanager
    def running(self, timeout: float = 60.0) -> Iterator[str]:
        """Serve from a background thread for the `with` block; yields the ws:// address.

        With port 0 the OS picks a free port. The server stops (and its thread ends) on exit.
        """
        loop = asyncio.new_event_loop()
        stop = asyncio.Event()
        started = threading.Event()
        found: dict[str, Any] = {}

        def on_ready(port):
            found["port"] = port
            started.set()

        def run():
            try:
                loop.run_until_complete(self.serve(stop, on_ready))
            except BaseException as e:  # reported to the caller below
                found["error"] = e
                started.set()
            finally:
                loop.close()

        thread = threading.Thread(target=run, name="policy-server", daemon=True)
        thread.start()
        if not started.wait(timeout) or "error" in found:
            raise RuntimeError(f"policy server did not start on {self.host}:{self.port}: {found.get('error', 'timeout')}")
        try:
            yield f"ws://{self.host}:{found['port']}"
        finally:
            loop.call_soon_threadsafe(stop.set)
            thread.join(timeout)


# -- the client -----------------------------------------------------------------------------------
class ServerError(RuntimeError):
    """The server refused a request (its message says why)."""


class Client:
    """A blocking client of `PolicyServer` (or of any openpi policy server)."""

    def __init__(self, uri: str, timeout: float = 60.0):
        import websockets.sync.client

        self.timeout = timeout
        # websockets >= 17 wants connect() entered as a context manager; the stack closes it in close().
        self._stack = contextlib.ExitStack()
        self._ws = self._stack.enter_context(
            websockets.sync.client.connect(uri, compression=None, max_size=None, open_timeout=timeout))
        self.metadata = unpackb(self._ws.recv(timeout=timeout))

    def _call(self, request) -> dict:
        self._ws.send(packb(request))
        reply = self._ws.recv(timeout=self.timeout)
        if isinstance(reply, str):
            raise ServerError(reply)
        return unpackb(reply)

    def infer(self, obs: Mapping[str, Any]) -> dict:
        """One observation {key: array} -> {"actions": (chunk, *action_shape), ...}."""
        return self._call({k: np.asarray(v) for k, v in obs.items()})

    def episode_start(self) -> dict:
        """Start a new episode on this connection (the server resets the policy's state)."""
        return self._call({"__ctrl__": "episode_start"})

    def episode_end(self) -> dict:
        return self._call({"__ctrl__": "episode_end"})

    def close(self) -> None:
        self._stack.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
