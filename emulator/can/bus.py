"""The bus factory: python-can buses for the emulator and the HIL scripts.

``virtual`` (python-can's in-process bus, timestamps preserved so frames keep their simulated time)
is the embedded default; ``socketcan`` needs a kernel CAN interface (``vcan0``); ``udp_multicast``
opens only inside a network namespace other than the init one, since outside one its datagrams go out
on the default route to whatever listens on the group.
"""

from __future__ import annotations

import enum
import os

from emulator.can.errors import CanConfigError

DEFAULT_VIRTUAL_CHANNEL = "nestrelay"
DEFAULT_MULTICAST_GROUP = "239.74.163.2"  # python-can's IPv4 group: a fresh namespace's lo carries IPv4 multicast
# What a fresh network namespace (unshare -n) needs before udp_multicast works in it: lo up, multicast
# on, and a route for the IPv4 multicast range.
NETNS_MULTICAST_SETUP = ("ip link set lo up", "ip link set lo multicast on", "ip route add 224.0.0.0/4 dev lo")


class BusKind(enum.Enum):
    VIRTUAL = "virtual"
    SOCKETCAN = "socketcan"
    UDP_MULTICAST = "udp_multicast"

    @classmethod
    def parse(cls, text: str) -> BusKind:
        try:
            return cls(text)
        except ValueError:
            raise CanConfigError(f"unknown bus {text!r} (expected one of {', '.join(k.value for k in cls)})") from None


def _net_ns(pid: int | str) -> str:
    return os.readlink(f"/proc/{pid}/ns/net")


def _parent(pid: int) -> int:
    with open(f"/proc/{pid}/stat", encoding="ascii") as f:
        return int(f.read().rsplit(")", 1)[1].split()[1])


def host_net_ns() -> tuple[str, str]:
    """(the init network namespace, how it was found). /proc/1/ns/net where readable; where it is not
    (a sandbox that hides pid 1), the namespace of the oldest ancestor of this process that can be
    read, which is the host's unless every readable ancestor already shares a private one (and then
    udp_multicast is refused: the safe side)."""
    try:
        return _net_ns(1), "pid 1"
    except OSError:
        pass
    found = None
    pid = os.getpid()
    while pid > 1:
        try:
            found = (_net_ns(pid), f"ancestor pid {pid}")
            pid = _parent(pid)
        except (OSError, ValueError, IndexError):
            break
    if found is None:
        raise CanConfigError("udp_multicast refused: cannot read any process's network namespace in /proc")
    return found


def require_private_net_ns() -> str:
    """This process's network namespace if it is not the host's; CanConfigError otherwise."""
    try:
        own = _net_ns("self")
    except OSError as exc:
        raise CanConfigError(f"udp_multicast refused: cannot read /proc/self/ns/net ({exc})") from None
    host, how = host_net_ns()
    if own == host:
        raise CanConfigError(f"udp_multicast refused: this process is in the host's network namespace {own} "
                             f"(that of {how}); run it in a namespace of its own (unshare -n)")
    return own


def open_bus(kind: BusKind, channel: str | None = None, **kw):
    """A python-can bus (``can.BusABC``) of ``kind``. ``channel``: the virtual bus's name (default
    ``nestrelay``), the SocketCAN interface (required, e.g. ``vcan0``) or the multicast group (default
    DEFAULT_MULTICAST_GROUP; the namespace needs NETNS_MULTICAST_SETUP). ``kw`` go to ``can.Bus``."""
    import can

    if kind is BusKind.VIRTUAL:
        kw.setdefault("preserve_timestamps", True)
        return can.Bus(interface="virtual", channel=channel or DEFAULT_VIRTUAL_CHANNEL, **kw)
    if kind is BusKind.SOCKETCAN:
        if not channel:
            raise CanConfigError("bus socketcan needs a channel (a CAN interface such as vcan0)")
        try:
            return can.Bus(interface="socketcan", channel=channel, **kw)
        except (OSError, can.CanError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
            raise CanConfigError(f"socketcan channel {channel}: cannot open it ({why})") from None
    if kind is BusKind.UDP_MULTICAST:
        require_private_net_ns()
        group = channel or DEFAULT_MULTICAST_GROUP
        try:
            return can.Bus(interface="udp_multicast", channel=group, **kw)
        except (OSError, can.CanError) as exc:
            cause = f": {exc.__cause__}" if exc.__cause__ else ""
            raise CanConfigError(f"udp_multicast group {group}: cannot open it ({exc}{cause}; in a fresh "
                                 f"namespace run first: {'; '.join(NETNS_MULTICAST_SETUP)})") from None
    raise ValueError(f"unknown bus kind {kind!r}")
