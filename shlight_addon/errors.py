"""Exception types raised by the numpy core. The Blender layer turns them into ``self.report``."""


class ShlightError(Exception):
    """Base class: the message is plain English meant for the user."""


class InvalidGeometryError(ShlightError):
    """Geometry that cannot be used: no faces, NaN/inf coordinates, zero volume, ..."""


class MissingDependencyError(ShlightError):
    """An optional binary dependency (embreex) is missing or failed to load."""


class BakeDataError(ShlightError):
    """Bake data is missing, stale or does not match the requested order."""


class CancelledError(ShlightError):
    """A long job was cancelled by the user; nothing was written."""


class InvalidSettingsError(ShlightError):
    """Settings that cannot be used: resolution out of range, non-positive spacing or ray count, ..."""


class SHInputError(ShlightError, ValueError):
    """Bad input to the SH core: wrong coefficient count or order, NaN/inf values, undefined log, ..."""


class ShaderBuildError(ShlightError):
    """A shader or its uniform data could not be generated or compiled (message says why)."""
