"""Where a vehicle's local frame sits in the followers' world frame, and the two conversions.

An autopilot's LOCAL_POSITION_NED is relative to its own EKF origin (ArduPilot: its home at
boot); the followers plan in one world frame. A vehicle whose origin is at ``origin`` (ENU m,
world frame) is sent every setpoint minus that offset and publishes its telemetry plus it, so
nothing beyond the bridge ever sees a local frame. A pure translation: the axes of a local
NED frame are the world's (north, east, down), so velocities, accelerations, attitude and yaw
are the same in both. Pure.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from agents import wire
from agents.layout import QPOS

__all__ = ["FrameMap"]


@dataclasses.dataclass(frozen=True)
class FrameMap:
    """The translation from one vehicle's local ENU frame to the world frame."""

    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def of(cls, origins: list, index: int) -> FrameMap:
        """Vehicle ``index``'s map from the bridge's ``origins_enu_m`` (empty: identity)."""
        if not origins:
            return cls()
        if not 0 <= index < len(origins):
            raise ValueError(f"bridge.origins_enu_m has {len(origins)} origins, none for "
                             f"vehicle {index + 1}")
        x, y, z = (float(v) for v in origins[index])
        return cls((x, y, z))

    @property
    def offset(self) -> np.ndarray:
        return np.asarray(self.origin, float)

    def to_local(self, pos_world: np.ndarray) -> np.ndarray:
        """A world position in the vehicle's local frame."""
        return np.asarray(pos_world, float) - self.offset

    def to_world(self, pos_local: np.ndarray) -> np.ndarray:
        """A position in the vehicle's local frame, in the world frame."""
        return np.asarray(pos_local, float) + self.offset

    def setpoint_to_local(self, sp: wire.Setpoint) -> wire.Setpoint:
        """The setpoint as the vehicle must be sent it (only its position moves)."""
        if not any(self.origin):
            return sp
        return dataclasses.replace(sp, pos_m=self.to_local(sp.pos_m))

    def state_to_world(self, state: np.ndarray) -> np.ndarray:
        """A telemetry state (9,) [p, v, phi, theta, psi] in the world frame."""
        out = np.array(state, float)
        out[QPOS] = self.to_world(out[QPOS])
        return out
