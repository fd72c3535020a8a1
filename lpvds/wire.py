"""The wire schema between coordinator and subsystem workers: versioned msgpack, never pickle.

A message is a msgpack map ``{"v": VERSION, "type": ..., ...fields}``; arrays travel as
``{"nd": 1, "dtype": "<f8", "shape": [...], "data": bytes}`` (little-endian float64 or int64
only). ``decode`` checks the version, the type, every field's presence and kind, each array's
dtype and that its bytes match its shape, and the size limit; anything else is a WireError.
This module opens no sockets: it turns dataclasses into bytes and back.
"""

from __future__ import annotations

import json
from dataclasses import asdict

import msgpack
import numpy as np

from lpvds.errors import WireError
from lpvds.mixture import Mixture
from lpvds.negotiation import SolveRequest
from lpvds.subsystem import SolverSettings, SubsystemData, SubsystemSolution

VERSION = 1
MAX_BYTES = 256 * 2**20          # a message above this is refused (a 56-D slice is ~10 MB)
_DTYPES = {"<f8": np.float64, "<i8": np.int64}

#: fields of each message type: name -> kind ("array", "array?", "int", "float", "str", "bool", "map")
SCHEMA = {
    "decomposition": {"job": "str", "layout": "map"},
    "setup": {"job": "str", "subsystem": "int", "x": "array", "w": "array", "x_dot": "array",
              "weight": "array", "settings": "map"},
    "solve": {"job": "str", "attempt": "int", "subsystem": "int", "round": "int", "center": "array",
              "cap": "array?", "P": "array?", "refine_p": "bool"},
    "reply": {"job": "str", "attempt": "int", "subsystem": "int", "round": "int", "status": "str",
              "A": "array", "B": "array",
              "P": "array", "D": "array", "fit": "float", "lmi_max": "float", "solve_s": "float",
              "weights": "array", "means": "array", "precisions_cholesky": "array"},
    "ready": {"job": "str", "subsystem": "int", "K": "int", "setup_s": "float"},
}


def _pack_array(a: np.ndarray) -> dict:
    a = np.asarray(a)
    if a.dtype.kind == "f":
        a = a.astype("<f8", copy=False)
    elif a.dtype.kind in "iu":
        a = a.astype("<i8", copy=False)
    else:
        raise WireError(f"cannot send arrays of dtype {a.dtype}")
    return {"nd": 1, "dtype": a.dtype.str, "shape": list(a.shape), "data": np.ascontiguousarray(a).tobytes()}


def _unpack_array(obj, name: str) -> np.ndarray:
    if not isinstance(obj, dict) or obj.get("nd") != 1:
        raise WireError(f"field {name!r} is not an array")
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dtype not in _DTYPES:
        raise WireError(f"field {name!r}: dtype {dtype!r} not allowed (only {', '.join(_DTYPES)})")
    if not isinstance(shape, list) or not all(isinstance(s, int) and 0 <= s < 2**31 for s in shape) or len(shape) > 4:
        raise WireError(f"field {name!r}: bad shape {shape!r}")
    if not isinstance(data, bytes):
        raise WireError(f"field {name!r}: data is not bytes")
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if len(data) != 8 * count:
        raise WireError(f"field {name!r}: {len(data)} bytes for shape {shape} (expected {8 * count})")
    # copy: arrays decoded from bytes are read-only views otherwise
    return np.frombuffer(data, dtype=_DTYPES[dtype]).reshape(shape).copy()


def encode(kind: str, **fields) -> bytes:
    """One message of type ``kind`` (a key of SCHEMA) as bytes."""
    spec = SCHEMA[kind]
    msg = {"v": VERSION, "type": kind}
    for name, how in spec.items():
        value = fields[name]
        if how.startswith("array"):
            msg[name] = None if value is None else _pack_array(value)
        elif how == "float":
            msg[name] = float(value)
        elif how == "int":
            msg[name] = int(value)
        elif how == "bool":
            msg[name] = bool(value)
        else:
            msg[name] = value
    out = msgpack.packb(msg, use_bin_type=True)
    if len(out) > MAX_BYTES:
        raise WireError(f"{kind} message of {len(out)} bytes exceeds the {MAX_BYTES}-byte limit")
    return out


def decode(payload: bytes, expected: str | None = None) -> dict:
    """Bytes → a dict of checked fields (arrays as numpy, writable). Raises WireError."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("payload is not bytes")
    if len(payload) > MAX_BYTES:
        raise WireError(f"message of {len(payload)} bytes exceeds the {MAX_BYTES}-byte limit")
    try:
        msg = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True, max_bin_len=MAX_BYTES)
    except Exception as e:  # msgpack raises several unrelated types on corrupt input
        raise WireError(f"not a msgpack message ({type(e).__name__}: {e})") from None
    if not isinstance(msg, dict):
        raise WireError("message is not a map")
    if msg.get("v") != VERSION:
        raise WireError(f"wire version {msg.get('v')!r}, this lpvds speaks {VERSION}")
    kind = msg.get("type")
    if kind not in SCHEMA or (expected is not None and kind != expected):
        raise WireError(f"unexpected message type {kind!r}" + (f" (expected {expected!r})" if expected else ""))
    out = {"type": kind}
    checks = {"int": lambda v: isinstance(v, int) and not isinstance(v, bool), "bool": lambda v: isinstance(v, bool),
              "float": lambda v: isinstance(v, float), "str": lambda v: isinstance(v, str) and len(v) < 256,
              "map": lambda v: isinstance(v, dict)}
    for name, how in SCHEMA[kind].items():
        if name not in msg:
            raise WireError(f"{kind} message lacks field {name!r}")
        value = msg[name]
        if how == "array?" and value is None:
            out[name] = None
        elif how.startswith("array"):
            out[name] = _unpack_array(value, name)
        elif not checks[how](value):
            raise WireError(f"{kind} field {name!r} should be {how}, got {type(value).__name__}")
        else:
            out[name] = value
    return out


# -- typed helpers --------------------------------------------------------------------------------
def encode_setup(job: str, subsystem: int, data: SubsystemData, settings: SolverSettings) -> bytes:
    weight = np.ones(data.x.shape[1]) if data.weight is None else data.weight
    return encode("setup", job=job, subsystem=subsystem, x=data.x, w=data.w, x_dot=data.x_dot, weight=weight,
                  settings=json.loads(json.dumps(asdict(settings))))


def decode_setup(payload: bytes) -> tuple[str, int, SubsystemData, SolverSettings]:
    m = decode(payload, "setup")
    x, w, x_dot, weight = m["x"], m["w"], m["x_dot"], m["weight"]
    if x.ndim != 2 or w.ndim != 2 or x_dot.shape != x.shape or len(w) != len(x) or weight.shape != (x.shape[1],):
        raise WireError(f"setup: inconsistent shapes x {x.shape}, w {w.shape}, x_dot {x_dot.shape}, weight {weight.shape}")
    if len(x) < 2 or x.shape[1] < 1:
        raise WireError(f"setup: a slice needs at least two samples and one coordinate, got {x.shape}")
    if not (np.isfinite(x).all() and np.isfinite(w).all() and np.isfinite(x_dot).all() and (weight > 0).all()):
        raise WireError("setup: non-finite data or non-positive weights")
    known = {f for f in SolverSettings.__dataclass_fields__}
    unknown = set(m["settings"]) - known
    if unknown:
        raise WireError(f"setup: unknown settings {sorted(unknown)}")
    try:
        settings = SolverSettings(**m["settings"])
    except TypeError as e:
        raise WireError(f"setup: bad settings ({e})") from None
    return m["job"], m["subsystem"], SubsystemData(x, w, x_dot, weight), settings


def encode_request(job: str, attempt: int, r: SolveRequest) -> bytes:
    return encode("solve", job=job, attempt=attempt, subsystem=r.subsystem, round=r.round, center=r.center,
                  cap=r.cap, P=r.P, refine_p=r.refine_p)


def decode_request(payload: bytes) -> tuple[str, int, SolveRequest]:
    m = decode(payload, "solve")
    m_ = m["center"].shape
    if len(m_) != 2 or m_[0] != m_[1] or (m["cap"] is not None and m["cap"].shape != m_):
        raise WireError(f"solve: center {m_} and cap {None if m['cap'] is None else m['cap'].shape} must be equal squares")
    if m["P"] is not None and (m["P"].ndim != 2 or m["P"].shape[0] != m["P"].shape[1]):
        raise WireError(f"solve: P of shape {m['P'].shape} is not square")
    return m["job"], m["attempt"], SolveRequest(m["subsystem"], m["round"], m["center"], m["cap"], m["P"], m["refine_p"])


def encode_solution(job: str, attempt: int, subsystem: int, round_: int, s: SubsystemSolution) -> bytes:
    mx = s.mixture
    return encode("reply", job=job, attempt=attempt, subsystem=subsystem, round=round_, status="optimal",
                  A=s.A, B=s.B, P=s.P, D=s.D,
                  fit=s.fit, lmi_max=s.lmi_max, solve_s=s.solve_s, weights=mx.weights, means=mx.means,
                  precisions_cholesky=mx.precisions_cholesky)


def decode_solution(payload: bytes) -> tuple[str, int, int, int, SubsystemSolution]:
    m = decode(payload, "reply")
    A, B, P, D = m["A"], m["B"], m["P"], m["D"]
    if A.ndim != 3 or A.shape[1] != A.shape[2]:
        raise WireError(f"reply: A has shape {A.shape}, expected (K, n, n)")
    K, n = A.shape[:2]
    p = D.shape[0] - n if D.ndim == 2 else -1
    if B.shape != (K, n, p) or P.shape != (n, n) or D.shape != (n + p, n + p):
        raise WireError(f"reply: inconsistent shapes A {A.shape}, B {B.shape}, P {P.shape}, D {D.shape}")
    w, mu, U = m["weights"], m["means"], m["precisions_cholesky"]
    if w.shape != (K,) or mu.shape != (K, n) or U.shape != (K, n, n):
        raise WireError(f"reply: mixture shapes {w.shape}, {mu.shape}, {U.shape} do not match K={K}, n={n}")
    sol = SubsystemSolution(A, B, P, D, m["fit"], m["lmi_max"], m["solve_s"], mixture=Mixture(w, mu, U))
    return m["job"], m["attempt"], m["subsystem"], m["round"], sol


def encode_decomposition(job: str, layout) -> bytes:
    """The job's layout (``Layout.to_dict()``: n and each subsystem's owns/reads)."""
    return encode("decomposition", job=job, layout=layout.to_dict())


def decode_decomposition(payload: bytes):
    from lpvds.errors import LayoutError
    from lpvds.layout import Layout
    m = decode(payload, "decomposition")
    try:
        return m["job"], Layout.from_dict(m["layout"])
    except LayoutError as e:
        raise WireError(f"decomposition: {e}") from None


def encode_ready(job: str, subsystem: int, K: int, setup_s: float) -> bytes:
    return encode("ready", job=job, subsystem=subsystem, K=K, setup_s=setup_s)


def zenoh_config_json(*, mode: str = "peer", listen: list[str] = (), connect: list[str] = ()) -> str:
    """JSON5 for zenoh.Config.from_json5: multicast scouting off, explicit endpoints only
    (the default configuration would listen on and advertise every interface)."""
    conf = {"mode": mode, "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
            "listen": {"endpoints": list(listen)}, "connect": {"endpoints": list(connect)}}
    return json.dumps(conf)
