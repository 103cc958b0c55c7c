"""2D discrete-element impact simulation of a boulder on a coarse soil."""

from .settings import ContactLaw, ImpactSettings, RollingResistance, SampleSettings

__all__ = ["ContactLaw", "ImpactSettings", "RollingResistance", "SampleSettings"]
