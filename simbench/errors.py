"""Error types. User mistakes raise a `SimbenchError` subclass with an actionable one-line message;
the CLI prints it and exits with status 2."""


class SimbenchError(Exception):
    """Base class of every error caused by user input (files, configs, arguments)."""


class ConfigError(SimbenchError):
    """A configuration value or key is invalid."""


class InputFileError(SimbenchError):
    """An input file is missing, unreadable or malformed."""


class RegistryError(SimbenchError):
    """An unknown or duplicate name in a registry."""


class DataError(SimbenchError):
    """A dataset on disk is missing, incompatible or corrupted."""


class MissingDependencyError(SimbenchError):
    """An optional dependency is not installed."""
