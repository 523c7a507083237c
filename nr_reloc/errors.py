"""Exceptions for bad input that the CLI and node report as one clear line, not a traceback."""


class NrRelocError(Exception):
    """Base class of the errors nr_reloc raises for bad input, data or configuration."""
