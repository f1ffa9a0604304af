"""Seeded faults on each agent -> vehicle link: loss, latency, duplication, reordering.

One concern: what the network between an agent and its vehicle does to the agent's traffic,
in simulation time, with the radio's own fault model (fdm/radio.py Radio over the one edge
vehicle <- agent). Everything the vehicle admits from its agent link during a control period
is one batch (an agent sends one datagram per period); at the end of the period the batch
goes through the model (one set of draws per period whether or not anything came, so the
draws, and with them the flight, do not depend on wall-clock timing in lockstep), and what
is due is handed back to the vehicle to act on. Latency therefore moves in whole periods.

The lockstep answer is taken when a setpoint arrives, before the faults: lockstep is the
simulator's clock, not part of the simulated network, and a lost answer would stop the run.

Interface:
    LinkFaults(loss=0, latency_ms=0, duplicate=0, reorder_ms=0)   .active
    UplinkFaults(faults, sysid, seed)
        .arrive(item)                 # admitted during this period
        .release(t_s) -> list[item]   # end of period at t_s: what the vehicle gets now
        .stats                        # fdm.radio.RadioStats (batches)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

from fdm.radio import Radio, RadioStats

T = TypeVar("T")


@dataclass(frozen=True)
class LinkFaults:
    loss: float = 0.0  # probability a period's batch is lost
    latency_ms: float = 0.0
    duplicate: float = 0.0  # probability a batch arrives twice
    reorder_ms: float = 0.0  # extra uniform delay [0, reorder_ms): batches may overtake

    @property
    def active(self) -> bool:
        return any(v != 0.0 for v in (self.loss, self.latency_ms, self.duplicate,
                                      self.reorder_ms))


class UplinkFaults(Generic[T]):
    """The faults of one vehicle's agent link (seeded by the run's seed and the sysid)."""

    def __init__(self, faults: LinkFaults, sysid: int, seed: int) -> None:
        self.sysid = sysid
        # its own stream per vehicle, apart from the radio's (seed alone): enabling link
        # faults leaves the radio's draws as they were
        self._model: Radio[list[T]] = Radio(
            [(sysid, sysid)], loss=faults.loss, latency_s=faults.latency_ms / 1000.0,
            seed=(seed, sysid, 0x11F), duplicate=faults.duplicate,
            jitter_s=faults.reorder_ms / 1000.0)
        self._batch: list[T] = []

    @property
    def stats(self) -> RadioStats:
        return self._model.stats

    def arrive(self, item: T) -> None:
        self._batch.append(item)

    def release(self, t_s: float) -> list[T]:
        batch, self._batch = self._batch, []
        self._model.submit(t_s, {self.sysid: batch} if batch else {})
        return [item for _, got in self._model.due(t_s) for item in got]
