"""Wind: global schedules, building-shaped fields, gusts, strong-wind zones, surrogate."""

from gatetrace.wind.base import WindModel

__all__ = ["WindModel"]
