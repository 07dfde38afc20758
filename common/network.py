"""Who can reach a rig: launch.yaml's `network:` key, turned into the Zenoh session config.

`local` (the default) keeps the rig on one machine. Every session listens on 127.0.0.1
only, multicast scouting is off, and the processes meet on the loopback ports 7448-7455:
each session takes the first free one as a listener of its own and connects to all the
others, retrying for as long as it runs. Whoever holds a port is found by everyone;
when the holders exit, the next session to open takes a freed port and the survivors
connect to it. Peers learn each other's loopback endpoints through these links (Zenoh's
gossip) and talk directly. No router is started by hand, and no UDP socket is opened:
with Zenoh's multicast scouting, even on `lo`, the scout socket is bound to 0.0.0.0 and
follows any Hello it receives, so one datagram from another machine would make a
process connect out to it.

`lan` uses the `zenoh:` section as Zenoh reads it (its defaults: listen on every
interface, multicast scouting), and requires credentials: Zenoh's usrpwd authentication
(`teledemo router --users`) or mutual TLS. `allow_unauthenticated: true` waives that and
is warned about at every start.
"""

from __future__ import annotations

import copy
import ipaddress
import logging

MEETING_PORTS = range(7448, 7456)
# A connector retries a port nobody holds this often, so a port taken over is found soon.
_RETRY = "retry_period_init_ms=250;retry_period_max_ms=1000"
LOCAL_LISTEN = {"endpoints": ["tcp/127.0.0.1:0"]}
LOCAL_CONNECT = {"endpoints": [f"tcp/127.0.0.1:{port}#{_RETRY}" for port in MEETING_PORTS]}
NETWORKS = ("local", "lan")
_LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe")  # files on this machine
_ENCRYPTED_PROTOCOLS = ("tls", "quic")

log = logging.getLogger("teledemo.network")
_warned = False


class NetworkError(ValueError):
    """launch.yaml's `network:` and `zenoh:` keys do not fit together."""


def nested(section: dict) -> dict:
    """The `zenoh:` map with slash paths (`transport/auth/usrpwd/user`) spread into
    nested maps, as Zenoh itself reads them."""
    out: dict = {}
    for key, value in section.items():
        node = out
        parts = str(key).strip("/").split("/")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise NetworkError(f"zenoh.{key}: {part} is not a map")
        if isinstance(value, dict):
            merged = node.setdefault(parts[-1], {})
            if not isinstance(merged, dict):
                raise NetworkError(f"zenoh.{key}: set twice")
            merged.update(nested(value))
        else:
            node[parts[-1]] = value
    return out


def _get(section: dict, path: str, default=None):
    node = section
    for part in path.split("/"):
        if not isinstance(node, dict) or part not in node:
            return default
        node = node[part]
    return node


def _endpoints(section: dict, what: str) -> list[str]:
    value = _get(section, f"{what}/endpoints", [])
    if isinstance(value, dict):  # Zenoh's per-mode form: {router: [...], peer: [...]}
        return [str(e) for eps in value.values() for e in (eps or [])]
    if not isinstance(value, list):
        raise NetworkError(f"zenoh.{what}.endpoints: expected a list of endpoints")
    return [str(e) for e in value]


def is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (`tcp/127.0.0.1:7447#...`) stays on this machine."""
    protocol, _, address = endpoint.split("#")[0].split("?")[0].partition("/")
    if protocol in _LOCAL_PROTOCOLS:
        return True
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _multicast_on(section: dict) -> bool:
    """Zenoh's default is on, in peer and router mode."""
    return _get(section, "scouting/multicast/enabled", True) is not False


def local_section(zenoh_section: dict) -> dict:
    """The session config of a `network: local` rig: the given keys, plus the loopback
    meeting point for what they leave unset. Raises NetworkError for a key that would
    reach beyond this machine."""
    section = copy.deepcopy(zenoh_section)
    tree = nested(section)
    mode = tree.get("mode", "peer")
    if "mode" not in tree:
        section["mode"] = "peer"
    if mode != "client" and "listen" not in tree:
        section["listen"] = copy.deepcopy(LOCAL_LISTEN)
    if "connect" not in tree:
        section["connect"] = copy.deepcopy(LOCAL_CONNECT)
    if _get(tree, "scouting/multicast/enabled") is None:
        section["scouting/multicast/enabled"] = False
    hint = "network: local keeps the rig on this machine (network: lan reaches others)"
    tree = nested(section)
    for what in ("listen", "connect"):
        for endpoint in _endpoints(tree, what):
            if not is_loopback(endpoint):
                raise NetworkError(f"zenoh.{what}.endpoints: {endpoint} is not loopback; {hint}")
    if _multicast_on(tree):
        raise NetworkError(f"zenoh.scouting.multicast.enabled: true; {hint}")
    return section


def meeting_candidates(section: dict) -> list[dict]:
    """The sections to try opening in turn: for the loopback meeting point, one holding
    each meeting port as a listener (and not connecting to it), then one holding none;
    for any other section, that section alone."""
    if section.get("listen") != LOCAL_LISTEN or section.get("connect") != LOCAL_CONNECT:
        return [section]
    out = []
    for port, own in zip(MEETING_PORTS, LOCAL_CONNECT["endpoints"], strict=True):
        candidate = copy.deepcopy(section)
        candidate["listen"]["endpoints"].append(f"tcp/127.0.0.1:{port}")
        candidate["connect"]["endpoints"].remove(own)
        out.append(candidate)
    return [*out, section]


def unauthenticated(zenoh_section: dict) -> str:
    """Why a `network: lan` rig with this `zenoh:` section would admit sessions with no
    credentials, or "" when it does not."""
    tree = nested(zenoh_section)
    usrpwd = _get(tree, "transport/auth/usrpwd", {})
    if isinstance(usrpwd, dict) and usrpwd.get("user") and usrpwd.get("password"):
        return ""
    if _get(tree, "transport/link/tls/enable_mtls") is not True:
        return "zenoh: has no transport.auth.usrpwd user and password, nor transport.link.tls.enable_mtls"
    mode = tree.get("mode", "peer")
    if mode != "client" and "listen" not in tree:
        return "zenoh.listen.endpoints is unset, so Zenoh also listens on plain tcp"
    ends = _endpoints(tree, "listen") + _endpoints(tree, "connect")
    plain = [e for e in ends if e.split("/")[0] not in _ENCRYPTED_PROTOCOLS]
    if plain:
        return f"{', '.join(plain)} in zenoh.listen or zenoh.connect is not tls/"
    if mode != "client" and _multicast_on(tree):
        return "zenoh.scouting.multicast is on, and a scouted plain tcp peer would be joined"
    return ""


def session_section(zenoh_section: dict, network: str, allow_unauthenticated: bool) -> dict:
    """The Zenoh section every session of the rig opens with. Raises NetworkError naming
    the keys when `network: lan` has no credentials and no `allow_unauthenticated`."""
    if network not in NETWORKS:
        raise NetworkError(f"network: {network!r} is not one of {', '.join(NETWORKS)}")
    if network == "local":
        return local_section(zenoh_section)
    why = unauthenticated(zenoh_section)
    if why and not allow_unauthenticated:
        raise NetworkError(
            f"network: lan needs credentials, but {why}. Configure zenoh.transport.auth."
            "usrpwd (user, password; dictionary_file where it listens, as for `teledemo "
            "router --users`) or mutual TLS (zenoh.transport.link.tls with enable_mtls, "
            "tls/ endpoints only, multicast scouting off), or set allow_unauthenticated: "
            "true to let anyone on the network publish to this rig (README: Several machines)"
        )
    return copy.deepcopy(zenoh_section)


def warn_if_open(zenoh_section: dict, network: str, where: str) -> None:
    """Once per process: say loudly that a `lan` rig without credentials takes commands
    from anyone who reaches it."""
    global _warned
    if _warned or network != "lan":
        return
    why = unauthenticated(zenoh_section)
    if why:
        _warned = True
        log.warning(
            "%s: network: lan with allow_unauthenticated: true: ANYONE on the network can "
            "join this rig and publish robot/command, robot/estop and episode control (%s)",
            where,
            why,
        )
