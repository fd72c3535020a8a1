"""The wire schema: round trips, and every malformed payload answered with a WireError."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fuzzing import examples  # noqa: E402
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
SECRET = "5e" * 16
VALID = [wire.encode_setup("job", 1, DATA, SolverSettings(), SECRET), wire.encode_request("job", 2, REQUEST, SECRET),
         wire.encode_solution("job", 2, 1, 3, SOLUTION), wire.encode_ready("job", 1, 4, 0.2)]
DECODERS = [wire.decode_setup, wire.decode_request, wire.decode_solution, wire.decode]


def test_round_trips():
    job, i, data, s, secret = wire.decode_setup(VALID[0])
    assert (job, i, s, secret) == ("job", 1, SolverSettings(), SECRET)
    np.testing.assert_array_equal(data.w, DATA.w)
    data.x[0, 0] = 1.0  # decoded arrays are writable copies
    job, attempt, r, secret = wire.decode_request(VALID[1])
    assert (job, attempt, r.subsystem, r.round, r.refine_p, secret) == ("job", 2, 1, 3, True, SECRET)
    np.testing.assert_array_equal(r.cap, REQUEST.cap)
    *_, sol = wire.decode_solution(VALID[2])
    np.testing.assert_array_equal(sol.B, SOLUTION.B)
    np.testing.assert_array_equal(sol.mixture.means, SOLUTION.mixture.means)


def _edit(payload: bytes, **change) -> bytes:
    msg = msgpack.unpackb(payload, raw=False)
    msg.update(change)
    return msgpack.packb(msg, use_bin_type=True)


@pytest.mark.parametrize("payload, match", [
    (_edit(VALID[1], v=99), "version"),
    (_edit(VALID[1], v=1), "version"),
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


@settings(max_examples=examples(5000), deadline=None, suppress_health_check=list(HealthCheck))
@given(st.binary(max_size=2048))
def test_random_payloads_never_crash(payload):
    _decode_all(payload)


@settings(max_examples=examples(5000), deadline=None, suppress_health_check=list(HealthCheck))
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


# -- limits before allocation ----------------------------------------------------------------------
def _array_header(n: int) -> bytes:
    return b"\xdd" + n.to_bytes(4, "big")


def _bomb(kind: str, size: int) -> bytes:
    """A message of about ``size`` bytes made to cost memory when decoded naively (built as bytes:
    building it as Python objects would itself take gigabytes)."""
    head = msgpack.packb({"v": wire.VERSION, "type": "setup"})[1:]          # two fields, without the map header
    inner = {"maps": b"\xdc\xff\xff" + b"\x80" * 65535,                       # 65535 empty maps
             "ints": b"\xdc\xff\xff" + b"\x01" * 65535,                       # 65535 small ints
             "floats": b"\xdc\xff\xff" + b"\xcb" + b"\x3f\xf0" + b"\0" * 6 * 1 + (b"\xcb\x3f\xf0" + b"\0" * 6) * 65534,
             "strs": b"\xdc\xff\xff" + b"\xa2ab" * 65535}[kind]
    count = max(1, size // len(inner))
    return b"\x83" + head + msgpack.packb("x") + _array_header(count) + inner * count


@pytest.mark.parametrize("kind", ["maps", "ints", "floats", "strs"])
def test_hostile_structures_are_refused_early(kind):
    payload = _bomb(kind, 4 * 2**20)
    with pytest.raises(WireError, match="objects|max_"):
        wire.decode(payload)


@pytest.mark.parametrize("shape", [[2**31] * 4, [2**62, 2**62], [2**63, 0, 2**63], [True, 2], [-1, 2], [1, 2, 3, 4, 5]])
def test_declared_shapes_never_overflow_or_allocate(shape):
    bad = _edit(VALID[2], A={"nd": 1, "dtype": "<f8", "shape": shape, "data": b"\0" * 8})
    with pytest.raises(WireError, match="shape|limit|bytes"):
        wire.decode_solution(bad)


def test_deep_nesting_and_ext_types_are_wire_errors():
    for payload in (b"\x91" * 100_000 + b"\xc0", msgpack.packb(msgpack.ExtType(1, b"x" * 100)),
                    _edit(VALID[3], extra=1), msgpack.packb({"v": wire.VERSION, "type": "ready", 1: 2})):
        with pytest.raises(WireError):
            wire.decode_ready(payload)


def test_a_56d_slice_still_travels():
    rng = np.random.default_rng(1)
    M = 20_000   # 7 owned, 49 read coordinates: ~10 MB
    data = SubsystemData(rng.normal(size=(M, 7)), rng.normal(size=(M, 49)), rng.normal(size=(M, 7)), np.ones(7))
    payload = wire.encode_setup("j" * 32, 3, data, SolverSettings(), SECRET)
    assert len(payload) > 9e6
    job, i, back, _, secret = wire.decode_setup(payload)
    assert (job, i, secret) == ("j" * 32, 3, SECRET)
    np.testing.assert_array_equal(back.w, data.w)


# -- the coordinator's side: replies, fuzzed, then verified -------------------------------------------
from lpvds.verify import ReplyRejected, verify_solution  # noqa: E402

READY = wire.encode_ready("job", 1, 4, 0.2)


def _coordinator_side(payload: bytes) -> None:
    """What ZenohSubsystems does with a reply: decode, then verify; only WireError/ReplyRejected."""
    try:
        wire.decode_ready(payload)
    except WireError:
        pass
    try:
        *_, sol = wire.decode_solution(payload)
    except WireError:
        return
    try:
        verify_solution(sol, DATA, SolverSettings(), REQUEST)
    except ReplyRejected:
        pass


@settings(max_examples=examples(4000), deadline=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from([VALID[2], READY]),
       st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=8), st.integers(0, 10**6))
def test_mutated_replies_never_crash_the_coordinator(payload, flips, cut):
    b = bytearray(payload)
    for pos, val in flips:
        b[pos % len(b)] = val
    _coordinator_side(bytes(b[: max(1, cut % (len(b) + 1))]))


_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(allow_nan=True),
                     st.text(max_size=8), st.binary(max_size=64))
_values = st.recursive(_scalars, lambda c: st.one_of(st.lists(c, max_size=6),
                                                      st.dictionaries(st.text(max_size=6), c, max_size=6)), max_leaves=30)
_array = st.fixed_dictionaries({"nd": st.sampled_from([1, 2]), "dtype": st.sampled_from(["<f8", "<i8", "|O"]),
                                "shape": st.lists(st.integers(-1, 2**40), max_size=5),
                                "data": st.binary(max_size=256).map(lambda b: b[: len(b) // 8 * 8])})


@settings(max_examples=examples(3000), deadline=None, suppress_health_check=list(HealthCheck))
@given(st.dictionaries(st.sampled_from(list(wire.SCHEMA["reply"]) + ["x"]), st.one_of(_values, _array), max_size=20))
def test_structured_replies_never_crash_the_coordinator(fields):
    real = msgpack.unpackb(VALID[2], raw=False)
    real.update(fields)
    _coordinator_side(msgpack.packb(real, use_bin_type=True))


@settings(max_examples=examples(3000), deadline=None, suppress_health_check=list(HealthCheck))
@given(st.binary(max_size=512))
def test_random_replies_never_crash_the_coordinator(payload):
    _coordinator_side(payload)


def test_numeric_edits_of_a_reply_are_rejected_by_verification():
    """NaN, inf and out-of-range numbers decode (they are well-formed) and verification refuses them."""
    for field, value in (("A", np.full((4, 2, 2), np.nan)), ("P", np.full((2, 2), np.inf)), ("fit", float("nan")),
                         ("weights", -np.ones(4))):
        payload = _edit(VALID[2], **{field: wire._pack_array(value) if isinstance(value, np.ndarray) else value})
        *_, sol = wire.decode_solution(payload)
        with pytest.raises(ReplyRejected):
            verify_solution(sol, DATA, SolverSettings(), REQUEST)


def test_honest_answers_pass_and_forged_ones_fail_verification():
    """A real solve passes; the same answer with A − 5I (LMIs still hold: more stable), a fit
    misreported, a budget exceeded, or another mixture fails, each naming the cause."""
    from dataclasses import replace
    from lpvds.subsystem import SubsystemSolver
    from lpvds.verify import SetupReference
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, size=(300, 2))
    w = rng.uniform(-1, 1, size=(300, 1))
    data = SubsystemData(x, w, -x + 0.1 * w, np.array([1.0, 0.5]))
    settings_ = SolverSettings(n_components=2, xi_terminal=2.0)
    solver = SubsystemSolver(data, settings_)
    cap = np.diag([0.5, -0.2, -0.2])
    req = SolveRequest(0, 1, cap, cap)
    honest = solver.solve(cap, None, cap)
    ref = SetupReference({solver.K})
    assert verify_solution(honest, data, settings_, req, ref) < 0
    assert verify_solution(honest, data, settings_, req, ref) < 0      # the reference now holds its mixture
    forged = {"fit": replace(honest, A=honest.A - 5 * np.eye(2)),
              "fit ": replace(honest, fit=honest.fit * 1.01),
              "budget": replace(honest, D=honest.D + 0.1 * np.eye(3)),
              "mixture": replace(honest, mixture=Mixture(honest.mixture.weights[::-1].copy(),
                                                         honest.mixture.means[::-1].copy(),
                                                         honest.mixture.precisions_cholesky[::-1].copy())),
              "LMI": replace(honest, A=honest.A + 5 * np.eye(2)),
              "non-finite": replace(honest, B=honest.B * np.nan)}
    for cause, sol in forged.items():
        with pytest.raises(ReplyRejected, match=cause.strip()):
            verify_solution(sol, data, settings_, req, ref)



def test_zenoh_drops_oversized_messages_before_the_decoder_sees_them():
    """Every configuration lpvds builds or ships caps Zenoh's reassembly just above the wire's limit."""
    import json
    from pathlib import Path

    import zenoh

    from lpvds.transport.zenoh_config import MAX_MESSAGE_BYTES, config_dict
    assert wire.MAX_BYTES < MAX_MESSAGE_BYTES <= wire.MAX_BYTES + 2**21
    assert config_dict()["transport"]["link"]["rx"]["max_message_size"] == MAX_MESSAGE_BYTES
    deploy = Path(__file__).resolve().parents[1] / "deploy"
    files = sorted(deploy.glob("*.json5"))
    assert files
    for f in files:
        got = json.loads(zenoh.Config.from_file(str(f)).get_json("transport/link/rx/max_message_size"))
        assert got == MAX_MESSAGE_BYTES, f.name
