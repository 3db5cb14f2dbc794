"""The openpi server facing a hostile network (issue J): every bad client gets
an error (a text frame, a close code or an HTTP status), and the next good
request - on the same connection where it stays open, else on a new one - is
answered. The websocket server is the real one on loopback; the policy loop is
``answer_locally`` (the graph's validation, a zero chunk), so no dora is needed."""

import json
import socket
import threading
import time

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

import openpi_server as srv

KEY = "s3cret-key"
# openpi-client itself connects without a context manager, as these tests do.
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")


def _obs(**change):
    obs = {
        "observation/image": np.zeros((16, 16, 3), np.uint8),
        "observation/wrist_image": np.zeros((16, 16, 3), np.uint8),
        "observation/state": np.zeros(4, np.float32),
        "prompt": "press the button",
    }
    obs.update(change)
    return {k: v for k, v in obs.items() if v is not None}


@pytest.fixture()
def stats(tmp_path):
    p = tmp_path / "stats.json"
    p.write_text(json.dumps({"action": {"mean": [0.1, 0.0, -0.1, 0.0], "std": [0.5, 0.5, 0.5, 1.0]}}))
    return str(p)


class Running:
    """A server on a free loopback port with a local policy loop (``delay`` s per answer)."""

    def __init__(self, stats, delay=0.0, **env):
        base = {"STATS": stats, "CHUNK": "3", "IMAGE_SIZE": "16", "PORT": "0", "TIMEOUT_S": "5"}
        base.update({k: str(v) for k, v in env.items()})
        self.cfg = srv.ServerConfig.from_env(base)
        self.srv = srv.Server(self.cfg)
        self.srv.start()
        self.stop = threading.Event()
        self.calls = 0

        def policy(msgs):
            self.calls += 1
            time.sleep(delay)
            return np.zeros(self.cfg.chunk * self.cfg.action_dim, np.float32)

        threading.Thread(target=srv.answer_locally, args=(self.srv, policy, self.stop), daemon=True).start()
        self.uri = f"ws://127.0.0.1:{self.srv.port}"

    def client(self, key=None, **kw):
        headers = {"Authorization": f"Api-Key {key}"} if key else None
        ws = connect(self.uri, compression=None, max_size=None, additional_headers=headers, **kw)
        meta = srv.unpackb(ws.recv(timeout=5))
        assert meta["protocol"] == "openpi-websocket"
        return ws

    def close(self):
        self.stop.set()
        self.srv.stop()


@pytest.fixture()
def server(stats):
    s = Running(stats)
    yield s
    s.close()


def ask(ws, obs=None):
    ws.send(srv.packb(obs if obs is not None else _obs()))
    return ws.recv(timeout=10)


def assert_actions(reply):
    assert isinstance(reply, bytes), f"expected actions, got the error {reply!r}"
    a = srv.unpackb(reply)["actions"]
    assert a.shape == (3, 4) and a.dtype == np.float32
    assert np.allclose(a[0], [0.1, 0.0, -0.1, 0.0])  # the zero chunk un-normalised


@pytest.mark.parametrize(
    "frame, message",
    [
        (msgpack.packb(_obs(), default=srv._pack_default)[:-7], "cannot decode the request"),  # truncated msgpack
        (b"\xc1\xc1\xc1", "cannot decode"),  # a byte msgpack never uses
        (srv.packb(_obs(**{"observation/image": np.zeros((16, 16, 3), np.int16)})), "expected uint8"),
        (srv.packb(_obs(**{"observation/state": "four numbers"})), "expected 4 numbers"),
        (srv.packb(_obs(**{"observation/image": np.full((16, 16, 3), np.nan, np.float32)})), "NaN"),
        (srv.packb(_obs(**{"observation/wrist_image": None})), "'observation/wrist_image': missing"),
        (srv.packb([1, 2, 3]), "expected a map of observations"),
        (msgpack.packb({"x": {b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}}), "not a numeric dtype"),
        (msgpack.packb({"x": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f4", b"shape": [1 << 62, 1 << 62]}}), "needs"),
        (msgpack.packb({"x": {b"__ndarray__": True, b"data": 5, b"dtype": "nonsense", b"shape": [1]}}), "malformed array"),
    ],
    ids=["truncated", "bad-byte", "int16-image", "string-state", "nan-image", "missing-key", "not-a-map", "object-dtype", "huge-shape", "bad-dtype"],
)
def test_a_bad_request_gets_a_text_error_and_the_next_good_one_is_answered(server, frame, message):
    ws = server.client()
    ws.send(frame)
    reply = ws.recv(timeout=10)
    assert isinstance(reply, str) and message in reply, reply
    assert_actions(ask(ws))
    ws.close()


def test_an_oversized_frame_closes_only_its_connection(stats):
    s = Running(stats, MAX_FRAME_BYTES=64 * 1024)
    try:
        other = s.client()
        big = s.client()
        big.send(srv.packb(_obs(**{"observation/image": np.zeros((256, 256, 3), np.uint8)})))  # 196 KB
        with pytest.raises(ConnectionClosed) as exc:
            big.recv(timeout=10)
        assert exc.value.rcvd is not None and exc.value.rcvd.code == 1009
        assert_actions(ask(other))  # the other client is still served
        other.close()
        time.sleep(0.2)
        assert_actions(ask(s.client()))  # and a new connection too
        assert s.srv.refused.get("frame size") == 1
    finally:
        s.close()


def test_api_key_is_openpi_clients_header(stats):
    s = Running(stats, API_KEY=KEY)
    try:
        for key in (None, "wrong"):
            with pytest.raises(InvalidStatus) as exc:
                s.client(key=key)
            assert exc.value.response.status_code == 401
            assert b"API key" in exc.value.response.body
        assert_actions(ask(s.client(key=KEY)))
        assert s.srv.refused.get("auth") == 2
    finally:
        s.close()


def test_a_network_host_needs_a_key_unless_allowed(stats):
    with pytest.raises(srv.ConfigError, match="HOST='0.0.0.0' is reachable from the network"):
        srv.ServerConfig.from_env({"STATS": stats, "HOST": "0.0.0.0"})
    assert srv.ServerConfig.from_env({"STATS": stats, "HOST": "0.0.0.0", "API_KEY": KEY}).api_key == KEY
    assert srv.ServerConfig.from_env({"STATS": stats, "HOST": "0.0.0.0", "ALLOW_UNAUTHENTICATED": "1"}).api_key == ""
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.5"):
        assert srv.ServerConfig.from_env({"STATS": stats, "HOST": host}).host == host
    with pytest.raises(srv.ConfigError, match="ALLOW_UNAUTHENTICATED='yes': expected 0 or 1"):
        srv.ServerConfig.from_env({"STATS": stats, "ALLOW_UNAUTHENTICATED": "yes"})
    with pytest.raises(srv.ConfigError, match="IDLE_TIMEOUT_S"):
        srv.ServerConfig.from_env({"STATS": stats, "IDLE_TIMEOUT_S": "-1"})
    # The key is never printed with the config.
    assert KEY not in repr(srv.ServerConfig.from_env({"STATS": stats, "API_KEY": KEY}))


def test_one_client_drives_at_a_time(server):
    a, b = server.client(), server.client()
    assert_actions(ask(a))
    busy = ask(b)
    assert isinstance(busy, str) and "another client" in busy and "is driving the robot" in busy
    assert_actions(ask(a))  # the driver goes on undisturbed
    a.close()
    time.sleep(0.2)
    assert_actions(ask(b))  # the driver left: b drives now
    assert server.srv.refused.get("driver") == 1


def test_connections_are_bounded(stats):
    s = Running(stats, MAX_CLIENTS=2)
    try:
        a, b = s.client(), s.client()
        ws = connect(s.uri, compression=None, max_size=None)
        with pytest.raises(ConnectionClosed) as exc:
            ws.recv(timeout=5)
        assert exc.value.rcvd.code == 1013 and "MAX_CLIENTS" in exc.value.rcvd.reason
        assert_actions(ask(a))
        b.close()
        time.sleep(0.2)
        c = s.client()  # a slot is free again (metadata received); a still drives
        assert "is driving the robot" in ask(c)
        assert s.srv.refused.get("clients") == 1
    finally:
        s.close()


def test_a_silent_client_is_closed_and_others_are_served(stats):
    s = Running(stats, IDLE_TIMEOUT_S=0.5)
    try:
        slow = s.client()
        t0 = time.monotonic()
        with pytest.raises(ConnectionClosed) as exc:
            slow.recv(timeout=5)
        assert exc.value.rcvd.code == 1008 and "IDLE_TIMEOUT_S" in exc.value.rcvd.reason
        assert 0.4 < time.monotonic() - t0 < 3.0
        # A client that starts a frame and never finishes it (a raw socket sending half a frame).
        sock = socket.create_connection(("127.0.0.1", s.srv.port))
        sock.sendall(
            b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        sock.recv(4096)
        sock.sendall(b"\x82\xfe\x01\x00" + b"\0\0\0\0" + b"\0" * 10)  # a 256-byte masked frame, 10 bytes sent
        assert_actions(ask(s.client()))  # served meanwhile
        sock.settimeout(5)
        data = b""
        while b"IDLE_TIMEOUT_S" not in data:  # the close frame's reason (a timeout fails the test)
            chunk = sock.recv(4096)
            assert chunk, f"connection ended without the close reason: {data!r}"
            data += chunk
        sock.close()
        assert s.srv.refused.get("idle") == 2
    finally:
        s.close()


def test_a_client_that_leaves_mid_request_frees_the_robot(stats):
    s = Running(stats, delay=0.3)
    try:
        a = s.client()
        a.send(srv.packb(_obs()))
        a.close()  # before the answer
        time.sleep(0.6)
        b = s.client()
        assert_actions(ask(b))  # the answer to a was dropped; b drives
        assert s.calls == 2
    finally:
        s.close()


def test_a_port_in_use_names_the_fix(stats):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = taken.getsockname()[1]
    try:
        s = srv.Server(srv.ServerConfig.from_env({"STATS": stats, "PORT": str(port)}))
        with pytest.raises(srv.ConfigError, match=f"PORT={port}: the port is in use.*set PORT in the graph's env"):
            s.start()
    finally:
        taken.close()
