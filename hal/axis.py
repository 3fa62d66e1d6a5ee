"""The ``Axis`` backend interface and its lifecycle (in the spirit of ros2_control).

States and transitions::

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
    ACTIVE --deactivate()--> INACTIVE
    any --error(exc)--> ERROR --recover()--> INACTIVE   (hook returns False: stays ERROR)
    any --shutdown()--> FINALIZED

When each hook is called:

- ``_on_configure``: once, before the first activation (load the model / connect the drive).
- ``_on_activate``: before experiments may run (enable the amplifier, load the safe controller).
- ``_on_deactivate``: when the node stops serving (put the axis at rest, amplifier off).
- ``_on_error``: after an experiment raised or a trip left the axis in an unknown state; must bring
  the axis to its safe state (identification controller, zero force) and return True if it did.
  A backend whose device is unreachable returns False (or raises): the axis stays ERROR, the
  guard answers :class:`AxisOffline` and the node retries ``recover`` with a backoff.
- ``_on_shutdown``: at process exit.

``run_experiment`` / ``measure_frf`` are only called in ACTIVE, one at a time (the node's worker
serialises them); ``abort`` may be called from any thread while one runs. Backends return
results with status ``ok``/``tripped``/``rejected``; they raise only for faults they cannot express.
"""

from __future__ import annotations

import enum
import threading
from abc import ABC, abstractmethod

from hal.messages import AxisInfo, ExperimentRequest, ExperimentResult, FrfRequest, FrfResult


class LifecycleState(enum.StrEnum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    ERROR = "error"
    FINALIZED = "finalized"


class LifecycleError(RuntimeError):
    """A transition or call that the current state does not allow."""


class AxisOffline(RuntimeError):
    """The backend cannot reach its device (a dead or unreachable drive): the request did not
    run to its end and the axis could not be brought to its safe state. Not an experiment's
    result: the node withdraws the axis until it reconnects, and the request is asked again."""


class Axis(ABC):
    """One physical (or simulated) axis behind the HAL. Subclasses implement the hooks."""

    def __init__(self) -> None:
        self._state = LifecycleState.UNCONFIGURED
        self._lock = threading.Lock()
        self.last_error: str = ""

    @property
    def state(self) -> LifecycleState:
        return self._state

    def _transition(
        self, allowed: tuple[LifecycleState, ...], hook, target: LifecycleState, name: str
    ) -> None:
        with self._lock:
            if self._state not in allowed:
                raise LifecycleError(f"{name}: not allowed in state {self._state.value}")
            try:
                hook()
            except Exception as exc:
                self._state = LifecycleState.ERROR
                self.last_error = f"{name}: {exc}"
                raise
            self._state = target

    def configure(self) -> None:
        S = LifecycleState
        self._transition((S.UNCONFIGURED,), self._on_configure, S.INACTIVE, "configure")

    def activate(self) -> None:
        S = LifecycleState
        self._transition((S.INACTIVE,), self._on_activate, S.ACTIVE, "activate")

    def deactivate(self) -> None:
        S = LifecycleState
        self._transition((S.ACTIVE,), self._on_deactivate, S.INACTIVE, "deactivate")

    def error(self, reason: str) -> None:
        """Enter ERROR (from any state but FINALIZED) after a fault."""
        with self._lock:
            if self._state is not LifecycleState.FINALIZED:
                self._state = LifecycleState.ERROR
                self.last_error = reason

    def recover(self) -> bool:
        """ERROR -> INACTIVE if ``_on_error`` brought the axis to its safe state."""
        with self._lock:
            if self._state is not LifecycleState.ERROR:
                return True
            try:
                ok = bool(self._on_error())
            except Exception as exc:
                self.last_error = f"recover: {exc}"
                return False
            if ok:
                self._state = LifecycleState.INACTIVE
            return ok

    def shutdown(self) -> None:
        with self._lock:
            if self._state is LifecycleState.FINALIZED:
                return
            try:
                if self._state is LifecycleState.ACTIVE:
                    self._on_deactivate()
                self._on_shutdown()
            finally:
                self._state = LifecycleState.FINALIZED

    def require_active(self) -> None:
        if self._state is not LifecycleState.ACTIVE:
            raise LifecycleError(f"axis is {self._state.value}, not active")

    # ------------------------------------------------------------------ lifecycle hooks
    def _on_configure(self) -> None:  # noqa: B027 - optional hook
        pass

    def _on_activate(self) -> None:  # noqa: B027
        pass

    def _on_deactivate(self) -> None:  # noqa: B027
        pass

    def _on_error(self) -> bool:
        return True

    def _on_shutdown(self) -> None:  # noqa: B027
        pass

    # ------------------------------------------------------------------ the axis
    @abstractmethod
    def info(self) -> AxisInfo:
        """Capabilities and hard limits; ``state`` filled with the lifecycle state."""

    @abstractmethod
    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        """Run one motion experiment with limits already clipped by :mod:`hal.safety`."""

    @abstractmethod
    def measure_frf(self, req: FrfRequest) -> FrfResult:
        """Run one FRF identification experiment."""

    @abstractmethod
    def abort(self) -> None:
        """Stop the running experiment as soon as possible (thread-safe, idempotent)."""
