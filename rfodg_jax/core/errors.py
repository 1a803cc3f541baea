"""Errors raised for bad input. Each message names the file or setting and the problem."""


class RfodgError(Exception):
    """Base class: a problem with the user's input, reported without a traceback by the CLI."""


class TerrainError(RfodgError):
    """A DEM or orthophoto that cannot be used (missing, no CRS, all nodata, wrong bands, ...)."""


class ConfigError(RfodgError):
    """A configuration value that is out of range or inconsistent."""


class PlacementError(RfodgError):
    """Flights that cannot be placed inside the region with the requested clearance."""


class OutputError(RfodgError):
    """An output folder that cannot be written, or that holds a different dataset."""
