"""Zenoh configurations of lpvds processes, and opening a session that waits for its router.

Every configuration built here has multicast scouting off and gossip that connects to nothing
(``autoconnect: []``: a process connects to the endpoints it is given, nothing else; gossip stays
on only so that Zenoh can de-duplicate data across region gateways), a 1 s link lease (a worker whose link goes down is
dropped, and its liveliness token with it, within about a second instead of Zenoh's 10 s), and
connection retries every 0.25-1 s.

Peers behind a router: since Zenoh 1.9 a router does not forward between peers of one region
(peers of a region are expected to reach each other directly, which peers that do not listen, or
that sit on different networks, cannot). So lpvds workers and coordinators name their region
(``region_name``: lpvds-worker / lpvds-coordinator) and the lpvds router puts each name in its own
south region (``gateway.south``): the router then routes between workers and coordinators, peer
or client alike. Any other peer or client goes to a third region, as Zenoh's default would.
"""

from __future__ import annotations

import io
import json
import os
import re
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterable

from lpvds.errors import LPVDSError

LEASE_MS = 1000       # link lease announced to the other side: silence longer than this drops the link
KEEP_ALIVE = 4        # keep-alive messages per lease (every 250 ms)
RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
REGIONS = {"worker": "lpvds-worker", "coordinator": "lpvds-coordinator"}
GATEWAY = {"south": [{"filters": [{"region_names": [REGIONS["worker"]]}]},
                     {"filters": [{"region_names": [REGIONS["coordinator"]]}]},
                     {"filters": [{"modes": ["peer", "client"]}]}]}
MODES = ("peer", "client", "router")
#: Zenoh drops a message larger than this while reassembling it, before lpvds sees it: the wire's
#: own limit plus room for Zenoh's framing (its default is 1 GiB)
MAX_MESSAGE_BYTES = 257 * 2**20          # lpvds.wire.MAX_BYTES (256 MiB) + 1 MiB


class ZenohConfigError(LPVDSError, ValueError):
    """A Zenoh configuration (flags or file) that Zenoh refuses; names the file or the flag."""


class ZenohUnreachable(ZenohConfigError):
    """The endpoints to connect to did not answer in the time given."""


def clean_zenoh_error(e: BaseException) -> str:
    """Zenoh's error text without the Rust source locations it carries."""
    text = re.sub(r"\s*at /\S+?\.rs:\d+\.?", "", str(e)).strip()
    return re.sub(r"\s+", " ", text).rstrip(". ") or type(e).__name__


def _check_endpoints(flag: str, endpoints: Iterable[str], tls) -> list[str]:
    out = []
    for ep in endpoints:
        if not isinstance(ep, str) or "/" not in ep:
            raise ZenohConfigError(f"{flag} {ep!r}: an endpoint is PROTOCOL/HOST:PORT, e.g. tcp/127.0.0.1:7447")
        if ep.startswith("tls/") and tls is None:
            raise ZenohConfigError(f"{flag} {ep}: a tls/ endpoint needs --tls DIR --tls-name NAME "
                                   f"(certificates made with `lpvds certs DIR --name NAME`)")
        out.append(ep)
    return out


def config_dict(*, mode: str = "peer", listen: Iterable[str] = (), connect: Iterable[str] = (),
                role: str | None = None, tls=None, acl: dict | None = None) -> dict:
    """The configuration as a dict (see the module docstring).

    role: "worker" or "coordinator" (sets region_name; see above), None otherwise.
    tls: a transport.tls.TlsFiles, for tls/ endpoints with mutual authentication.
    acl: an ``access_control`` section (transport.tls.acl_config), for a router.
    """
    if mode not in MODES:
        raise ZenohConfigError(f"Zenoh mode {mode!r}: one of {', '.join(MODES)}")
    conf = {"mode": mode,
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True, "autoconnect": []}},
            "listen": {"endpoints": _check_endpoints("--listen", listen, tls)},
            "connect": {"endpoints": _check_endpoints("--connect", connect, tls), "retry": dict(RETRY)},
            "transport": {"link": {"tx": {"lease": LEASE_MS, "keep_alive": KEEP_ALIVE},
                                   "rx": {"max_message_size": MAX_MESSAGE_BYTES}}}}
    if role in REGIONS:
        conf["region_name"] = REGIONS[role]
    if mode == "router":
        conf["gateway"] = json.loads(json.dumps(GATEWAY))
    if tls is not None:
        conf["transport"]["link"]["tls"] = tls.check().zenoh_section()
    if acl is not None:
        conf["access_control"] = acl
    return conf


def zenoh_config_json(*, mode: str = "peer", listen: Iterable[str] = (), connect: Iterable[str] = (),
                      role: str | None = None, tls=None, acl: dict | None = None) -> str:
    """config_dict as JSON5 text for zenoh.Config.from_json5."""
    return json.dumps(config_dict(mode=mode, listen=listen, connect=connect, role=role, tls=tls, acl=acl))


def zenoh_config(**kw):
    """config_dict as a zenoh.Config; ZenohConfigError when Zenoh refuses it."""
    import zenoh
    try:
        return zenoh.Config.from_json5(zenoh_config_json(**kw))
    except zenoh.ZError as e:
        raise ZenohConfigError(f"Zenoh configuration: {clean_zenoh_error(e)}") from None


def config_from_file(path: Path | str, *, role: str | None = None, tls=None, acl: dict | None = None):
    """A zenoh.Config from a JSON5 file (see deploy/), with what the file leaves unset filled in
    as config_dict would (region_name, gateway for a router, connection retries)."""
    import zenoh
    path = Path(path)
    if not path.is_file():
        raise ZenohConfigError(f"Zenoh configuration {path} does not exist")
    try:
        conf = zenoh.Config.from_file(str(path))
    except zenoh.ZError as e:
        raise ZenohConfigError(f"Zenoh configuration {path}: {clean_zenoh_error(e)}") from None
    mode = json.loads(conf.get_json("mode")) or "peer"
    fill = {"connect/retry": RETRY}
    if role in REGIONS:
        fill["region_name"] = REGIONS[role]
    try:
        if mode == "router" and (json.loads(conf.get_json("gateway")) or {}).get("south") is None:
            conf.insert_json5("gateway", json.dumps(GATEWAY))
        for key, value in fill.items():
            if json.loads(conf.get_json(key)) is None:
                conf.insert_json5(key, json.dumps(value))
        if tls is not None:
            conf.insert_json5("transport/link/tls", json.dumps(tls.check().zenoh_section()))
        if acl is not None:
            conf.insert_json5("access_control", json.dumps(acl))
    except zenoh.ZError as e:
        raise ZenohConfigError(f"Zenoh configuration {path}: {clean_zenoh_error(e)}") from None
    return conf


def endpoints_of(conf, key: str) -> list[str]:
    """The endpoints of a zenoh.Config's "connect" or "listen" section, as strings."""
    value = json.loads(conf.get_json(f"{key}/endpoints"))
    if isinstance(value, dict):  # per-mode lists
        mode = json.loads(conf.get_json("mode")) or "peer"
        value = value.get(mode, [])
    flat = []
    for v in value or []:
        flat.extend(v.get("locators", []) if isinstance(v, dict) else [v])
    return [str(v) for v in flat]


def _unreachable(message: str) -> bool:
    """Whether Zenoh's open failed because a connect endpoint could not be reached (wait and
    retry) rather than for a reason that retrying cannot fix (bad listen endpoint, port in use)."""
    return "Unable to connect" in message or ("Can not create a new" in message and "listener" not in message)


def _tls_refused(message: str) -> bool:
    return "fatal alert" in message or "invalid peer certificate" in message


def open_session(conf, *, say: Callable[[str], None] = lambda msg: None, stop: threading.Event | None = None,
                 retry_s: float = 0.5, wait: bool = True, timeout: float | None = None):
    """zenoh.open(conf); while its connect endpoints are not reachable yet, say so once (and again
    when the reason changes) and retry every retry_s [s] until they are, or until stop is set
    (then None), or for at most timeout [s] (then ZenohUnreachable). A TLS handshake that the other side refuses (or this side refuses: another CA,
    a name that the certificate does not carry), any other failure, and with wait=False an
    unreachable endpoint too, raise ZenohConfigError.

    Unless conf sets them, connect.timeout_ms is 0 and connect.exit_on_failure true, so that a
    failed first connection is reported here instead of retried silently in the background
    (Zenoh still reconnects by itself after a connection that worked is lost)."""
    import zenoh
    last = None
    deadline = None if timeout is None else time.monotonic() + timeout
    connect = endpoints_of(conf, "connect")
    if connect:
        for key, value in (("connect/timeout_ms", 0), ("connect/exit_on_failure", True)):
            if json.loads(conf.get_json(key)) is None:
                conf.insert_json5(key, json.dumps(value))
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as e:
            reason = clean_zenoh_error(e)
            if _tls_refused(reason):
                hint = (" (the certificate of the side connected to must carry the address or name in the"
                        " endpoint: lpvds certs DIR --name NAME --host NAME=ADDRESS)" if "NotValidForName" in reason else "")
                raise ZenohConfigError(f"{', '.join(connect)}: TLS handshake refused: {reason}{hint}") from None
            if not (wait and connect and _unreachable(reason)):
                raise ZenohConfigError(reason) from None
        os_error = re.search(r"([A-Z][\w ]+) \(os error \d+\)", reason)
        short = os_error.group(1) if os_error else "no connection"
        if deadline is not None and time.monotonic() + retry_s > deadline:
            raise ZenohUnreachable(f"{', '.join(connect)} not reachable within {timeout:g} s ({short})")
        if reason != last:
            say(f"waiting for router {', '.join(connect)}: not reachable yet ({short}); retrying every {retry_s:g} s")
            last = reason
        if stop is not None:
            if stop.wait(retry_s):
                return None
        else:
            time.sleep(retry_s)


_log_lock = threading.Lock()
_log_done = False


def init_zenoh_logging() -> None:
    """Zenoh's own log, only when RUST_LOG asks for it, and then on stderr.

    Zenoh's tracing subscriber writes to file descriptor 1. So fd 1 is pointed at stderr first and
    Python's sys.stdout keeps the original standard output on a duplicate: lpvds's own output (the
    --json document) stays on stdout, Zenoh's lines go to stderr. Without RUST_LOG nothing is set up
    and Zenoh logs nothing."""
    global _log_done
    if not os.environ.get("RUST_LOG"):
        return
    with _log_lock:
        if _log_done:
            return
        import zenoh
        sys.stdout.flush()
        keep = os.dup(1)
        os.dup2(2, 1)
        sys.stdout = io.TextIOWrapper(os.fdopen(keep, "wb", buffering=0), encoding=sys.stdout.encoding or "utf-8",
                                      line_buffering=True, write_through=True)
        zenoh.init_log_from_env_or("error")
        _log_done = True
