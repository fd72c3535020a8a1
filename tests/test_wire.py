"""The wire schema: round trips, and every malformed payload answered with a WireError."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lpvds import wire
from lpvds.errors import WireError
from lpvds.mixture import Mixture
from lpvds.negotiation import SolveRequest
from lpvds.subsystem import SolverSettings, SubsystemData, SubsystemSolution

RNG = np.random.default_rng(0)
DATA = SubsystemData(RNG.normal(size=(20, 2)), RNG.normal(size=(20, 3)), RNG.normal(size=(20, 2)), np.array([1.0, 2.0]))
REQUEST = SolveRequest(1, 3, np.eye(5), -np.eye(5), 2 * np.eye(2), True)
SOLUTION = SubsystemSolution(RNG.normal(size=(4, 2, 2)), RNG.normal(size=(4, 2, 3)), np.eye(2), np.eye(5), 0.1, -1e-3, 0.01,
                             mixture=Mixture(np.full(4, 0.25), RNG.normal(size=(4, 2)), np.tile(np.eye(2), (4, 1, 1))))
VALID = [wire.encode_setup("job", 1, DATA, SolverSettings()), wire.encode_request("job", 2, REQUEST),
         wire.encode_solution("job", 2, 1, 3, SOLUTION), wire.encode_ready("job", 1, 4, 0.2)]
DECODERS = [wire.decode_setup, wire.decode_request, wire.decode_solution, wire.decode]


def test_round_trips():
    job, i, data, s = wire.decode_setup(VALID[0])
    assert (job, i, s) == ("job", 1, SolverSettings())
    np.testing.assert_array_equal(data.w, DATA.w)
    data.x[0, 0] = 1.0  # decoded arrays are writable copies
    job, attempt, r = wire.decode_request(VALID[1])
    assert (job, attempt, r.subsystem, r.round, r.refine_p) == ("job", 2, 1, 3, True)
    np.testing.assert_array_equal(r.cap, REQUEST.cap)
    *_, sol = wire.decode_solution(VALID[2])
    np.testing.assert_array_equal(sol.B, SOLUTION.B)
    np.testing.assert_array_equal(sol.mixture.means, SOLUTION.mixture.means)


def _edit(payload: bytes, **change) -> bytes:
    msg = msgpack.unpackb(payload, raw=False)
    msg.update(change)
    return msgpack.packb(msg, use_bin_type=True)


@pytest.mark.parametrize("payload, match", [
    (_edit(VALID[1], v=2), "version"),
    (_edit(VALID[1], type="shutdown"), "type"),
    (_edit(VALID[1], center={"nd": 1, "dtype": "|O", "shape": [1], "data": b"\0" * 8}), "dtype"),
    (_edit(VALID[1], center={"nd": 1, "dtype": "<f8", "shape": [5, 5], "data": b"\0" * 8}), "bytes"),
    (_edit(VALID[1], attempt="2"), "attempt"),
    (_edit(VALID[1], center=wire._pack_array(np.eye(4))), "center"),
    (VALID[1][:-7], "msgpack"),
    (b"", "msgpack"),
])
def test_malformed_requests(payload, match):
    with pytest.raises(WireError, match=match):
        wire.decode_request(payload)


def test_size_limit(monkeypatch):
    monkeypatch.setattr(wire, "MAX_BYTES", 100)
    with pytest.raises(WireError, match="limit"):
        wire.decode(VALID[0])
    with pytest.raises(WireError, match="limit"):
        wire.encode_setup("job", 0, DATA, SolverSettings())


def test_pickle_is_never_accepted():
    import pickle
    with pytest.raises(WireError):
        wire.decode(pickle.dumps({"v": 1, "type": "solve"}))


def _decode_all(payload: bytes) -> None:
    for dec in DECODERS:
        try:
            dec(payload)
        except WireError:
            pass


@settings(max_examples=5000, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.binary(max_size=2048))
def test_random_payloads_never_crash(payload):
    _decode_all(payload)


@settings(max_examples=5000, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from(VALID), st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=8),
       st.integers(0, 10**6))
def test_mutated_payloads_never_crash(payload, flips, cut):
    b = bytearray(payload)
    for pos, val in flips:
        b[pos % len(b)] = val
    _decode_all(bytes(b[: max(1, cut % (len(b) + 1))]))


def test_decomposition_round_trip_and_rejection():
    from lpvds.layout import groups
    lay = groups(7, [[0, 1, 2], [3, 4], [5, 6]])
    job, back = wire.decode_decomposition(wire.encode_decomposition("job", lay))
    assert job == "job" and back.to_dict() == lay.to_dict()
    bad = wire.encode("decomposition", job="job", layout={"n": 3, "subsystems": [{"owns": [0]}, {"owns": [0]}]})
    with pytest.raises(WireError, match="owned"):
        wire.decode_decomposition(bad)
