"""Frame sizes on the CAN wire, for the bus load the master, the mock and the bus monitor count."""

from __future__ import annotations


def _frame_bits(dlc: int, extended: bool) -> int:
    """Bits of one data frame on the CAN wire, with worst-case stuffing (+ 3 bits IFS).

    Standard frame: 47 + 8n bits, of which the 34 + 8n from SOF to the CRC are
    subject to stuffing, worst case one stuff bit per 4 (Tindell's bound).
    """
    n = min(dlc, 8)
    if extended:
        return 67 + 8 * n + (54 + 8 * n - 1) // 4
    return 47 + 8 * n + (34 + 8 * n - 1) // 4


# Every frame in and out is counted on both sides of the wire: a table, not the arithmetic.
_BITS = tuple(tuple(_frame_bits(dlc, ext) for dlc in range(16)) for ext in (False, True))


def frame_bits(dlc: int, extended: bool = False) -> int:
    """Bits of one data frame on the CAN wire, with worst-case stuffing (+ 3 bits IFS)."""
    try:
        return _BITS[extended][dlc]
    except (IndexError, TypeError):
        return _frame_bits(dlc, extended)
