"""Worlds: whatever moves the car.  The mission talks to the `World` protocol only."""

from rdv_sumo.worlds.base import Observation, World, WorldError

__all__ = ["Observation", "World", "WorldError"]
