"""Worlds: whatever moves the car.  The mission talks to the `World` protocol only."""

from .base import Observation, World, WorldError

__all__ = ["Observation", "World", "WorldError"]
