"""Bus time of classical CAN frames, worst-case bit stuffing (pure arithmetic, no I/O).

Why: python-can's virtual buses (in-process `virtual`, the userspace hub) model no
arbitration and no bit time, so the time a cycle would occupy a real 1 Mbit/s bus must be
computed. The daemon uses this to refuse loop rates the bus cannot carry; the hub uses
`BusLoadMeter` to report load "as if" it were a real bus.

Frame length (Davis et al., "CAN schedulability analysis refuted, revisited"):
bits = g + 8·s + 13 + ⌊(g + 8·s − 1)/4⌋ with g = 34 for 11-bit IDs (CAN 2.0A) and g = 54 for
29-bit IDs (2.0B), s = data bytes. The 13 bits (CRC delimiter, ACK, EOF, intermission) are not
stuffed; the rest may gain one stuff bit per 4 bits in the worst case.
"""

from __future__ import annotations

from drivers.protocol import DLC, STATUS_EVERY_SYNCS

MAX_DLC = 8
_STUFFED_HEADER_BITS = {False: 34, True: 54}  # stuffable overhead bits: 11-bit / 29-bit ID
_UNSTUFFED_TAIL_BITS = 13


def frame_bits(dlc: int, *, extended: bool = False) -> int:
    """Worst-case stuffed length in bits of one classical data frame with `dlc` data bytes."""
    if not 0 <= dlc <= MAX_DLC:
        raise ValueError(f"classical CAN DLC must be 0..{MAX_DLC}, got {dlc}")
    stuffable = _STUFFED_HEADER_BITS[extended] + 8 * dlc
    return stuffable + _UNSTUFFED_TAIL_BITS + (stuffable - 1) // 4


def frame_time_s(dlc: int, bitrate_bps: float, *, extended: bool = False) -> float:
    """Worst-case time one frame occupies the bus, in seconds."""
    if bitrate_bps <= 0:
        raise ValueError(f"bitrate must be positive, got {bitrate_bps}")
    return frame_bits(dlc, extended=extended) / bitrate_bps


def cycle_bits(n_modules: int, status_every: int = STATUS_EVERY_SYNCS) -> float:
    """Average worst-case bits of one cycle: SYNC + N·FEEDBACK + N·CURRENT_CMD + N·STATUS/status_every.

    `status_every=0` means no periodic STATUS. Average, because STATUS comes every k-th cycle.
    """
    if n_modules < 0:
        raise ValueError(f"n_modules must be >= 0, got {n_modules}")
    if status_every < 0:
        raise ValueError(f"status_every must be >= 0 (0 = never), got {status_every}")
    per_module = float(frame_bits(DLC["FEEDBACK"]) + frame_bits(DLC["CURRENT_CMD"]))
    if status_every:
        per_module += frame_bits(DLC["STATUS"]) / status_every
    return frame_bits(DLC["SYNC"]) + n_modules * per_module


def cycle_time_s(n_modules: int, bitrate_bps: float, status_every: int = STATUS_EVERY_SYNCS) -> float:
    """Average worst-case bus time of one control cycle for `n_modules`, in seconds."""
    if bitrate_bps <= 0:
        raise ValueError(f"bitrate must be positive, got {bitrate_bps}")
    return cycle_bits(n_modules, status_every) / bitrate_bps


def cycle_load_fraction(
    n_modules: int, rate_hz: float, bitrate_bps: float, status_every: int = STATUS_EVERY_SYNCS
) -> float:
    """Bus load (0..1+, may exceed 1 = does not fit) of running the cycle at `rate_hz`."""
    return cycle_time_s(n_modules, bitrate_bps, status_every) * rate_hz


class BusLoadMeter:
    """Accumulates frames (by DLC) and turns them into bus-busy time and load.

    Not thread-safe: one owner adds, anyone may read the integers.
    """

    def __init__(self, bitrate_bps: float = 1_000_000) -> None:
        if bitrate_bps <= 0:
            raise ValueError(f"bitrate must be positive, got {bitrate_bps}")
        self.bitrate_bps = bitrate_bps
        self.frames = 0
        self.bits = 0
        self.frames_by_dlc = [0] * (MAX_DLC + 1)
        self._bits_by_dlc = {
            ext: [frame_bits(d, extended=ext) for d in range(MAX_DLC + 1)] for ext in (False, True)
        }

    def add(self, dlc: int, count: int = 1, *, extended: bool = False) -> None:
        """Record `count` frames of `dlc` data bytes."""
        if not 0 <= dlc <= MAX_DLC:
            raise ValueError(f"classical CAN DLC must be 0..{MAX_DLC}, got {dlc}")
        self.frames += count
        self.frames_by_dlc[dlc] += count
        self.bits += count * self._bits_by_dlc[extended][dlc]

    @property
    def busy_s(self) -> float:
        """Time the recorded frames would occupy the bus, in seconds."""
        return self.bits / self.bitrate_bps

    def load(self, elapsed_s: float) -> float:
        """Fraction of `elapsed_s` the recorded frames would occupy the bus (may exceed 1)."""
        if elapsed_s <= 0:
            raise ValueError(f"elapsed time must be positive, got {elapsed_s}")
        return self.busy_s / elapsed_s

    def reset(self) -> None:
        self.frames = 0
        self.bits = 0
        self.frames_by_dlc = [0] * (MAX_DLC + 1)
