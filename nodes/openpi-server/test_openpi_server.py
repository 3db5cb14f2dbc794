"""The openpi server node's pure parts: wire format, key mapping, chunk
un-normalisation and the errors a client gets back."""

import json

import msgpack
import numpy as np
import pytest

import openpi_server as srv


@pytest.fixture()
def cfg(tmp_path):
    stats = tmp_path / "stats.json"
    stats.write_text(json.dumps({"action": {"mean": [0.1, 0.0, -0.1, 0.0], "std": [0.5, 0.5, 0.5, 1.0]}}))
    return srv.ServerConfig.from_env({"STATS": str(stats), "CHUNK": "3", "IMAGE_SIZE": "16"})


def test_wire_format_is_openpis_msgpack_numpy():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    raw = srv.packb({"actions": a, "n": np.int64(3)})
    # openpi's layout: byte keys, dtype string, shape list.
    plain = msgpack.unpackb(raw)
    assert plain["actions"][b"__ndarray__"] is True and plain["actions"][b"dtype"] == "<f4" and plain["actions"][b"shape"] == [3, 4]
    back = srv.unpackb(raw)
    assert np.array_equal(back["actions"], a) and back["n"] == 3
    # A truncated buffer is refused with the sizes, not read past its end.
    bad = msgpack.packb({"x": {b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}})
    with pytest.raises(srv.RequestError, match="needs 8 bytes, got 7"):
        srv.unpackb(bad)


def test_observation_keys_map_to_the_graph_ports(cfg):
    img = np.random.default_rng(0).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    wrist = np.random.default_rng(1).random((3, 16, 16)).astype(np.float32)  # CHW floats in [0, 1]
    obs = {"observation/image": img, "observation/wrist_image": wrist, "observation/state": np.zeros(4, np.float32), "prompt": "press the button"}
    msgs = srv.observation_messages(cfg, obs, episode=2, step=7)
    assert [m[0] for m in msgs] == ["image_main", "image_wrist", "state", "instruction", "plan_request"]
    for port, arr, meta in msgs:
        assert (meta["episode"], meta["step"]) == (2, 7)
    _, main, meta = msgs[0]
    assert (meta["width"], meta["height"], meta["encoding"]) == (16, 16, "rgb8") and len(main) == 16 * 16 * 3
    _, w, _ = msgs[1]
    assert np.array_equal(np.asarray(w).reshape(16, 16, 3), (np.transpose(wrist, (1, 2, 0)) * 255).round().astype(np.uint8))
    assert msgs[3][1].to_pylist() == ["press the button"]


@pytest.mark.parametrize(
    "change, message",
    [
        ({"observation/image": None}, "'observation/image': missing"),
        ({"observation/image": np.zeros((8, 8), np.uint8)}, "HxWx3"),
        ({"observation/state": np.zeros(3, np.float32)}, "expected 4 finite numbers"),
        ({"observation/state": np.array([0, np.nan, 0, 0], np.float32)}, "expected 4 finite numbers"),
        ({"prompt": 5}, "expected a string"),
    ],
)
def test_bad_requests_name_the_key(cfg, change, message):
    obs = {"observation/image": np.zeros((16, 16, 3), np.uint8), "observation/wrist_image": np.zeros((16, 16, 3), np.uint8),
           "observation/state": np.zeros(4, np.float32), "prompt": "x"}
    obs.update(change)
    obs = {k: v for k, v in obs.items() if v is not None}
    with pytest.raises(srv.RequestError, match=message):
        srv.observation_messages(cfg, obs, 0, 0)


def test_chunks_are_unnormalised_clipped_and_never_non_finite(cfg):
    v = np.array([[0.0, 0.0, 0.0, 0.0], [2.0, 2.0, 2.0, 2.0], [-9.0, 0.2, 0.2, -0.3]], np.float32)
    a = srv.chunk_to_actions(cfg, v.ravel())
    assert a.shape == (3, 4) and a.dtype == np.float32
    assert np.allclose(a[0], [0.1, 0.0, -0.1, 0.0])
    assert np.allclose(a[1], [1.0, 1.0, 0.9, 1.0])  # clipped to [-1, 1]
    assert np.allclose(a[2], [-1.0, 0.1, 0.0, -0.3])
    v[1, 2] = np.inf
    with pytest.raises(srv.RequestError, match="not finite"):
        srv.chunk_to_actions(cfg, v.ravel())
    with pytest.raises(srv.RequestError, match="expected 3 x 4"):
        srv.chunk_to_actions(cfg, np.zeros(8, np.float32))


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(srv.ConfigError, match="STATS"):
        srv.ServerConfig.from_env({})
    stats = tmp_path / "s.json"
    stats.write_text(json.dumps({"action": {"mean": [0, 0], "std": [1, 1]}}))
    with pytest.raises(srv.ConfigError, match="ACTION_DIM is 4"):
        srv.ServerConfig.from_env({"STATS": str(stats)})
    with pytest.raises(srv.ConfigError, match="PORT"):
        srv.ServerConfig.from_env({"STATS": str(stats), "ACTION_DIM": "2", "PORT": "x"})
