"""openpi-protocol policy server as a dora node.

Speaks the wire protocol of openpi's ``websocket_policy_server`` so the
unmodified ``openpi-client`` (``WebsocketClientPolicy``) drives a unimpa
policy graph:

- on connect the server sends one binary frame: the msgpack metadata map;
- each binary frame from the client is a msgpack map of observations
  (numpy arrays as openpi's msgpack-numpy maps ``{__ndarray__, data, dtype,
  shape}``); the answer is a binary frame ``{"actions": [K, D] float32,
  "server_timing": {"infer_ms": ...}}``;
- a map with ``__ctrl__`` (episode_start / episode_end, as newer clients
  send) is acknowledged with ``{"__ack__": ...}``;
- a request that cannot be served gets a text frame with the reason (the
  client raises it) and the connection stays open;
- ``GET /healthz`` answers 200.

Facing a network (issue J): a frame over ``MAX_FRAME_BYTES`` is refused while
it is read (the websocket closes with 1009, "message too big", and the server
logs it); at most ``MAX_CLIENTS`` connections are open (one more is closed
with 1013, "try again later"); a connection silent for ``IDLE_TIMEOUT_S`` is
closed (1008); with ``API_KEY`` set, the handshake must carry openpi-client's
``Authorization: Api-Key <key>`` header (401 otherwise), and a ``HOST`` that is
not a loopback address needs a key unless ``ALLOW_UNAUTHENTICATED=1``. One
client drives the robot at a time: the first connection to send an
observation holds it until it disconnects; another's observations get a text
error naming the driver, never actions. A request that cannot be decoded or
validated gets a text error and the connection stays usable.

Into the graph it sends what the sim would (``image_main``, ``image_wrist``
as rgb8 with dora-hub metadata, ``state``, ``instruction``) plus
``plan_request`` for the step, and waits for ``action_chunk`` (the flow
denoiser's normalised chunk) for that episode/step. The chunk is
un-normalised with the run's ``stats.json`` (mean/std), clipped to
``[ACTION_LOW, ACTION_HIGH]`` and checked finite before it is sent. Each
connection is one episode; ``episode_start`` also starts one.

Observation keys are config (``IMAGE_KEYS``, ``STATE_KEY``, ``PROMPT_KEY``)
with openpi's LIBERO keys as defaults.
"""

from __future__ import annotations

import errno
import hmac
import ipaddress
import itertools
import json
import math
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import msgpack
import numpy as np
import pyarrow as pa

NODE_NAME = "openpi-server"


class ConfigError(ValueError):
    """A bad environment variable (names the key and the expected value)."""


class RequestError(ValueError):
    """A request that cannot be served (sent back to the client as text)."""


# -- msgpack with numpy arrays (openpi's wire format) ---------------------------


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in ("V", "O", "c"):
            raise TypeError(f"unsupported dtype {obj.dtype}")
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack {type(obj).__name__}")


def _unpack_hook(obj: dict) -> Any:
    for nd, gen, data, dtype, shape in (
        (b"__ndarray__", b"__npgeneric__", b"data", b"dtype", b"shape"),
        ("__ndarray__", "__npgeneric__", "data", "dtype", "shape"),
    ):
        if nd in obj:
            try:
                dt = np.dtype(obj[dtype])
                shp = tuple(int(s) for s in obj[shape])
                buf = obj[data]
            except (KeyError, TypeError, ValueError) as exc:
                raise RequestError(f"malformed array (needs data, dtype and shape): {exc}") from None
            if dt.kind in ("O", "V") or dt.hasobject:
                raise RequestError(f"array dtype {dt} is not a numeric dtype")
            if not isinstance(buf, (bytes, bytearray)) or any(n < 0 for n in shp):
                raise RequestError(f"malformed array: data must be bytes and the shape {shp} non-negative")
            need = dt.itemsize * math.prod(shp)  # Python ints: a hostile shape cannot overflow
            if need != len(buf):
                raise RequestError(f"array of dtype {dt} and shape {shp} needs {need} bytes, got {len(buf)}")
            return np.frombuffer(buf, dtype=dt).reshape(shp)
        if gen in obj:
            try:
                return np.dtype(obj[dtype]).type(obj[data])
            except (KeyError, TypeError, ValueError, OverflowError) as exc:
                raise RequestError(f"malformed numpy scalar: {exc}") from None
    return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack_default)


def unpackb(data: bytes) -> Any:
    return msgpack.unpackb(data, object_hook=_unpack_hook)


def decode_request(data: bytes) -> Any:
    """A client's frame -> its object; any malformed input is a RequestError."""
    try:
        return unpackb(data)
    except RequestError:
        raise
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types on hostile bytes
        raise RequestError(f"cannot decode the request as msgpack: {type(exc).__name__}: {exc}") from None


# -- configuration ------------------------------------------------------------


def _int(env: Mapping[str, str], key: str, default: int, lo: int) -> int:
    raw = env.get(key, "").strip()
    if not raw:
        return default
    try:
        v = int(raw)
    except ValueError:
        raise ConfigError(f"{key}={raw!r}: expected an integer >= {lo}") from None
    if v < lo:
        raise ConfigError(f"{key}={raw!r}: expected an integer >= {lo}")
    return v


def _floats(env: Mapping[str, str], key: str, n: int, default: float) -> np.ndarray:
    raw = env.get(key, "").strip()
    if not raw:
        return np.full(n, default, np.float32)
    try:
        v = [float(x) for x in raw.split(",")]
    except ValueError:
        raise ConfigError(f"{key}={raw!r}: expected a number or {n} comma-separated numbers") from None
    if len(v) == 1:
        v = v * n
    if len(v) != n:
        raise ConfigError(f"{key}={raw!r}: {len(v)} values, expected 1 or {n}")
    return np.asarray(v, np.float32)


def _seconds(env: Mapping[str, str], key: str, default: float) -> float:
    raw = env.get(key, "").strip()
    if not raw:
        return default
    try:
        v = float(raw)
    except ValueError:
        v = float("nan")
    if not math.isfinite(v) or v <= 0:
        raise ConfigError(f"{key}={raw!r}: expected a positive number of seconds")
    return v


def is_loopback(host: str) -> bool:
    """Whether HOST only accepts connections from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000
    chunk: int = 10
    action_dim: int = 4
    state_dim: int = 4
    image_keys: tuple[str, ...] = ("observation/image", "observation/wrist_image")
    state_key: str = "observation/state"
    prompt_key: str = "prompt"
    mean: np.ndarray = field(default_factory=lambda: np.zeros(4, np.float32))
    std: np.ndarray = field(default_factory=lambda: np.ones(4, np.float32))
    low: np.ndarray = field(default_factory=lambda: np.full(4, -1.0, np.float32))
    high: np.ndarray = field(default_factory=lambda: np.full(4, 1.0, np.float32))
    timeout_s: float = 30.0
    exit_after: int = 0
    image_size: int = 128
    max_frame_bytes: int = 8 << 20
    max_clients: int = 4
    idle_timeout_s: float = 60.0
    api_key: str = field(default="", repr=False)

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> "ServerConfig":
        """HOST, PORT, CHUNK, ACTION_DIM, STATE_DIM, IMAGE_KEYS, STATE_KEY,
        PROMPT_KEY, STATS (stats.json of the run), ACTION_LOW/HIGH,
        TIMEOUT_S (per request), EXIT_AFTER (stop after N connections; 0 = never),
        IMAGE_SIZE (views are resized to it, the policy graph's resolution),
        MAX_FRAME_BYTES, MAX_CLIENTS, IDLE_TIMEOUT_S, API_KEY (or API_KEY_FILE),
        ALLOW_UNAUTHENTICATED (1: serve a non-loopback HOST without a key)."""
        env = os.environ if env is None else env
        d = _int(env, "ACTION_DIM", 4, 1)
        stats = env.get("STATS", "").strip()
        if not stats:
            raise ConfigError("STATS: expected the policy run's stats.json (un-normalises the chunks)")
        try:
            s = json.loads(Path(stats).read_text())["action"]
            mean, std = np.asarray(s["mean"], np.float32), np.asarray(s["std"], np.float32)
        except (OSError, KeyError, ValueError) as exc:
            raise ConfigError(f"STATS={stats!r}: expected a LeRobot stats.json with action mean/std ({exc})") from None
        if mean.shape != (d,) or std.shape != (d,):
            raise ConfigError(f"STATS={stats!r}: action stats have {mean.shape[0]} dims, ACTION_DIM is {d}")
        keys = tuple(k.strip() for k in env.get("IMAGE_KEYS", "observation/image,observation/wrist_image").split(",") if k.strip())
        if not 1 <= len(keys) <= 2:
            raise ConfigError(f"IMAGE_KEYS={env.get('IMAGE_KEYS')!r}: expected 1 or 2 comma-separated observation keys")
        timeout = _seconds(env, "TIMEOUT_S", 30.0)
        host = env.get("HOST", "127.0.0.1").strip() or "127.0.0.1"
        key = env.get("API_KEY", "").strip()
        key_file = env.get("API_KEY_FILE", "").strip()
        if key_file:
            try:
                key = Path(key_file).read_text().strip()
            except OSError as exc:
                raise ConfigError(f"API_KEY_FILE={key_file!r}: cannot read it ({exc})") from None
            if not key:
                raise ConfigError(f"API_KEY_FILE={key_file!r}: the file is empty, expected the key")
        allow = env.get("ALLOW_UNAUTHENTICATED", "0").strip()
        if allow not in ("0", "1"):
            raise ConfigError(f"ALLOW_UNAUTHENTICATED={allow!r}: expected 0 or 1")
        if not key and not is_loopback(host) and allow != "1":
            raise ConfigError(
                f"HOST={host!r} is reachable from the network: set API_KEY (clients pass it as openpi-client's "
                "api_key=) or ALLOW_UNAUTHENTICATED=1 to serve without one"
            )
        return cls(
            host=host,
            port=_int(env, "PORT", 8000, 0),
            chunk=_int(env, "CHUNK", 10, 1),
            action_dim=d,
            state_dim=_int(env, "STATE_DIM", 4, 1),
            image_keys=keys,
            state_key=env.get("STATE_KEY", "observation/state").strip(),
            prompt_key=env.get("PROMPT_KEY", "prompt").strip(),
            mean=mean,
            std=np.maximum(std, 1e-8),
            low=_floats(env, "ACTION_LOW", d, -1.0),
            high=_floats(env, "ACTION_HIGH", d, 1.0),
            timeout_s=timeout,
            exit_after=_int(env, "EXIT_AFTER", 0, 0),
            image_size=_int(env, "IMAGE_SIZE", 128, 8),
            max_frame_bytes=_int(env, "MAX_FRAME_BYTES", 8 << 20, 1024),
            max_clients=_int(env, "MAX_CLIENTS", 4, 1),
            idle_timeout_s=_seconds(env, "IDLE_TIMEOUT_S", 60.0),
            api_key=key,
        )

    def metadata(self) -> dict:
        return {
            "server": "unimpa",
            "protocol": "openpi-websocket",
            "action_dim": self.action_dim,
            "action_horizon": self.chunk,
            "state_dim": self.state_dim,
            "image_keys": list(self.image_keys),
            "state_key": self.state_key,
            "prompt_key": self.prompt_key,
        }


PORTS = ("image_main", "image_wrist")


def observation_messages(cfg: ServerConfig, obs: Mapping[str, Any], episode: int, step: int) -> list[tuple[str, pa.Array, dict]]:
    """The graph messages for one request; raises RequestError naming the key."""
    if not isinstance(obs, Mapping):
        raise RequestError(f"expected a map of observations, got {type(obs).__name__}")
    ids = {"episode": episode, "step": step}
    out = []
    for key, port in zip(cfg.image_keys, PORTS):
        img = obs.get(key)
        if not isinstance(img, np.ndarray):
            raise RequestError(f"observation '{key}': missing or not an array (keys: {sorted(map(str, obs))})")
        if img.ndim == 3 and img.shape[0] == 3 and img.shape[2] != 3:
            img = np.transpose(img, (1, 2, 0))  # CHW -> HWC
        if img.ndim != 3 or img.shape[2] != 3:
            raise RequestError(f"observation '{key}': expected an HxWx3 image, got shape {img.shape}")
        if min(img.shape[:2]) < 1 or img.shape[0] * img.shape[1] > 4096 * 4096:
            raise RequestError(f"observation '{key}': {img.shape[0]}x{img.shape[1]} is not between 1x1 and 4096x4096")
        if img.dtype != np.uint8:
            if not np.issubdtype(img.dtype, np.floating):
                raise RequestError(f"observation '{key}': expected uint8 (or finite floats in [0, 1]), got {img.dtype}")
            if not np.isfinite(img).all():
                raise RequestError(f"observation '{key}': the image holds NaN or infinite values")
            img = (np.clip(img, 0.0, 1.0) * 255.0).round().astype(np.uint8)
        if img.shape[:2] != (cfg.image_size, cfg.image_size):
            from PIL import Image

            img = np.asarray(Image.fromarray(img).resize((cfg.image_size, cfg.image_size), Image.BILINEAR))
        img = np.ascontiguousarray(img)
        h, w = img.shape[:2]
        meta = dict(ids, dtype="uint8", shape=[h, w, 3], encoding="rgb8", width=w, height=h)
        out.append((port, pa.array(img.ravel()), meta))
    state = obs.get(cfg.state_key)
    if state is not None:
        try:
            state = np.asarray(state, np.float32).ravel()
        except (TypeError, ValueError):
            raise RequestError(f"observation '{cfg.state_key}': expected {cfg.state_dim} numbers, got {type(state).__name__}") from None
    if state is None or state.shape != (cfg.state_dim,) or not np.isfinite(state).all():
        raise RequestError(f"observation '{cfg.state_key}': expected {cfg.state_dim} finite numbers, got {None if state is None else state.shape}")
    out.append(("state", pa.array(state), dict(ids, dtype="float32", shape=[cfg.state_dim])))
    prompt = obs.get(cfg.prompt_key, "")
    if isinstance(prompt, bytes):
        prompt = prompt.decode("utf-8", "replace")
    if not isinstance(prompt, str):
        raise RequestError(f"observation '{cfg.prompt_key}': expected a string, got {type(prompt).__name__}")
    out.append(("instruction", pa.array([prompt]), dict(ids)))
    out.append(("plan_request", pa.array(["plan"]), dict(ids)))
    return out


def chunk_to_actions(cfg: ServerConfig, values: np.ndarray) -> np.ndarray:
    """Normalised chunk [K * D] -> robot units [K, D], clipped; refuses non-finite."""
    v = np.asarray(values, np.float32).reshape(-1)
    if v.size != cfg.chunk * cfg.action_dim:
        raise RequestError(f"policy chunk has {v.size} values, expected {cfg.chunk} x {cfg.action_dim}")
    a = v.reshape(cfg.chunk, cfg.action_dim) * cfg.std + cfg.mean
    if not np.isfinite(a).all():
        raise RequestError("policy chunk is not finite; nothing sent to the robot")
    return np.clip(a, cfg.low, cfg.high).astype(np.float32)


@dataclass
class Request:
    obs: Any
    reply: "queue.Queue[bytes | str]" = field(default_factory=lambda: queue.Queue(maxsize=1))
    new_episode: bool = False


class Server:
    """The websocket side: one thread per connection, requests handed to the
    policy loop (the dora loop of ``main``, or ``answer_locally``) through
    ``requests``. Enforces the frame size, connection count, idle timeout, API
    key and the single driver (see the module doc)."""

    def __init__(self, cfg: ServerConfig):
        self.cfg = cfg
        self.requests: "queue.Queue[Request]" = queue.Queue()
        self.connections = 0
        self.closed = threading.Event()
        self._server = None
        self._lock = threading.Lock()
        self._open = 0
        self._ids = itertools.count(1)
        self._driver: tuple[int, str] | None = None  # (connection id, peer) of the client driving the robot
        self.refused: dict[str, int] = {}

    @property
    def port(self) -> int:
        """The bound port (PORT=0 picks a free one)."""
        return self._server.socket.getsockname()[1] if self._server is not None else self.cfg.port

    def _refuse(self, why: str, detail: str) -> None:
        with self._lock:
            n = self.refused[why] = self.refused.get(why, 0) + 1
        # The first ten of a kind, then every thousandth: a hostile client cannot flood the log.
        if n <= 10 or n % 1000 == 0:
            _log(f"refused ({why}, {n} so far): {detail}")

    def _claim(self, cid: int, peer: str) -> str | None:
        """Makes this connection the driver if none is; the reason it cannot otherwise."""
        with self._lock:
            if self._driver is None:
                self._driver = (cid, peer)
            if self._driver[0] == cid:
                return None
            return f"another client ({self._driver[1]}) is driving the robot; one client at a time, retry when it disconnects"

    def handler(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        cid = next(self._ids)
        peer = "%s:%s" % tuple(ws.remote_address[:2]) if ws.remote_address else f"connection {cid}"
        with self._lock:
            full = self._open >= self.cfg.max_clients
            if not full:
                self._open += 1
                self.connections += 1
        if full:
            self._refuse("clients", f"{peer}: {self.cfg.max_clients} clients already connected (MAX_CLIENTS)")
            ws.close(1013, f"unimpa openpi-server: {self.cfg.max_clients} clients connected (MAX_CLIENTS), try again later")
            return
        first = True
        try:
            ws.send(packb(self.cfg.metadata()))
            while True:
                try:
                    frame = ws.recv(timeout=self.cfg.idle_timeout_s)
                except TimeoutError:
                    self._refuse("idle", f"{peer}: nothing received for {self.cfg.idle_timeout_s} s (IDLE_TIMEOUT_S)")
                    ws.close(1008, f"unimpa openpi-server: idle for {self.cfg.idle_timeout_s} s (IDLE_TIMEOUT_S)")
                    break
                except ConnectionClosed as exc:
                    if exc.sent is not None and exc.sent.code == 1009:
                        self._refuse("frame size", f"{peer}: a frame over {self.cfg.max_frame_bytes} bytes (MAX_FRAME_BYTES)")
                    break
                if isinstance(frame, str):
                    self._refuse("request", f"{peer}: a text frame")
                    ws.send("unimpa openpi-server: expected a binary msgpack frame, got text")
                    continue
                try:
                    obs = decode_request(frame)
                except RequestError as exc:
                    self._refuse("request", f"{peer}: {exc}")
                    ws.send(f"unimpa openpi-server: {exc}")
                    continue
                if isinstance(obs, Mapping) and "__ctrl__" in obs:
                    if obs["__ctrl__"] == "episode_start":
                        first = True
                    ws.send(packb({"__ack__": str(obs["__ctrl__"])}))
                    continue
                busy = self._claim(cid, peer)
                if busy is not None:
                    self._refuse("driver", f"{peer}: {busy}")
                    ws.send(f"unimpa openpi-server: {busy}")
                    continue
                req = Request(obs, new_episode=first)
                first = False
                self.requests.put(req)
                try:
                    reply = req.reply.get(timeout=self.cfg.timeout_s + 5.0)
                except queue.Empty:
                    reply = f"unimpa openpi-server: the policy loop gave no answer within {self.cfg.timeout_s + 5.0} s"
                ws.send(reply)
        except ConnectionClosed:
            _log(f"{peer} disconnected before its answer was sent")
        finally:
            with self._lock:
                self._open -= 1
                if self._driver is not None and self._driver[0] == cid:
                    self._driver = None
                done = self.cfg.exit_after and self.connections >= self.cfg.exit_after and self._open == 0
            if done:
                self.closed.set()

    def _process_request(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(200, "OK\n")
        if self.cfg.api_key:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Api-Key {self.cfg.api_key}".encode()):
                peer = connection.remote_address
                self._refuse("auth", f"{peer}: {'no' if not got else 'a wrong'} API key")
                return connection.respond(
                    401, "unimpa openpi-server: missing or wrong API key (send 'Authorization: Api-Key <key>': openpi-client's api_key=)\n"
                )
        return None

    def start(self) -> None:
        from websockets.sync.server import serve

        try:
            self._server = serve(
                self.handler,
                self.cfg.host,
                self.cfg.port,
                compression=None,
                max_size=self.cfg.max_frame_bytes,
                process_request=self._process_request,
            )
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise ConfigError(
                    f"PORT={self.cfg.port}: the port is in use on {self.cfg.host} (another policy server?); "
                    "stop it or set PORT in the graph's env"
                ) from None
            raise ConfigError(f"HOST={self.cfg.host!r} PORT={self.cfg.port}: cannot listen there ({exc})") from None
        threading.Thread(target=self._server.serve_forever, daemon=True).start()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()


def answer_locally(srv: Server, policy, stop: threading.Event) -> None:
    """A policy loop without dora: each request is validated as the graph's
    inputs would be (``observation_messages``), ``policy(messages)`` returns the
    normalised chunk and ``chunk_to_actions`` makes the answer. For tests of a
    client, and the server's load test."""
    episode, step = -1, 0
    while not stop.is_set():
        try:
            req = srv.requests.get(timeout=0.05)
        except queue.Empty:
            continue
        if req.new_episode:
            episode, step = episode + 1, 0
        t0 = time.monotonic()
        try:
            msgs = observation_messages(srv.cfg, req.obs, episode, step)
            step += 1
            actions = chunk_to_actions(srv.cfg, np.asarray(policy(msgs), np.float32))
            req.reply.put(packb({"actions": actions, "server_timing": {"infer_ms": 1e3 * (time.monotonic() - t0)}}))
        except RequestError as exc:
            req.reply.put(f"unimpa openpi-server: {exc}")


def _log(msg: str) -> None:
    print(f"[{NODE_NAME}] {msg}", file=sys.stderr, flush=True)


def main() -> int:
    try:
        cfg = ServerConfig.from_env()
    except ConfigError as exc:
        _log(f"configuration error: {exc}")
        return 2
    from dora import Node

    node = Node()
    srv = Server(cfg)
    try:
        srv.start()
    except ConfigError as exc:
        _log(f"configuration error: {exc}")
        return 2
    _log(f"serving the openpi protocol on ws://{cfg.host}:{cfg.port} (chunk {cfg.chunk} x {cfg.action_dim})")
    episode, step = -1, 0
    pending: dict[tuple[int, int], tuple[Request, float]] = {}
    while not srv.closed.is_set():
        try:
            req = srv.requests.get_nowait()
        except queue.Empty:
            req = None
        if req is not None:
            if req.new_episode:
                episode, step = episode + 1, 0
            try:
                for port, arr, meta in observation_messages(cfg, req.obs, episode, step):
                    node.send_output(port, arr, meta)
                pending[(episode, step)] = (req, time.monotonic())
                step += 1
            except RequestError as exc:
                req.reply.put(f"unimpa openpi-server: {exc}")
        event = node.next(timeout=0.002)
        if event is not None:
            if event["type"] == "STOP":
                break
            if event["type"] == "INPUT" and event["id"] == "action_chunk":
                meta = event.get("metadata") or {}
                key = (meta.get("episode"), meta.get("step"))
                item = pending.pop(key, None)
                if item is None:
                    _log(f"chunk for episode/step {key} that no client is waiting for; dropped")
                else:
                    r, t0 = item
                    try:
                        actions = chunk_to_actions(cfg, event["value"].to_numpy(zero_copy_only=False))
                        r.reply.put(packb({"actions": actions, "server_timing": {"infer_ms": 1e3 * (time.monotonic() - t0)}}))
                    except RequestError as exc:
                        r.reply.put(f"unimpa openpi-server: {exc}")
        now = time.monotonic()
        for key, (r, t0) in list(pending.items()):
            if now - t0 > cfg.timeout_s:
                pending.pop(key)
                r.reply.put(f"unimpa openpi-server: the policy gave no chunk for episode {key[0]} step {key[1]} within {cfg.timeout_s} s")
    srv.stop()
    _log(f"done after {srv.connections} connection(s); refused: {srv.refused or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
