"""Aligning the device's 100 Hz angle and 2000 Hz EMG streams to the host's 20 ms control ticks.

The device numbers every sample: IMU sample ``i`` is taken at device time
``i / 100`` s, EMG sample ``j`` at ``j / 2000`` s. Control tick ``n`` (what the
``n``-th ``step()`` returns) ends at device time ``n * 20`` ms and owns IMU samples
``2n - 1, 2n`` and EMG samples ``40 (n - 1) .. 40 n - 1``. The assembler files
samples by index as they arrive, says when a tick is complete, and hands out each
tick's samples, including stragglers from earlier ticks that arrived late.

A tick is complete when its last IMU sample (``2n``) has arrived, or, if that frame
was lost, once EMG from 10 ms past the tick's end has (the device sends each EMG
block just before the IMU frame of the same instant, so EMG up to the tick's end
alone does not mean its angle is lost). A lost frame therefore never stalls the loop.
"""

from __future__ import annotations

import numpy as np

from kneeclinic.api import EMG_RATE_HZ, EMG_SAMPLES_PER_TICK, IMU_RATE_HZ, IMU_SAMPLES_PER_TICK


class TickAssembler:
    """Samples by device index in, one tick's worth out."""

    def __init__(self, *, emg_uv_per_lsb: float) -> None:
        self.emg_uv_per_lsb = emg_uv_per_lsb
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new session starts at index 0)."""
        self._imu: list[tuple[int, float, int]] = []
        self._emg: list[tuple[int, np.ndarray]] = []
        self.newest_imu_index = -1
        self.newest_emg_index = -1
        self.imu_missing = 0
        self.emg_missing = 0

    # ----------------------------------------------------------------- filing
    def add_imu(self, index: int, angle_deg: float, faults: int) -> None:
        if index <= self.newest_imu_index:
            return  # a duplicate or a reordered sample: the stream is in order on a serial line
        self.imu_missing += index - self.newest_imu_index - 1
        self.newest_imu_index = index
        self._imu.append((index, angle_deg, faults))

    def add_emg(self, first_index: int, counts: np.ndarray) -> None:
        last = first_index + counts.shape[0] - 1
        if last <= self.newest_emg_index:
            return
        if first_index <= self.newest_emg_index:  # overlapping: keep only the new part
            counts = counts[self.newest_emg_index + 1 - first_index :]
            first_index = self.newest_emg_index + 1
        self.emg_missing += first_index - self.newest_emg_index - 1
        self.newest_emg_index = last
        self._emg.append((first_index, counts))

    # ----------------------------------------------------------------- handing out
    def complete(self, tick: int) -> bool:
        """True once the tick's last angle sample is in, or the device has streamed 10 ms past it."""
        return (
            self.newest_imu_index >= tick * IMU_SAMPLES_PER_TICK
            or self.newest_emg_index >= (tick * EMG_SAMPLES_PER_TICK - 1) + EMG_SAMPLES_PER_TICK // IMU_SAMPLES_PER_TICK
        )

    def take(self, tick: int) -> tuple[np.ndarray, np.ndarray, int]:
        """The angles (deg), raw EMG (n, 2) in µV and OR-ed fault flags of every sample up to the end of ``tick``."""
        imu_end = tick * IMU_SAMPLES_PER_TICK
        emg_end = tick * EMG_SAMPLES_PER_TICK  # exclusive
        angles: list[float] = []
        faults = 0
        keep = 0
        for keep, (index, angle, flags) in enumerate(self._imu):
            if index > imu_end:
                break
            angles.append(angle)
            faults |= flags
        else:
            keep = len(self._imu)
        del self._imu[:keep]

        blocks: list[np.ndarray] = []
        rest: list[tuple[int, np.ndarray]] = []
        for first, counts in self._emg:
            n_in = min(counts.shape[0], max(0, emg_end - first))
            if n_in:
                blocks.append(counts[:n_in])
            if n_in < counts.shape[0]:
                rest.append((first + n_in, counts[n_in:]))
        self._emg = rest
        emg = (
            np.concatenate(blocks).astype(np.float64) * self.emg_uv_per_lsb
            if blocks
            else np.empty((0, 2), dtype=np.float64)
        )
        return np.asarray(angles, dtype=np.float64), emg, faults

    @staticmethod
    def imu_time_s(index: int) -> float:
        return index / IMU_RATE_HZ

    @staticmethod
    def emg_time_s(index: int) -> float:
        return index / EMG_RATE_HZ
