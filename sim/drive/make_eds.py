"""Writes ``regolab_drive.eds``, the object dictionary of our simulated CiA 402 axis.

Run ``python -m sim.drive.make_eds`` after changing the table; the EDS is committed.
Data types (CiA 301): 2 INT8, 3 INT16, 4 INT32, 5 UNSIGNED8, 6 UNSIGNED16, 7 UNSIGNED32.
"""

from __future__ import annotations

from nodes.lib.datasets import DRIVE_EDS
from nodes.runtime.atomic import write_text

# index: (name, [(subindex, name, type, access, default, pdo_mappable)]) -- a single
# entry with subindex None is a VAR
VAR = None
OBJECTS: dict[int, tuple[str, list]] = {
    0x1000: ("Device type", [(VAR, "", 7, "ro", "0x00020192", 0)]),
    0x1001: ("Error register", [(VAR, "", 5, "ro", 0, 1)]),
    0x1003: (
        "Pre-defined error field",
        [(0, "Number of errors", 5, "rw", 0, 0)]
        + [(i, f"Standard error field {i}", 7, "ro", 0, 0) for i in range(1, 5)],
    ),
    0x1005: ("COB-ID SYNC", [(VAR, "", 7, "rw", "0x80", 0)]),
    0x1008: ("Manufacturer device name", [(VAR, "", 9, "const", "regolab sim axis", 0)]),
    0x1014: ("COB-ID EMCY", [(VAR, "", 7, "rw", "$NODEID+0x80", 0)]),
    0x1016: (
        "Consumer heartbeat time",
        [(0, "Number of entries", 5, "ro", 1, 0), (1, "Consumer heartbeat time 1", 7, "rw", 0, 0)],
    ),
    0x1017: ("Producer heartbeat time", [(VAR, "", 6, "rw", 100, 0)]),
    0x1018: (
        "Identity",
        [
            (0, "Number of entries", 5, "ro", 4, 0),
            (1, "Vendor-ID", 7, "ro", "0x00000000", 0),
            (2, "Product code", 7, "ro", "0x0000402A", 0),
            (3, "Revision number", 7, "ro", 1, 0),
            (4, "Serial number", 7, "ro", 0, 0),
        ],
    ),
    0x603F: ("Error code", [(VAR, "", 6, "ro", 0, 1)]),
    0x6040: ("Controlword", [(VAR, "", 6, "rw", 0, 1)]),
    0x6041: ("Statusword", [(VAR, "", 6, "ro", 0, 1)]),
    0x605A: ("Quick stop option code", [(VAR, "", 3, "rw", 2, 0)]),
    0x6060: ("Modes of operation", [(VAR, "", 2, "rw", 0, 1)]),
    0x6061: ("Modes of operation display", [(VAR, "", 2, "ro", 0, 1)]),
    0x6062: ("Position demand value", [(VAR, "", 4, "ro", 0, 1)]),
    0x6064: ("Position actual value", [(VAR, "", 4, "ro", 0, 1)]),
    0x6065: ("Following error window", [(VAR, "", 7, "rw", 2000, 0)]),
    0x6066: ("Following error time out", [(VAR, "", 6, "rw", 50, 0)]),
    0x6067: ("Position window", [(VAR, "", 7, "rw", 5, 0)]),
    0x606C: ("Velocity actual value", [(VAR, "", 4, "ro", 0, 1)]),
    0x607A: ("Target position", [(VAR, "", 4, "rw", 0, 1)]),
    0x607C: ("Home offset", [(VAR, "", 4, "rw", 0, 0)]),
    0x607D: (
        "Software position limit",
        [
            (0, "Number of entries", 5, "ro", 2, 0),
            (1, "Min position limit", 4, "rw", 0, 0),
            (2, "Max position limit", 4, "rw", 0, 0),
        ],
    ),
    0x6081: ("Profile velocity", [(VAR, "", 7, "rw", 20000, 1)]),
    0x6083: ("Profile acceleration", [(VAR, "", 7, "rw", 50000, 1)]),
    0x6084: ("Profile deceleration", [(VAR, "", 7, "rw", 50000, 1)]),
    0x6085: ("Quick stop deceleration", [(VAR, "", 7, "rw", 200000, 0)]),
    0x6098: ("Homing method", [(VAR, "", 2, "rw", 17, 0)]),
    0x6099: (
        "Homing speed",
        [
            (0, "Number of entries", 5, "ro", 2, 0),
            (1, "Speed during search for switch", 7, "rw", 50000, 0),
            (2, "Speed during search for zero", 7, "rw", 5000, 0),
        ],
    ),
    0x609A: ("Homing acceleration", [(VAR, "", 7, "rw", 100000, 0)]),
    0x60F4: ("Following error actual value", [(VAR, "", 4, "ro", 0, 1)]),
    0x6502: ("Supported drive modes", [(VAR, "", 7, "ro", "0x00000021", 0)]),
}
_DEFAULT_TPDO = [[0x60410010, 0x60640020], [0x60610008, 0x606C0020], [], []]
_DEFAULT_RPDO = [[0x60400010, 0x607A0020], [0x60600008], [], []]
for n in range(4):
    OBJECTS[0x1400 + n] = (
        f"Receive PDO {n + 1} communication parameter",
        [
            (0, "Highest sub-index supported", 5, "ro", 2, 0),
            (
                1,
                "COB-ID",
                7,
                "rw",
                f"$NODEID+0x{0x200 + 0x100 * n:X}" if n < 2 else f"0x{0x80000200 + 0x100 * n:X}",
                0,
            ),
            (2, "Transmission type", 5, "rw", 255, 0),
        ],
    )
    OBJECTS[0x1600 + n] = (
        f"Receive PDO {n + 1} mapping parameter",
        [(0, "Number of mapped objects", 5, "rw", len(_DEFAULT_RPDO[n]), 0)]
        + [
            (i, f"Mapped object {i}", 7, "rw", f"0x{(_DEFAULT_RPDO[n] + [0] * 4)[i - 1]:08X}", 0)
            for i in range(1, 5)
        ],
    )
    OBJECTS[0x1800 + n] = (
        f"Transmit PDO {n + 1} communication parameter",
        [
            (0, "Highest sub-index supported", 5, "ro", 6, 0),
            (
                1,
                "COB-ID",
                7,
                "rw",
                f"$NODEID+0x{0x180 + 0x100 * n:X}" if n < 2 else f"0x{0x80000180 + 0x100 * n:X}",
                0,
            ),
            (2, "Transmission type", 5, "rw", 255, 0),
            (3, "Inhibit time", 6, "rw", 0, 0),
            (5, "Event timer", 6, "rw", 20 if n < 2 else 0, 0),
            (6, "SYNC start value", 5, "rw", 0, 0),
        ],
    )
    OBJECTS[0x1A00 + n] = (
        f"Transmit PDO {n + 1} mapping parameter",
        [(0, "Number of mapped objects", 5, "rw", len(_DEFAULT_TPDO[n]), 0)]
        + [
            (i, f"Mapped object {i}", 7, "rw", f"0x{(_DEFAULT_TPDO[n] + [0] * 4)[i - 1]:08X}", 0)
            for i in range(1, 5)
        ],
    )


def render() -> str:
    out = [
        "[FileInfo]",
        "FileName=regolab_drive.eds",
        "FileVersion=1",
        "FileRevision=0",
        "EDSVersion=4.0",
        "Description=regolab simulated CiA 402 beam axis",
        "CreatedBy=regolab sim/drive/make_eds.py",
        "",
        "[DeviceInfo]",
        "VendorName=regolab",
        "ProductName=regolab sim axis",
        "ProductNumber=0x402A",
        "BaudRate_500=1",
        "SimpleBootUpSlave=1",
        "Granularity=8",
        "NrOfRXPDO=4",
        "NrOfTXPDO=4",
        "LSS_Supported=0",
        "",
    ]
    mandatory = [0x1000, 0x1001, 0x1018]
    optional = [i for i in sorted(OBJECTS) if i not in mandatory and i < 0x2000 or i >= 0x6000]
    optional = [i for i in optional if i not in mandatory]
    for title, idxs in (("MandatoryObjects", mandatory), ("OptionalObjects", optional)):
        out += [f"[{title}]", f"SupportedObjects={len(idxs)}"]
        out += [f"{k + 1}=0x{i:04X}" for k, i in enumerate(idxs)] + [""]
    for idx in sorted(OBJECTS):
        name, subs = OBJECTS[idx]
        if subs[0][0] is None:
            _, _, dtype, acc, dflt, pdo = subs[0]
            out += [
                f"[{idx:04X}]",
                f"ParameterName={name}",
                "ObjectType=0x7",
                f"DataType=0x{dtype:04X}",
                f"AccessType={acc}",
                f"DefaultValue={dflt}",
                f"PDOMapping={pdo}",
                "",
            ]
            continue
        out += [
            f"[{idx:04X}]",
            f"ParameterName={name}",
            "ObjectType=0x9",
            f"SubNumber={len(subs)}",
            "",
        ]
        for sub, sname, dtype, acc, dflt, pdo in subs:
            out += [
                f"[{idx:04X}sub{sub:X}]",
                f"ParameterName={sname}",
                "ObjectType=0x7",
                f"DataType=0x{dtype:04X}",
                f"AccessType={acc}",
                f"DefaultValue={dflt}",
                f"PDOMapping={pdo}",
                "",
            ]
    return "\n".join(out)


def main() -> int:
    path = write_text(DRIVE_EDS, render())
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
