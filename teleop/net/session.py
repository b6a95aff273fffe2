"""Zenoh plumbing shared by the zenoh source, the state publisher, `teleop stream --to zenoh:` and `teleop watch`.

Key expressions (docs/FORMATS.md, "Zenoh"): one key prefix per arm, ``PREFIX/target`` carries target-stream-v1
payloads into the run, ``PREFIX/state`` carries the run's state out. A run subscribes to exactly one key (no
wildcards); `teleop watch` may use wildcards in its prefix to watch several arms.

Endpoints are zenoh locators, ``tcp/127.0.0.1:7447``, ``tcp/[::1]:7447``, ``unixsock-stream//tmp/x.sock`` ...
Every session here is a zenoh *peer* with exactly the endpoints it is given: multicast scouting is off unless
asked (``scouting=True``), and nothing listens unless told to (zenoh's own default would listen on every
interface). Gossip scouting keeps zenoh's default (on): it travels only over links already made and lets peers
that meet at a router connect to each other (a peer does not forward one peer's samples to another).
Listening beyond the host warns: the target stream is unauthenticated.

`ZenohNode` is the run's session, its face on the network: it listens on the configured endpoints and, in
addition, on a private unix socket (a fresh 0700 directory) to which the recorder's writer process connects
as a zenoh client; a peer routes its clients' publications, so the state the writer publishes reaches
whoever is connected to the run (or to the router the run connects to).
"""

from __future__ import annotations

import ipaddress
import json
import re
import shutil
import tempfile
import warnings
from dataclasses import dataclass

from teleop.errors import InputError, TeleopError

SCHEME = "zenoh:"
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"   # the run listens here by default (zenoh's usual port, loopback only)
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"  # where `teleop stream` and `teleop watch` connect by default
TARGET_SUFFIX, STATE_SUFFIX = "/target", "/state"
_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
_LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
_FORBIDDEN = set("#? \t\r\n")


def parse_zenoh_url(url: str) -> str:
    """'zenoh:KEY' -> KEY (not yet checked: see check_key)."""
    if not isinstance(url, str) or not url.startswith(SCHEME) or url.startswith(SCHEME + "//"):
        raise InputError(f"expected zenoh:KEY (e.g. zenoh:teleop/arm/target), got {url!r}")
    return url[len(SCHEME):]


def check_key(key: str, what: str = "key", wildcards: bool = False) -> str:
    """A zenoh key expression: '/'-separated non-empty chunks, no '#', '?' or whitespace; wildcards ('*',
    '**', '$*') only when allowed. Returns the key; InputError otherwise."""
    bad = f"{what} {key!r} is not a usable zenoh key expression"
    if not isinstance(key, str) or not key:
        raise InputError(f"{what} must be a non-empty zenoh key expression, got {key!r}")
    chunks = key.split("/")
    if any(not c for c in chunks) or _FORBIDDEN & set(key):
        raise InputError(f"{bad}: chunks separated by single '/', no leading or trailing '/', no '#', '?' "
                         "or spaces")
    if any("*" in c or "$" in c for c in chunks):
        if not wildcards:
            raise InputError(f"{bad}: wildcards are not allowed here (a run has exactly one key per arm)")
        if any(c not in ("*", "**") and "*" in c.replace("$*", "") for c in chunks):
            raise InputError(f"{bad}: a wildcard is a whole chunk ('*', '**') or '$*' inside one")
    return key


def state_prefix(target_key: str, configured: str = "") -> str:
    """The key prefix the run's state goes under: `configured`, else the target key without its trailing
    '/target' (teleop/arm1/target -> teleop/arm1), else the target key itself."""
    if configured:
        return check_key(configured, "zenoh.state_prefix")
    return target_key[: -len(TARGET_SUFFIX)] if target_key.endswith(TARGET_SUFFIX) else target_key


def split_endpoints(text: str, what: str = "endpoints") -> tuple[str, ...]:
    """'tcp/127.0.0.1:7447, tcp/10.0.0.2:7447' -> a tuple of endpoints (checked for the PROTO/ADDRESS form)."""
    eps = tuple(e.strip() for e in (text or "").split(",") if e.strip())
    for e in eps:
        if not _ENDPOINT.match(e):
            raise InputError(f"{what}: {e!r} is not a zenoh endpoint (PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447)")
    return eps


def endpoint_is_local(endpoint: str) -> bool:
    """True when an endpoint can only be reached from this host: a loopback address, 'localhost', or a
    host-local transport (unix socket, pipe, serial). 0.0.0.0, [::], a LAN address or a host name are not."""
    proto, _, addr = endpoint.partition("/")
    if proto in _LOCAL_PROTOCOLS:
        return True
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    host = addr.rsplit(":", 1)[0] if ":" in addr else addr
    host = host.strip("[]").split("%", 1)[0]
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class Endpoints:
    """Where a zenoh session listens and what it connects to; scouting: multicast discovery on the LAN."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    scouting: bool = False

    @classmethod
    def from_config(cls, zc) -> Endpoints:
        """From the [zenoh] section of a teleop.config.Config (cfg.zenoh)."""
        return cls(split_endpoints(zc.listen, "zenoh.listen"), split_endpoints(zc.connect, "zenoh.connect"),
                   bool(zc.multicast_scouting))

    @classmethod
    def client_side(cls, connect=(), listen=(), scouting: bool = False) -> Endpoints:
        """`teleop stream` / `teleop watch`: connect to the run (default tcp/127.0.0.1:7447), listen on nothing."""
        connect = tuple(connect or ())
        listen = tuple(listen or ())
        for e in connect + listen:
            split_endpoints(e, "--connect/--listen")
        if not connect and not listen and not scouting:
            connect = (DEFAULT_CONNECT,)
        return cls(listen, connect, bool(scouting))

    def non_local_listen(self) -> list[str]:
        return [e for e in self.listen if not endpoint_is_local(e)]

    def describe(self) -> str:
        parts = [f"listen {','.join(self.listen)}" if self.listen else "",
                 f"connect {','.join(self.connect)}" if self.connect else "",
                 "scouting on" if self.scouting else ""]
        return "; ".join(p for p in parts if p) or "no endpoints"


def zenoh_config(ep: Endpoints, mode: str = "peer", extra_listen=()):
    """A zenoh.Config with exactly these endpoints (and zenoh's defaults otherwise)."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(list(ep.listen) + list(extra_listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(ep.connect)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(ep.scouting)))
    return c


def open_session(ep: Endpoints, mode: str = "peer", extra_listen=(), who: str = "teleop"):
    """zenoh.open with these endpoints; warns when it listens beyond the host or scouts; TeleopError if zenoh
    refuses (e.g. the port is taken)."""
    import zenoh

    far = ep.non_local_listen()
    if far:
        warnings.warn(f"{who}: zenoh listens beyond this host on {', '.join(far)}: anyone who can reach it can "
                      "send targets (and read the state); the stream is not authenticated", stacklevel=2)
    if ep.scouting:
        warnings.warn(f"{who}: zenoh multicast scouting is on: the session announces itself and connects to the "
                      "peers it discovers on the local network", stacklevel=2)
    try:
        return zenoh.open(zenoh_config(ep, mode, extra_listen))
    except zenoh.ZError as exc:
        raise TeleopError(f"cannot open the zenoh session ({ep.describe()}): {zenoh_error(exc)}") from None


def zenoh_error(exc) -> str:
    """zenoh's error text without the Rust source locations it appends."""
    return re.sub(r"\s+at\s+\S+\.rs:\d+\.?", "", str(exc)).strip()


class ZenohNode:
    """The run's zenoh session: the configured endpoints plus a private unix socket for the writer process
    (`writer_endpoint`, which ZenohStateSink connects to as a client). close() after the writer has stopped."""

    def __init__(self, ep: Endpoints):
        self.endpoints = ep
        self._dir = tempfile.mkdtemp(prefix="teleop-zenoh-")  # 0700: only this user can reach the socket
        self.writer_endpoint = f"unixsock-stream/{self._dir}/writer.sock"
        try:
            self.session = open_session(ep, extra_listen=(self.writer_endpoint,), who="teleop run")
        except BaseException:
            shutil.rmtree(self._dir, ignore_errors=True)
            raise
        self._closed = False

    def close(self) -> None:
        """Close the session and remove the socket's directory (idempotent)."""
        if not self._closed:
            self._closed = True
            try:
                self.session.close()
            finally:
                shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> ZenohNode:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
