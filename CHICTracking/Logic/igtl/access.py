"""Who may do what over the network: peer address sets, OpenIGTLink roles, the one target owner.

Peers are identified by their IP address only (docs/design.md §5, docs/security.md): nothing on
an OpenIGTLink link authenticates a sender, so an address set is as strong as the network that
carries it. An IPv4 peer seen through a dual-stack socket (``::ffff:10.0.0.5``) counts as its IPv4
address.

- `PeerSet`: IP addresses and networks (``10.0.0.5``, ``10.0.0.0/24``, ``::1``; ``0.0.0.0/0`` and
  ``::/0`` for anyone), `LOOPBACK` (127.0.0.0/8 and ::1) the default of every list;
- `PeerRoles`: the `serve` roles -- ``clients`` may connect and receive what is broadcast,
  ``images`` may also send IMAGE, ``targets`` may also send TargetToScanner and RELEASE_TARGET,
  ``operators`` may also send STRING CHIC_OPERATOR (approve a robot phase, halt, retract);
  a peer in any role may connect; one in ``clients`` only is *receive-only* (`receive_only`);
- `TargetOwner`: the first peer whose target was taken owns the target until it disconnects or
  releases it; another peer's target is refused meanwhile.
"""
from __future__ import annotations

import ipaddress
import threading
from dataclasses import dataclass, field

from ..core.errors import ConfigurationError

_Network = ipaddress.IPv4Network | ipaddress.IPv6Network


def peer_ip(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    """The IP address of a socket peer's host string (IPv4-mapped IPv6 as IPv4); None if it is not
    an IP address (a Unix socket, a name)."""
    try:
        address = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return None
    mapped = getattr(address, "ipv4_mapped", None)
    return mapped if mapped is not None else address


@dataclass(frozen=True)
class PeerSet:
    """IP networks a peer address is checked against (`host in peers`)."""
    networks: tuple[_Network, ...]

    @classmethod
    def parse(cls, texts) -> PeerSet:
        """From ``IP`` or ``IP/PREFIX`` strings; a `PeerSet` is returned as it is. Raises
        ConfigurationError naming the first one that is neither."""
        if isinstance(texts, PeerSet):
            return texts
        networks = []
        for text in texts:
            try:
                networks.append(ipaddress.ip_network(str(text).strip(), strict=False))
            except ValueError:
                raise ConfigurationError(f"not an IP address or network: {text!r}") from None
        return cls(tuple(networks))

    def __contains__(self, host) -> bool:
        address = peer_ip(str(host))
        return address is not None and any(address in network for network in self.networks)

    def __str__(self) -> str:
        return " ".join(str(n) for n in self.networks) or "nobody"


LOOPBACK = PeerSet.parse(["127.0.0.0/8", "::1"])


@dataclass(frozen=True)
class PeerRoles:
    """The OpenIGTLink roles of `serve` (each a `PeerSet`, loopback by default)."""
    clients: PeerSet = LOOPBACK   # may connect and receive poses, corrections, STATUS
    images: PeerSet = LOOPBACK    # ... and send IMAGE
    targets: PeerSet = LOOPBACK   # ... and send TargetToScanner and RELEASE_TARGET
    operators: PeerSet = LOOPBACK  # ... and send CHIC_OPERATOR (the robot procedure's approvals)

    def may_connect(self, host) -> bool:
        return host in self.clients or host in self.images or host in self.targets or host in self.operators

    def receive_only(self, host) -> bool:
        """A peer that may connect but send nothing we act on (the transport keeps the last slots
        from it)."""
        return host in self.clients and not (host in self.images or host in self.targets or host in self.operators)

    def __contains__(self, host) -> bool:
        # the transport's allow-list test: who may connect at all
        return self.may_connect(host)


@dataclass
class TargetOwner:
    """The one peer the current target belongs to (thread-safe). Keys are whatever identifies a
    connection (the server uses the connection object); ``describe`` names it for STATUS texts."""
    _owner: object = None
    _name: str = ""
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def other_than(self, key) -> str | None:
        """The owner's name when a peer other than `key` owns the target, else None."""
        with self._lock:
            return self._name if self._owner is not None and self._owner is not key else None

    def take(self, key, name: str) -> bool:
        """Make `key` the owner (after its target was taken); True when that is a change."""
        with self._lock:
            changed = self._owner is not key
            self._owner, self._name = key, name
            return changed

    def release(self, key) -> bool:
        """End `key`'s ownership; False (nothing changes) when `key` is not the owner."""
        with self._lock:
            if self._owner is None or self._owner is not key:
                return False
            self._owner, self._name = None, ""
            return True

    @property
    def name(self) -> str:
        """The owner's name, "" when nobody owns the target."""
        with self._lock:
            return self._name
