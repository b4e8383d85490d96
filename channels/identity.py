"""Vehicle ids: the ids of K vehicles hosted by one process, and ``--id auto`` in containers.

An id is a key chunk (:func:`channels.keys.check_id`): 1-64 letters, digits, ``_`` or ``-``.
"""

from __future__ import annotations

import hashlib
import os
import re
import socket
import struct

ID_OFFSET_ENV = "ARENA_ID_OFFSET"


def hosted_ids(first: str, count: int = 1) -> list[str]:
    """The ids of K hosted vehicles derived from the first: v01, count 3 -> v01, v02, v03."""
    if count < 1:
        raise ValueError("count must be >= 1")
    m = re.fullmatch(r"(.*?)(\d+)", first)
    if m is None:
        return [first] if count == 1 else [f"{first}-{i + 1:02d}" for i in range(count)]
    prefix, num = m.groups()
    width = len(num)
    return [f"{prefix}{int(num) + i:0{width}d}" for i in range(count)]


def id_number(vid: str) -> int:
    """The trailing number of an id (v07 -> 7), else a stable hash of it."""
    m = re.search(r"(\d+)$", vid)
    if m:
        return int(m.group(1))
    return int.from_bytes(hashlib.sha1(vid.encode()).digest()[:4], "little")


def auto_id(hostname: str | None = None, resolve: bool = True, offset: int | None = None) -> str:
    """An id for ``--id auto``, distinct per container without hand editing.

    Docker Compose names replicas ``<project>-<service>-<n>`` (Compose v1: underscores), and its
    embedded DNS server answers the reverse (PTR) lookup of a container's own address with that
    name, so replica n becomes
    ``v<n>`` (two digits): ``docker compose up --scale vehicle=12`` gives v01..v12. The lookup asks
    the resolver of /etc/resolv.conf directly (``gethostbyaddr`` would read /etc/hosts, which
    only knows the container id). Failing that, a hostname ending in digits gives ``v<digits>``,
    anything else the sanitised hostname itself (a container id is unique).

    Replica numbers restart at 1 on every host, so ``offset`` (default: the ``ARENA_ID_OFFSET``
    environment variable, else 0; 0..9999) is added to n: with 16, a second host's replicas are
    v17, v18, ... The sanitised-hostname fallback has no number and ignores it.
    """
    host = hostname or socket.gethostname()
    if offset is None:
        raw = os.environ.get(ID_OFFSET_ENV, "").strip() or "0"
        if not re.fullmatch(r"\d{1,4}", raw):
            raise ValueError(f"{ID_OFFSET_ENV}={raw!r}: expected an integer in 0..9999")
        offset = int(raw)
    if resolve:
        name = replica_name(host)
        m = re.fullmatch(r".*[-_](\d+)", name.split(".")[0]) if name else None
        if m:
            return f"v{int(m.group(1)) + offset:02d}"
    m = re.fullmatch(r"[A-Za-z_\-]*?-?(\d+)", host)
    if m:
        return f"v{int(m.group(1)) + offset:02d}"
    clean = re.sub(r"[^A-Za-z0-9_\-]", "-", host)[:64].strip("-")
    return clean or "v01"


def replica_name(host: str, timeout: float = 1.0) -> str:
    """PTR name of this host's address from the configured DNS server, or ""."""
    try:
        addr = socket.gethostbyname(host)
        if addr.startswith("127."):
            return ""
        ns = None
        with open("/etc/resolv.conf") as f:
            for line in f:
                parts = line.split()
                if len(parts) >= 2 and parts[0] == "nameserver":
                    ns = parts[1]
                    break
        if ns is None:
            return ""
        return ptr_query(ns, addr, timeout)
    except (OSError, ValueError, struct.error, IndexError):
        return ""


def ptr_query(ns: str, addr: str, timeout: float) -> str:
    """A minimal DNS PTR query (RFC 1035) over UDP: the first answer's name, or ""."""
    qname = ".".join(reversed(addr.split("."))) + ".in-addr.arpa"
    qid = os.getpid() & 0xFFFF
    q = struct.pack(">HHHHHH", qid, 0x0100, 1, 0, 0, 0)
    q += b"".join(bytes([len(p)]) + p.encode() for p in qname.split(".")) + b"\0"
    q += struct.pack(">HH", 12, 1)  # PTR, IN
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout)
        s.sendto(q, (ns, 53))
        data, _ = s.recvfrom(2048)
    rid, flags, qd, an = struct.unpack(">HHHH", data[:8])
    if rid != qid or an == 0 or flags & 0x000F:
        return ""

    def name_at(off: int) -> tuple[str, int]:
        labels, jumped, end = [], False, off
        for _ in range(64):
            n = data[off]
            if n == 0:
                off += 1
                break
            if n & 0xC0 == 0xC0:
                if not jumped:
                    end = off + 2
                jumped = True
                off = ((n & 0x3F) << 8) | data[off + 1]
                continue
            labels.append(data[off + 1 : off + 1 + n].decode(errors="replace"))
            off += 1 + n
        return ".".join(labels), (end if jumped else off)

    off = 12
    for _ in range(qd):
        _, off = name_at(off)
        off += 4
    _, off = name_at(off)  # answer owner name
    rtype, _, _, rdlen = struct.unpack(">HHIH", data[off : off + 10])
    if rtype != 12:
        return ""
    name, _ = name_at(off + 10)
    return name
