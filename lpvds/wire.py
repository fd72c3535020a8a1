"""The wire schema between coordinator and subsystem workers: versioned msgpack, never pickle.

A message is a msgpack map ``{"v": VERSION, "type": ..., ...fields}``; arrays travel as
``{"nd": 1, "dtype": "<f8", "shape": [...], "data": bytes}`` (little-endian float64 only).
``decode`` checks the version, the type, every field's presence and kind, each array's dtype and
that its bytes match its shape, and the size limit; anything else is a WireError.

Decoding is bounded before anything large is made: the payload's length is checked first;
msgpack itself refuses strings, binaries, arrays and maps longer than the schema needs
(``max_str_len`` ... ``max_map_len``, no ext types); every map and array msgpack builds is
charged, as it is built, against a budget of Python memory proportional to the payload (so
that a message of 32 MiB of empty maps or small ints is refused after a few kilobytes instead
of taking gigabytes); a declared array shape is multiplied in Python integers and checked
against the limit and the bytes present before any buffer is made.

A ``setup`` and every ``solve`` carry the coordinator's secret for that subsystem: a worker
keeps each solver under (job, subsystem, digest of the secret), so that another session can
neither replace a running job's slice nor query its solver.
This module opens no sockets: it turns dataclasses into bytes and back.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict

import msgpack
import numpy as np

from lpvds.errors import WireError
from lpvds.mixture import Mixture
from lpvds.negotiation import SolveRequest
from lpvds.subsystem import SOLVER_CONSTRAINTS, SolverSettings, SubsystemData, SubsystemSolution

VERSION = 3
MAX_BYTES = 256 * 2**20          # a message above this is refused (a 56-D slice is ~10 MB)
MAX_STR = 2**16                  # job ids, dtypes, keys, settings, layout names
MAX_ARRAY = 2**16                # list lengths: array shapes (≤ 4), a layout's subsystems and indices
MAX_MAP = 64                     # fields of a message, of an array, of the settings
MAX_DIMS = 4
_DTYPES = {"<f8": np.float64}
#: Python memory that decoding may build, as a multiple of the payload's length (plus a floor):
#: binaries cost their length, everything else a few bytes more than its encoding. A layout
#: (decomposition messages only) is lists of small integers: 8 bytes of list slot each.
_BUDGET = {"default": 1.25, "decomposition": 12.0, "model": 12.0}   # a model carries its layout too
_BUDGET_FLOOR = 2**16

#: fields of each message type: name -> kind ("array", "array?", "int", "float", "str", "bool", "map", "bin")
SCHEMA = {
    "decomposition": {"job": "str", "layout": "map"},
    "setup": {"job": "str", "secret": "str", "subsystem": "int", "x": "array", "w": "array", "x_dot": "array",
              "weight": "array", "settings": "map"},
    "solve": {"job": "str", "secret": "str", "attempt": "int", "subsystem": "int", "round": "int", "center": "array",
              "cap": "array?", "P": "array?", "refine_p": "bool"},
    "reply": {"job": "str", "attempt": "int", "subsystem": "int", "round": "int", "status": "str",
              "A": "array", "B": "array",
              "P": "array", "D": "array", "fit": "float", "lmi_max": "float", "solve_s": "float",
              "weights": "array", "means": "array", "precisions_cholesky": "array"},
    "ready": {"job": "str", "subsystem": "int", "K": "int", "setup_s": "float"},
    # a worker's heartbeat while it holds queries (see encode_progress)
    "progress": {"worker": "str", "seq": "int", "handled": "int", "queued": "int", "jobs": "list",
                 "job": "str", "subsystem": "int", "busy_s": "float"},
    # runtime messages (lpvds learn --publish, lpvds runtime; see encode_model and below)
    "model": {"name": "str", "seq": "int", "source": "str", "claims_certified": "bool", "xi": "float",
              "target": "array", "scale": "array", "basis": "array?", "mu": "array", "layout": "map", "parts": "list",
              "speed": "map", "chain": "map", "box": "array", "starts": "array"},
    # a message signed by a coordinator (lpvds.signing): the payload (a model message) and its signature
    "signed": {"payload": "bin", "signature": "bin", "signer": "bin"},
    "target": {"name": "str", "q": "array"},
    "push": {"name": "str", "tau": "array", "duration": "float"},
    "status": {"name": "str", "state": "str", "model_seq": "int", "model_source": "str", "accepted": "int",
               "refused": "int", "sim_time": "float", "steps": "int", "deadline_misses": "int",
               "step_p50_us": "float", "step_p99_us": "float", "q": "array", "target": "array",
               "distance": "float"},
}


def _pack_array(a: np.ndarray) -> dict:
    a = np.asarray(a)
    if a.dtype.kind not in "fiu":
        raise WireError(f"cannot send arrays of dtype {a.dtype}")
    a = a.astype("<f8", copy=False)
    return {"nd": 1, "dtype": a.dtype.str, "shape": list(a.shape), "data": np.ascontiguousarray(a).tobytes()}


def _unpack_array(obj, name: str, writable: bool = True) -> np.ndarray:
    if not isinstance(obj, dict) or obj.get("nd") != 1 or len(obj) != 4:
        raise WireError(f"field {name!r} is not an array")
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dtype not in _DTYPES:
        raise WireError(f"field {name!r}: dtype {dtype!r} not allowed (only {', '.join(_DTYPES)})")
    if (not isinstance(shape, list) or len(shape) > MAX_DIMS
            or not all(type(s) is int and 0 <= s for s in shape)):
        raise WireError(f"field {name!r}: bad shape {shape!r}")
    count = math.prod(shape)            # Python integers: no overflow
    if 8 * count > MAX_BYTES:
        raise WireError(f"field {name!r}: shape {shape} declares {8 * count} bytes, above the {MAX_BYTES}-byte limit")
    if not isinstance(data, bytes):
        raise WireError(f"field {name!r}: data is not bytes")
    if len(data) != 8 * count:
        raise WireError(f"field {name!r}: {len(data)} bytes for shape {shape} (expected {8 * count})")
    a = np.frombuffer(data, dtype=_DTYPES[dtype]).reshape(shape)   # a read-only view of the message's bytes
    return a.copy() if writable else a


class _Budget:
    """Charges every map and list msgpack builds (as it builds it) against ``limit`` bytes of
    Python objects; raises WireError beyond it. Containers nested inside were charged by their
    own hook; scalars are charged by size, except the ones Python shares (None, bools, small ints)."""

    def __init__(self, limit: int):
        self.left = limit

    def _charge(self, container, items) -> None:
        cost = sys.getsizeof(container)
        for v in items:
            if isinstance(v, (str, bytes, float)) or (type(v) is int and not -5 <= v <= 256):
                cost += sys.getsizeof(v)
        self.left -= cost
        if self.left < 0:
            raise WireError("message builds more objects than its size allows (malformed or hostile)")

    def list_hook(self, v: list):
        self._charge(v, v)
        return v

    def object_hook(self, d: dict):
        self._charge(d, [x for kv in d.items() for x in kv])
        return d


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


def decode(payload: bytes, expected: str | tuple[str, ...] | None = None, *, writable: bool = True) -> dict:
    """Bytes → a dict of checked fields (arrays as numpy). ``expected``: the message type(s)
    accepted (None: any). writable=False leaves arrays as read-only views of the decoded bytes (no
    second copy of a large slice: the worker only reads them). Raises WireError, for every
    malformed payload."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("payload is not bytes")
    if len(payload) > MAX_BYTES:
        raise WireError(f"message of {len(payload)} bytes exceeds the {MAX_BYTES}-byte limit")
    allowed = (expected,) if isinstance(expected, str) else expected
    factor = max((_BUDGET.get(k, _BUDGET["default"]) for k in allowed), default=_BUDGET["default"]) \
        if allowed is not None else _BUDGET["default"]
    budget = _Budget(int(factor * len(payload)) + _BUDGET_FLOOR)
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True,
                              max_str_len=MAX_STR, max_bin_len=MAX_BYTES, max_array_len=MAX_ARRAY,
                              max_map_len=MAX_MAP, max_ext_len=0,
                              list_hook=budget.list_hook, object_hook=budget.object_hook)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several unrelated types on corrupt input
        raise WireError(f"not a msgpack message ({type(e).__name__}: {e})") from None
    if not isinstance(msg, dict):
        raise WireError("message is not a map")
    if msg.get("v") != VERSION:
        raise WireError(f"wire version {msg.get('v')!r}, this lpvds speaks {VERSION}")
    kind = msg.get("type")
    if kind not in SCHEMA or (allowed is not None and kind not in allowed):
        raise WireError(f"unexpected message type {kind!r}" + (f" (expected {' or '.join(map(repr, allowed))})"
                                                               if allowed else ""))
    unknown = set(msg) - set(SCHEMA[kind]) - {"v", "type"}
    if unknown:
        raise WireError(f"{kind} message has unknown fields {sorted(map(str, unknown))[:5]}")
    out = {"type": kind}
    checks = {"int": lambda v: type(v) is int, "bool": lambda v: isinstance(v, bool),
              "float": lambda v: isinstance(v, float), "str": lambda v: isinstance(v, str) and len(v) < 256,
              "map": lambda v: isinstance(v, dict), "list": lambda v: isinstance(v, list),
              "bin": lambda v: isinstance(v, bytes)}
    for name, how in SCHEMA[kind].items():
        if name not in msg:
            raise WireError(f"{kind} message lacks field {name!r}")
        value = msg.pop(name)           # frees each binary as soon as its array is made
        if how == "array?" and value is None:
            out[name] = None
        elif how.startswith("array"):
            out[name] = _unpack_array(value, name, writable)
        elif not checks[how](value):
            raise WireError(f"{kind} field {name!r} should be {how}, got {type(value).__name__}")
        else:
            out[name] = value
        del value
    return out


# -- typed helpers --------------------------------------------------------------------------------
def encode_setup(job: str, subsystem: int, data: SubsystemData, settings: SolverSettings, secret: str = "") -> bytes:
    """A setup message: the subsystem's slice x (M, n), w (M, p), x_dot (M, n), weight (n,) and its settings."""
    weight = np.ones(data.x.shape[1]) if data.weight is None else data.weight
    return encode("setup", job=job, secret=secret, subsystem=subsystem, x=data.x, w=data.w, x_dot=data.x_dot,
                  weight=weight, settings=json.loads(json.dumps(asdict(settings))))


_SETTING_KINDS = {"n_components": (int, str), "seed": (int,), "xi_terminal": (float, int, type(None)), "gating": (str,),
                  "mixture": (str,), "p_init": (str,), "k_max": (int,)}
_SETTING_WORDS = {"n_components": ("auto",), "gating": ("inputs", "own"),   # the strings a setting may be
                  "mixture": ("position", "direction"), "p_init": ("lyapunov", "data", "best")}


def setup_fields(m: dict) -> tuple[str, int, SubsystemData, SolverSettings, str]:
    """A decoded setup message's fields → (job, subsystem, data, settings, secret)."""
    x, w, x_dot, weight = m["x"], m["w"], m["x_dot"], m["weight"]
    if x.ndim != 2 or w.ndim != 2 or x_dot.shape != x.shape or len(w) != len(x) or weight.shape != (x.shape[1],):
        raise WireError(f"setup: inconsistent shapes x {x.shape}, w {w.shape}, x_dot {x_dot.shape}, weight {weight.shape}")
    if len(x) < 2 or x.shape[1] < 1:
        raise WireError(f"setup: a slice needs at least two samples and one coordinate, got {x.shape}")
    if not (np.isfinite(x).all() and np.isfinite(w).all() and np.isfinite(x_dot).all() and (weight > 0).all()
            and np.isfinite(weight).all()):
        raise WireError("setup: non-finite data or non-positive weights")
    known = {f for f in SolverSettings.__dataclass_fields__}
    unknown = set(m["settings"]) - known
    if unknown:
        raise WireError(f"setup: unknown settings {sorted(map(str, unknown))}")
    for k, v in m["settings"].items():
        kinds = _SETTING_KINDS.get(k, (float, int))
        if (type(v) not in kinds or (isinstance(v, float) and not np.isfinite(v))
                or (isinstance(v, str) and v not in _SETTING_WORDS.get(k, ()))):
            raise WireError(f"setup: setting {k} = {v!r} is not allowed")
    try:
        settings = SolverSettings(**m["settings"])
    except (TypeError, ValueError) as e:   # ValueError: lpvds.errors.SettingsError, a setting out of its range
        raise WireError(f"setup: bad settings ({e})") from None
    return m["job"], m["subsystem"], SubsystemData(x, w, x_dot, weight), settings, m["secret"]


def decode_setup(payload: bytes) -> tuple[str, int, SubsystemData, SolverSettings, str]:
    """A setup message → (job, subsystem, data, settings, secret), checked (:func:`setup_fields`)."""
    return setup_fields(decode(payload, "setup"))


def encode_request(job: str, attempt: int, r: SolveRequest, secret: str = "") -> bytes:
    """A solve message for request r: center, cap (p + n, p + n), P (n, n) or None."""
    return encode("solve", job=job, secret=secret, attempt=attempt, subsystem=r.subsystem, round=r.round,
                  center=r.center, cap=r.cap, P=r.P, refine_p=r.refine_p)


def request_fields(m: dict) -> tuple[str, int, SolveRequest, str]:
    """A decoded solve message's fields → (job, attempt, request, secret)."""
    m_ = m["center"].shape
    if len(m_) != 2 or m_[0] != m_[1] or (m["cap"] is not None and m["cap"].shape != m_):
        raise WireError(f"solve: center {m_} and cap {None if m['cap'] is None else m['cap'].shape} must be equal squares")
    if m["P"] is not None and (m["P"].ndim != 2 or m["P"].shape[0] != m["P"].shape[1]):
        raise WireError(f"solve: P of shape {m['P'].shape} is not square")
    if not all(a is None or np.isfinite(a).all() for a in (m["center"], m["cap"], m["P"])):
        raise WireError("solve: non-finite center, cap or P")
    r = SolveRequest(m["subsystem"], m["round"], m["center"], m["cap"], m["P"], m["refine_p"])
    return m["job"], m["attempt"], r, m["secret"]


def decode_request(payload: bytes) -> tuple[str, int, SolveRequest, str]:
    """A solve message → (job, attempt, request, secret), checked (:func:`request_fields`)."""
    return request_fields(decode(payload, "solve"))


def encode_solution(job: str, attempt: int, subsystem: int, round_: int, s: SubsystemSolution) -> bytes:
    """A reply: A (K, n, n), B (K, n, p), P (n, n), D (p + n, p + n), fit, lmi_max, solve_s [s] and the mixture."""
    mx = s.mixture
    return encode("reply", job=job, attempt=attempt, subsystem=subsystem, round=round_, status="optimal",
                  A=s.A, B=s.B, P=s.P, D=s.D,
                  fit=s.fit, lmi_max=s.lmi_max, solve_s=s.solve_s, weights=mx.weights, means=mx.means,
                  precisions_cholesky=mx.precisions_cholesky)


def decode_solution(payload: bytes) -> tuple[str, int, int, int, SubsystemSolution]:
    """A reply → (job, attempt, subsystem, round, solution); shapes consistent among themselves
    (whether they fit the subsystem, and the numbers, is :mod:`lpvds.verify`'s to check)."""
    m = decode(payload, "reply")
    if m["status"] != "optimal":
        raise WireError(f"reply: status {m['status']!r}")
    A, B, P, D = m["A"], m["B"], m["P"], m["D"]
    if A.ndim != 3 or A.shape[1] != A.shape[2]:
        raise WireError(f"reply: A has shape {A.shape}, expected (K, n, n)")
    K, n = A.shape[:2]
    p = D.shape[0] - n if D.ndim == 2 else -1
    if B.shape != (K, n, p) or P.shape != (n, n) or D.shape != (n + p, n + p):
        raise WireError(f"reply: inconsistent shapes A {A.shape}, B {B.shape}, P {P.shape}, D {D.shape}")
    w, mu, U = m["weights"], m["means"], m["precisions_cholesky"]
    g = mu.shape[1] if mu.ndim == 2 and mu.shape[1] in (n, n + p) else n   # γ of x (n) or of (x, w) (n + p)
    if w.shape != (K,) or mu.shape != (K, g) or U.shape != (K, g, g):
        raise WireError(f"reply: mixture shapes {w.shape}, {mu.shape}, {U.shape} do not match K={K}, n={n} "
                        f"(or n + p = {n + p} when gated on the inputs)")
    sol = SubsystemSolution(A, B, P, D, m["fit"], m["lmi_max"], m["solve_s"], mixture=Mixture(w, mu, U))
    return m["job"], m["attempt"], m["subsystem"], m["round"], sol


def encode_decomposition(job: str, layout) -> bytes:
    """The job's layout (``Layout.to_dict()``: n and each subsystem's owns/reads)."""
    return encode("decomposition", job=job, layout=layout.to_dict())


def decode_decomposition(payload: bytes):
    """A decomposition message → (job, Layout); a layout that is not valid is a WireError."""
    from lpvds.errors import LayoutError
    from lpvds.layout import Layout
    m = decode(payload, "decomposition")
    try:
        return m["job"], Layout.from_dict(m["layout"])
    except LayoutError as e:
        raise WireError(f"decomposition: {e}") from None


def encode_ready(job: str, subsystem: int, K: int, setup_s: float) -> bytes:
    """A worker's "set up" message: the subsystem's K components, fitted in setup_s [s]."""
    return encode("ready", job=job, subsystem=subsystem, K=K, setup_s=setup_s)


def decode_ready(payload: bytes) -> tuple[str, int, int, float]:
    """A ready message → (job, subsystem, K ≥ 1, setup_s ≥ 0 finite)."""
    m = decode(payload, "ready")
    if m["K"] < 1 or not (np.isfinite(m["setup_s"]) and m["setup_s"] >= 0):
        raise WireError(f"ready: K = {m['K']}, setup_s = {m['setup_s']!r}")
    return m["job"], m["subsystem"], m["K"], m["setup_s"]


# -- runtime messages: a certified model, targets, pushes, status ----------------------------------
#: the parts of one subsystem in a model message: name -> number of dimensions
MODEL_PART = {"weights": 1, "means": 2, "precisions_cholesky": 3, "A": 3, "B": 3, "P": 2, "D": 2}
MAX_PUSH_TORQUE = 200.0     # [N·m] per joint: a push above this is refused
MAX_PUSH_S = 2.0            # [s]


def encode_model(name: str, seq: int, model, *, box, starts, source: str = "") -> bytes:
    """A model (:class:`lpvds.model.Model`) as a ``model`` message published under ``name``.

    seq: the publisher's number for it (``lpvds learn --publish`` uses the time in ms); box (2, n):
    the sampling box of the certificate check (lo, hi) [data units]; starts (S, n): the demos'
    start states. The publisher's verdict travels as ``claims_certified`` only: a receiver checks
    the certificate itself (:func:`lpvds.certificate.check`)."""
    parts = [{"weights": _pack_array(p.mixture.weights), "means": _pack_array(p.mixture.means),
              "precisions_cholesky": _pack_array(p.mixture.precisions_cholesky), "A": _pack_array(p.A),
              "B": _pack_array(p.B), "P": _pack_array(p.P), "D": _pack_array(p.D)} for p in model.parts]
    # the speed factor as its own arrays (SpeedFactor.to_arrays, the model file's speed.* fields); {}: σ ≡ 1
    speed = {} if model.speed is None else {k: _pack_array(v) for k, v in model.speed.to_arrays().items()}
    return encode("model", name=name, seq=seq, source=str(source)[-200:], claims_certified=model.certified,
                  xi=model.xi, target=model.scaling.target, scale=model.scaling.scale, mu=model.mu,
                  basis=model.scaling.basis,
                  layout=model.layout.to_dict(), parts=parts, speed=speed,
                  chain=(model.provenance or {}).get("chain") or {}, box=np.asarray(box, float), starts=np.asarray(starts, float).reshape(-1, model.n))


def model_fields(m: dict):
    """A decoded model message → (name, seq, model, box (lo, hi), starts (S, n), source).

    Every shape is checked against the layout (as :meth:`lpvds.model.Model.load` checks a file),
    every number finite, scales and mixture weights positive, the box non-degenerate (lo < hi);
    WireError otherwise. Whether the model is *stable* is not checked here: that is the
    receiver's certificate check."""
    from lpvds.errors import LayoutError
    from lpvds.layout import Layout
    from lpvds.model import Model, SubsystemModel
    from lpvds.preprocessing import Scaling, basis_problem
    from lpvds.speed import SpeedFactor

    try:
        layout = Layout.from_dict(m["layout"])
    except (LayoutError, ValueError, TypeError) as e:
        raise WireError(f"model: bad layout ({e})") from None
    n, N = layout.n, len(layout.subsystems)
    for key, shape in (("target", (n,)), ("scale", (n,)), ("mu", (N,)), ("box", (2, n))):
        if m[key].shape != shape:
            raise WireError(f"model: {key} has shape {m[key].shape}, the layout needs {shape}")
    if m["starts"].ndim != 2 or m["starts"].shape[1] != n or len(m["starts"]) < 1:
        raise WireError(f"model: starts has shape {m['starts'].shape}, expected (S ≥ 1, {n})")
    if len(m["parts"]) != N:
        raise WireError(f"model: {len(m['parts'])} parts for a layout of {N} subsystems")
    parts = []
    for i, (sub, raw) in enumerate(zip(layout.subsystems, m["parts"])):
        if not isinstance(raw, dict) or set(raw) != set(MODEL_PART):
            raise WireError(f"model: part {i} must be a map of exactly {', '.join(MODEL_PART)}")
        a = {k: _unpack_array(raw[k], f"parts[{i}].{k}") for k in MODEL_PART}
        K, ni, pi = len(a["weights"]), sub.n, sub.p
        d = a["means"].shape[1] if a["means"].ndim == 2 and a["means"].shape[1] in (ni, ni + pi) else ni
        want = {"weights": (K,), "means": (K, d), "precisions_cholesky": (K, d, d), "A": (K, ni, ni),
                "B": (K, ni, pi), "P": (ni, ni), "D": (ni + pi, ni + pi)}
        for k, shape in want.items():
            if a[k].shape != shape:
                raise WireError(f"model: part {i} field {k} has shape {a[k].shape}, expected {shape}")
        if K < 1 or not (a["weights"] > 0).all():
            raise WireError(f"model: part {i} needs K ≥ 1 positive mixture weights")
        if not (np.abs(np.diagonal(a["precisions_cholesky"], axis1=1, axis2=2)) > 0).all():
            raise WireError(f"model: part {i} has a singular mixture precision factor")
        bad = [k for k, v in a.items() if not np.isfinite(v).all()]
        if bad:
            raise WireError(f"model: part {i} has non-finite values in {', '.join(bad)}")
        parts.append(SubsystemModel(Mixture(a["weights"], a["means"], a["precisions_cholesky"]),
                                    a["A"], a["B"], a["P"], a["D"]))
    for key in ("target", "scale", "mu", "box", "starts"):
        if not np.isfinite(m[key]).all():
            raise WireError(f"model: {key} has non-finite values")
    if not (m["scale"] > 0).all():
        raise WireError("model: scale has non-positive values")
    if m["basis"] is not None and (problem := basis_problem(m["basis"], n)):
        raise WireError(f"model: basis {problem}")
    if not SOLVER_CONSTRAINTS["xi"].holds(m["xi"]):
        raise WireError(f"model: xi = {m['xi']!r} (a decay rate > 0)")
    lo, hi = m["box"]
    if not (lo < hi).all():
        raise WireError("model: box must have lo < hi in every coordinate")
    speed = None
    if m["speed"]:
        if len(m["speed"]) > 8 or not all(isinstance(k, str) and k.startswith("speed.") for k in m["speed"]):
            raise WireError("model: speed must map at most 8 names speed.* to arrays")
        arrays = {k: _unpack_array(v, k) for k, v in m["speed"].items()}
        if not all(np.isfinite(v).all() for v in arrays.values()):
            raise WireError("model: the speed factor has non-finite values")
        try:
            speed = SpeedFactor.from_arrays(arrays)
        except (KeyError, ValueError, TypeError) as e:
            raise WireError(f"model: bad speed factor ({e})") from None
    provenance = {"box": [lo.tolist(), hi.tolist()], "starts": m["starts"].tolist(), "source": m["source"]}
    if m["chain"]:   # in a grasp's coordinates (lpvds.chain): its free joints are the state
        from lpvds.chain import ChainSpec
        from lpvds.errors import DataError
        try:
            spec = ChainSpec.from_dict(m["chain"], "model: chain")
            free = [spec.joints.index(j) for j in spec.state]
            if len(free) != n or not np.allclose(spec.q_target[free], m["target"], atol=1e-9, rtol=0.0):
                raise DataError(f"model: chain: its {len(free)} free joints' attractor is not the model's target")
        except DataError as e:
            raise WireError(str(e)) from None
        provenance["chain"] = spec.to_dict()
    model = Model(Scaling(m["target"], m["scale"], m["basis"]), layout, parts, m["mu"], float(m["xi"]),
                  provenance=provenance, speed=speed)
    return m["name"], m["seq"], model, (lo.copy(), hi.copy()), m["starts"], m["source"]


def decode_model(payload: bytes):
    """A model message → (name, seq, model, box, starts, source); see :func:`model_fields`."""
    return model_fields(decode(payload, "model"))


def encode_signed(payload: bytes, signer) -> bytes:
    """``payload`` (a message) wrapped with its signature by ``signer`` (:class:`lpvds.signing.Signer`)."""
    signature, cert_pem = signer.sign_bytes(payload)
    return encode("signed", payload=bytes(payload), signature=signature, signer=cert_pem)


def encode_target(name: str, q) -> bytes:
    """A new attractor q (n,) [rad] for the runtime ``name``."""
    return encode("target", name=name, q=np.asarray(q, float))


def decode_target(payload: bytes, n: int) -> tuple[str, np.ndarray]:
    """A target message → (name, q (n,)), finite; WireError otherwise."""
    m = decode(payload, "target")
    if m["q"].shape != (n,) or not np.isfinite(m["q"]).all():
        raise WireError(f"target: q must be {n} finite joint values, got shape {m['q'].shape}")
    return m["name"], m["q"]


def encode_push(name: str, tau, duration: float) -> bytes:
    """An external torque tau (n,) [N·m] applied for ``duration`` [s] from its arrival."""
    return encode("push", name=name, tau=np.asarray(tau, float), duration=duration)


def decode_push(payload: bytes, n: int) -> tuple[str, np.ndarray, float]:
    """A push message → (name, tau (n,) [N·m], duration [s]); |tau| ≤ MAX_PUSH_TORQUE,
    0 < duration ≤ MAX_PUSH_S."""
    m = decode(payload, "push")
    tau, dur = m["tau"], m["duration"]
    if tau.shape != (n,) or not np.isfinite(tau).all() or np.abs(tau).max(initial=0) > MAX_PUSH_TORQUE:
        raise WireError(f"push: tau must be {n} finite torques of at most {MAX_PUSH_TORQUE:g} N·m, "
                        f"got shape {tau.shape}")
    if not (np.isfinite(dur) and 0 < dur <= MAX_PUSH_S):
        raise WireError(f"push: duration {dur!r} s (0 < duration ≤ {MAX_PUSH_S:g})")
    return m["name"], tau, dur


def encode_status(**fields) -> bytes:
    """The runtime's status (see SCHEMA["status"])."""
    return encode("status", **fields)


def decode_status(payload: bytes) -> dict:
    """A status message → its fields (see SCHEMA["status"])."""
    return decode(payload, "status")


# -- worker heartbeats -------------------------------------------------------------------------------
MAX_PROGRESS_BYTES = 8192     # a heartbeat is a few hundred bytes
MAX_PROGRESS_JOBS = 32


def encode_progress(worker: str, seq: int, handled: int, queued: int, jobs, job: str = "", subsystem: int = -1,
                    busy_s: float = 0.0) -> bytes:
    """A worker's heartbeat: ``handled`` queries answered so far, ``queued`` waiting, ``jobs`` the
    tags of the jobs whose queries it holds (queued or being answered, at most MAX_PROGRESS_JOBS;
    a tag is what the coordinator attached to its query, never the job id), and the one it is
    working on: ``job`` (its tag) and ``subsystem`` ("" and -1 when none) for ``busy_s`` [s]."""
    return encode("progress", worker=worker, seq=seq, handled=handled, queued=queued,
                  jobs=[str(j)[:64] for j in list(jobs)[:MAX_PROGRESS_JOBS]], job=job, subsystem=subsystem,
                  busy_s=busy_s)


def decode_progress(payload: bytes) -> dict:
    """A heartbeat → its fields, checked (size first, then the schema, then each value)."""
    if len(payload) > MAX_PROGRESS_BYTES:
        raise WireError(f"progress message of {len(payload)} bytes (at most {MAX_PROGRESS_BYTES})")
    m = decode(payload, "progress")
    jobs = m["jobs"]
    if len(jobs) > MAX_PROGRESS_JOBS or not all(isinstance(j, str) and len(j) <= 64 for j in jobs):
        raise WireError(f"progress: jobs must be at most {MAX_PROGRESS_JOBS} strings of at most 64 characters")
    if min(m["seq"], m["handled"], m["queued"]) < 0 or m["subsystem"] < -1 \
            or not (np.isfinite(m["busy_s"]) and m["busy_s"] >= 0):
        raise WireError("progress: negative counts or a bad busy time")
    return m
